"""``hmc-usd preview`` under hostile requests (issue 27): refused up front, in one line, exit 2, nothing written.

The oversized requests run in a child process with its address space capped (6 GB) and a 90 s
timeout, so code that allocates before checking fails the test (out of memory, or too slow)
instead of taking the machine down.  The read-only folder is real (``chmod 555``); the suite runs
as root, where ``os.access`` says every folder is writable.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys

import pytest

from hmc_usd.cli.main import main
from usd_fixtures import make_skinned_stage


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    return make_skinned_stage(tmp_path_factory.mktemp("pf") / "src.usda", n_frames=60, start=1.0)


def _capped():
    limit = 6 << 30
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _preview_child(args, cwd, timeout=90):
    """``hmc-usd preview ARGS`` in a child process: address space capped, ``timeout`` seconds at most."""
    code = "import sys; from hmc_usd.cli.main import main; sys.exit(main(sys.argv[1:]))"
    try:
        proc = subprocess.run([sys.executable, "-c", code, "preview", *map(str, args)], cwd=cwd,
                              capture_output=True, text=True, timeout=timeout, preexec_fn=_capped)
    except subprocess.TimeoutExpired:
        pytest.fail(f"preview {' '.join(map(str, args))} ran past {timeout} s")
    return proc.returncode, [ln for ln in proc.stderr.splitlines() if ln.strip()]


def test_a_picture_over_the_pixel_budget_is_refused_before_drawing(stage, tmp_path):
    out = tmp_path / "big.png"
    code, err = _preview_child([stage, "-o", out, "--size", 1024, "--count", 60, "--views", "front,side,top"],
                               tmp_path)
    assert code == 2 and len(err) == 1, err
    assert f"{out}: the picture would be" in err[0] and "million" in err[0] and "--size" in err[0]
    # a GIF counts every picture
    code, err = _preview_child([stage, "-o", tmp_path / "big.gif", "--size", 1024, "--count", 60,
                                "--views", "front,side,top"], tmp_path)
    assert code == 2 and len(err) == 1, err
    assert "the 60 pictures would be" in err[0] and "pixels each" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_a_tiny_frame_step_is_counted_before_any_array(stage, tmp_path):
    code, err = _preview_child([stage, "-o", tmp_path / "x.png", "--frames", "1:10x0.00000001"], tmp_path)
    assert code == 2 and len(err) == 1, err
    assert "selects 9e+08 frames; a preview draws at most 60" in err[0]
    code, err = _preview_child([stage, "-o", tmp_path / "x.png", "--frames", "0:1e300x1e-300"], tmp_path)
    assert code == 2 and len(err) == 1 and "a preview draws at most 60" in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_a_read_only_folder_is_refused_as_retarget_refuses_it(stage, tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        code = main(["preview", str(stage), "-o", str(folder / "x.png"), "--size", "64", "--count", "1"])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert code == 2 and len(err) == 1, err
        assert "is not writable" in err[0]
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o755)


def test_a_fifo_named_like_a_stage_is_refused_without_opening_it(stage, tmp_path):
    fifo = tmp_path / "shot.usda"
    os.mkfifo(fifo)  # USD's open blocks on it until a writer comes
    for args in ([fifo, "-o", tmp_path / "x.png"], [stage, "-o", tmp_path / "x.png", "--ground-truth", fifo]):
        code, err = _preview_child(args, tmp_path, timeout=30)
        assert code == 2 and len(err) == 1, err
        assert f"{fifo}: not a regular file" in err[0]
    assert sorted(tmp_path.iterdir()) == [fifo]
