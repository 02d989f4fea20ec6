"""Blender as a real consumer of the written layers (needs the separate ``.venv-blender``).

Its own step: ``make test-blender`` builds ``.venv-blender`` (bpy==4.5.15, Python 3.11 only,
about 950 MB) and runs this file; ``make test`` leaves it out, and without that environment
every test here skips.

Writes a result with :func:`hmc_usd.usd.write.write_result`, imports the shot
with Blender's own USD importer (``scripts/blender_check.py`` under
``.venv-blender/bin/python``), evaluates the depsgraph and compares Blender's
world-space vertices with ours.

Axes, verified with bpy 4.5.15: Blender is always Z-up metres.  A Z-up stage
keeps its axes and a Y-up stage gets a +90° X rotation on import; both cases
give ``canonical = R · blender`` with R = [[1,0,0],[0,0,1],[0,-1,0]].  The
importer also applies metersPerUnit (cm → m).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from hmc_usd.geometry.skinning import lbs
from hmc_usd.geometry.skinning import top_k_influences
from test_write import build_case, write_case

REPO = Path(__file__).resolve().parents[1]
BLENDER_PY = REPO / ".venv-blender" / "bin" / "python"
BLENDER_READY = REPO / ".venv-blender" / "bin" / ".installed"  # written once bpy is installed
SCRIPT = REPO / "scripts" / "blender_check.py"
CANONICAL_FROM_BLENDER = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
FRAMES = [1, 4, 10]

pytestmark = [
    pytest.mark.blender,
    pytest.mark.skipif(
        not (BLENDER_PY.exists() and BLENDER_READY.exists()),
        reason=f"Blender environment missing: {BLENDER_READY.parent.parent} (make test-blender builds it: "
        "bpy==4.5.15, Python 3.11 only)",
    ),
]


def blender_vertices(stage_path: Path, out: Path) -> dict:
    """{(object name, frame): (n, 3) canonical-frame vertices} as Blender evaluates them."""
    proc = subprocess.run(
        [str(BLENDER_PY), str(SCRIPT), str(stage_path), "--frames", ",".join(map(str, FRAMES)), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = np.load(out)
    return {
        (str(n), int(f)): data[f"{n}@{f}"] @ CANONICAL_FROM_BLENDER.T for n in data["__names__"] for f in data["__frames__"]
    }


def _compare(case, got: dict, want: np.ndarray):
    tol = 1e-5 * case.height
    for m in case.target.meshes:
        name = m.prim_path.rsplit("/", 1)[1]
        for f in FRAMES:
            ti = int(np.searchsorted(case.times, f))
            err = np.abs(got[(name, f)] - want[ti, m.start : m.start + m.count]).max()
            assert err < tol, (name, f, err, tol)


@pytest.mark.parametrize("up_axis", ["Z", "Y"])
def test_blender_sees_points_and_rig(tmp_path, up_axis):
    case = build_case(tmp_path, p_count=6, up_axis=up_axis)
    info = write_case(case, tmp_path / "out.usdc", rig=True, shot_path=str(tmp_path / "shot.usda"))
    # Points layer: Blender's mesh-sequence cache must give our points.
    _compare(case, blender_vertices(Path(info["shot"]), tmp_path / "points.npz"), case.output.points)
    # Rig layer: Blender's armature must give the top-k LBS the rig encodes
    # (within top-k truncation of the points: see test_write.test_rig_reproduces_points).
    idx, kept, _ = top_k_influences(case.output.part_weights, 4)
    v, k = idx.shape
    w = sp.csr_matrix((kept.ravel().astype(np.float64), (np.repeat(np.arange(v), k), idx.ravel())), shape=case.output.part_weights.shape)
    _compare(case, blender_vertices(Path(info["shot_rig"]), tmp_path / "rig.npz"), lbs(case.target.rest_vertices, w, case.output.part_transforms))
