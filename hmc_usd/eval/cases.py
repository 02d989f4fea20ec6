"""On-disk test-case directories (the ``human`` and ``stylized`` sets, or your own).

A test-case directory holds USD stages and one ``cases.json`` manifest::

    eval/human/
      cases.json
      amy_walk__bob.usda          # source SkelRoot (or point cache) + unrigged target(s)
      gt/amy_walk__bob.gt.usdc    # ground-truth point caches, a separate layer

``cases.json``::

    {
      "format": "hmc-usd-eval-cases",
      "version": 1,
      "set": "human",                       # the column group in the table
      "description": "free text",
      "cases": [
        {"name": "amy_walk→bob", "task": "ret",
         "stage": "amy_walk__bob.usda",      # relative to the directory
         "source": "/World/Amy",             # optional when the stage has one source
         "target": "/World/Bob",             # unrigged target prim (every Mesh under it)
         "ground_truth": {"layer": "gt/amy_walk__bob.gt.usdc", "prim": "/World/Bob_GT"},
         "frames": "1:60"},                  # optional, as --frames
        {"name": "amy_walk", "task": "rec",
         "stage": "amy_walk__bob.usda", "source": "/World/Amy", "target": "/World/Amy_Target"},
        {"name": "amy_walk→bob→amy", "task": "cyc",
         "stage": "amy_walk__bob.usda", "source": "/World/Amy",
         "via": "/World/Bob", "target": "/World/Amy_Target"}
      ]
    }

Rules:

* ``task`` is ``ret``, ``rec`` or ``cyc``.  ``rec``/``cyc`` targets are an
  unrigged copy of the source's rest (bind) mesh with the same mesh names and
  vertex order; their ground truth defaults to the source's own frames (read
  by :func:`hmc_usd.usd.read_source.read_source`), so ``ground_truth`` is optional.
  ``cyc`` needs ``via``: the intermediate target T of S → T → S.
* ``ret`` needs ``ground_truth``: a USD layer (``.usdc`` recommended) with
  ``Mesh`` prims under ``prim`` carrying time-sampled ``points`` at (at least)
  the source's time codes, in the canonical units of that layer
  (``metersPerUnit``/``upAxis`` authored as in the stage).  Its meshes must
  have the same names, count, order and vertex order as the target's meshes
  (same topology); ``prim`` may be the target prim itself (a layer of
  ``over``s) or a separate prim.  It is read through the point-cache reader
  with the layer composed over the stage (``[gt_layer, stage]``).
* Heights for PMD are the target's rest mesh Y extent (canonical frame).
* Optional per case: ``"joints": "facts/<name>.npz"`` with ``"joints_target": KEY`` — the
  facts of the arm-bone direction metric (``times``, ``source_joints`` (T, 4, 3), and
  ``KEY_index``/``KEY_weight`` (4, K) the final target's joint regressor, ``KEY_joints`` its true
  posed joints; :mod:`hmc_usd.data.variant_sets`); they reach the task as ``Task.info``.
  Any other key (``description``) is ignored.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from .tasks import KINDS, Task, compose_stage, reorder_to_target

MANIFEST = "cases.json"
FORMAT = "hmc-usd-eval-cases"
VERSION = 1


def _bad(path, problem):
    return BadInputError(f"{path}: {problem}")


def load_manifest(directory) -> dict:
    """Read and validate ``directory/cases.json``; raises BadInputError naming the problem."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise _bad(path, "no cases.json manifest")
    try:
        man = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise _bad(path, f"not valid JSON: {exc}") from None
    if man.get("format") != FORMAT:
        raise _bad(path, f"'format' must be {FORMAT!r}")
    if int(man.get("version", 0)) != VERSION:
        raise _bad(path, f"unsupported version {man.get('version')!r} (expected {VERSION})")
    cases = man.get("cases")
    if not isinstance(cases, list) or not cases:
        raise _bad(path, "'cases' must be a non-empty list")
    for i, c in enumerate(cases):
        where = f"cases[{i}]"
        for key in ("name", "task", "stage", "target"):
            if not isinstance(c.get(key), str) or not c[key]:
                raise _bad(path, f"{where}: missing string '{key}'")
        if c["task"] not in KINDS:
            raise _bad(path, f"{where}: task must be one of {', '.join(KINDS)}, got {c['task']!r}")
        if c["task"] == "cyc" and not c.get("via"):
            raise _bad(path, f"{where}: a cyc task needs 'via' (the intermediate target)")
        if c["task"] == "ret" and not c.get("ground_truth"):
            raise _bad(path, f"{where}: a ret task needs 'ground_truth' {{layer, prim}}")
        gt = c.get("ground_truth")
        if gt is not None and not (isinstance(gt, dict) and gt.get("layer") and gt.get("prim")):
            raise _bad(path, f"{where}: 'ground_truth' must be {{\"layer\": ..., \"prim\": ...}}")
        joints = c.get("joints")
        if joints is not None and not (isinstance(joints, str) and isinstance(c.get("joints_target"), str)):
            raise _bad(path, f"{where}: 'joints' must be a facts file path with a 'joints_target' key")
        for rel in [c["stage"]] + ([gt["layer"]] if gt else []) + ([joints] if joints else []):
            if not (Path(directory) / rel).is_file():
                raise _bad(path, f"{where}: file not found: {rel}")
    return man


def _pick_times(frames: np.ndarray, have: np.ndarray, want: np.ndarray, label: str) -> np.ndarray:
    idx = np.searchsorted(have, want)
    idx = np.clip(idx, 0, len(have) - 1)
    if not np.allclose(have[idx], want, atol=1e-6):
        missing = want[~np.isclose(have[idx], want, atol=1e-6)]
        raise BadInputError(f"{label}: ground truth has no samples at time codes {missing[:5].tolist()}")
    return frames[idx]


def _layer_gt(stage_file: Path, gt_file: Path, prim: str):
    """Ground truth from a point-cache layer composed over the stage."""

    def gt(times, target):
        from ..usd.read_source import read_source

        stage = compose_stage([gt_file, stage_file], times_from=gt_file)
        src = read_source(stage, source=prim)
        frames = _pick_times(src.frames, src.times, np.asarray(times, float), f"{gt_file}:{prim}")
        ranges = [(m.start, m.count) for m in src.meshes]
        return reorder_to_target(frames, [m.prim_path for m in src.meshes], ranges, target)

    return gt


def _source_gt(stage_file: Path, source: str | None):
    """Ground truth of rec./cyc.: the source's own frames, in the source's rest-copy order."""

    def gt(times, target):
        from ..usd.read_source import read_source
        from ..usd.stage import open_stage

        src = read_source(open_stage(str(stage_file)), source=source)
        frames = _pick_times(src.frames, src.times, np.asarray(times, float), f"{stage_file}:{source}")
        ranges = [(m.start, m.count) for m in src.meshes]
        return reorder_to_target(frames, [m.prim_path for m in src.meshes], ranges, target)

    return gt


def case_tasks(directory, set_name: str | None = None) -> list:
    """Tasks of one test-case directory (see the module docstring for the format).

    Parameters
    ----------
    directory : str or Path
    set_name : str, optional
        Overrides the manifest's ``set``.

    Returns
    -------
    list[Task]
    """
    directory = Path(directory)
    man = load_manifest(directory)
    set_name = set_name or man.get("set") or directory.name
    tasks = []
    for c in man["cases"]:
        stage_file = (directory / c["stage"]).resolve()
        gt_spec = c.get("ground_truth")
        if gt_spec:
            gt = _layer_gt(stage_file, (directory / gt_spec["layer"]).resolve(), gt_spec["prim"])
        else:
            gt = _source_gt(stage_file, c.get("source"))
        info = {}
        if c.get("joints"):
            info["joints"] = str((directory / c["joints"]).resolve())
            info["joints_target"] = c["joints_target"]
        tasks.append(Task(
            set=set_name, kind=c["task"], name=c["name"],
            stage=lambda f=stage_file: compose_stage([f]),
            source=c.get("source"), target=c["target"], via=c.get("via"),
            ground_truth=gt, frames=c.get("frames"), info=info,
        ))
    return tasks
