"""The README's recipes, run as written against this environment (the fast part of
``make check-newcomer``, which runs them all from a fresh wheel install).

Blocks are the README's fenced blocks marked ``<!-- walk: ... -->`` (scripts/check_newcomer.py
says how); they run in README order in one folder holding a copy of ``sample_stages/`` (and,
when ``../shared/data/real`` is there, ``hero.glb`` / ``char.glb``), with this environment's
``hmc-usd`` and ``python`` first on PATH.  Slow blocks (fine-tuning, a real batch run) are left
to ``make check-newcomer``.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
_spec = importlib.util.spec_from_file_location("check_newcomer", REPO / "scripts" / "check_newcomer.py")
walk = importlib.util.module_from_spec(_spec)
sys.modules["check_newcomer"] = walk
_spec.loader.exec_module(walk)

BLOCKS = [b for b in walk.blocks() if "slow" not in b.tags and "install" not in b.tags]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    return d, walk.prepare(d, REAL if REAL.is_dir() else None)


@pytest.fixture(scope="module")
def env():
    e = dict(os.environ)
    e["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{e['PATH']}"
    return e


def _has_command(env, name: str) -> bool:
    r = subprocess.run(["hmc-usd", "--help"], env=env, capture_output=True, text=True)
    return f"\n  {name} " in r.stdout


def test_readme_marks_the_recipes():
    tags = [b.tags for b in walk.blocks()]
    assert sum("install" in t for t in tags) == 1
    assert sum("errors" in t for t in tags) == 1
    assert sum("fast" in t for t in tags) >= 6
    for b in walk.blocks():
        if "errors" in b.tags:
            assert len(walk.error_commands(b)) >= 3  # typo'd prim, missing file, existing output


def test_readme_stays_a_users_document():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    hashes = [w for w in re.findall(r"\b[0-9a-f]{7,40}\b", text) if re.search(r"[a-f]", w) and re.search(r"\d", w)]
    assert hashes == [], hashes  # no commit hashes: which commit gave a figure is BENCHMARKS.md's business
    assert "make test" in text and "make test-blender" in text
    ci = (REPO / ".ci" / "run").read_text()
    assert "make test\n" in ci and "make test-blender" in ci  # CI runs the README's test commands


def test_error_checks_judge_one_line_naming_the_fix():
    assert walk.error_problem("c", "/World/Tal", 2, "", "hmc-usd: error: s.usda: no prim /World/Tal\n") is None
    assert "not 2" in walk.error_problem("c", "x", 1, "", "hmc-usd: error: x\n")
    assert "2 lines" in walk.error_problem("c", "x", 2, "", "Traceback\nx\n")
    assert "does not name" in walk.error_problem("c", "/World/Tal", 2, "", "hmc-usd: error: output exists\n")
    assert walk.recipe_problem(0, "") is None and "traceback" in walk.recipe_problem(0, "Traceback (most recent call last)")


@pytest.mark.parametrize("block", BLOCKS, ids=[f"README:{b.line}" for b in BLOCKS])
def test_recipe(block, folder, env):
    cwd, have = folder
    if "data" in block.tags and "data" not in have:
        pytest.skip(f"needs {REAL} (hero.glb / char.glb)")
    if "hmc-usd import" in block.text and not _has_command(env, "import"):
        pytest.skip("hmc-usd import is not a command of this checkout yet")
    if "errors" in block.tags:
        if not (cwd / "out").is_dir():  # run alone: the first result's outputs, which one error needs
            walk.run_block(BLOCKS[0], cwd, env, timeout=600)
        problems = []
        for command, token in walk.error_commands(block):
            if command.startswith("hmc-usd import") and not _has_command(env, "import"):
                continue
            r = subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
            problems.append(walk.error_problem(command, token, r.returncode, r.stdout, r.stderr))
        assert [p for p in problems if p] == []
        return
    rc, out, err, _ = walk.run_block(block, cwd, env, timeout=600)
    assert walk.recipe_problem(rc, err) is None, (out[-1000:], err[-2000:])
