#!/usr/bin/env python3
"""A new user's walk through README.md, scripted (`make check-newcomer`).

From a clean copy of the working tree it builds the wheel, then, in a new folder outside the
repository, runs the README as a newcomer would: the install block as written (a fresh venv,
torch's CPU build, the wheel with its ``[batch]`` extra), then every recipe block in order, from
a folder holding a copy of ``sample_stages/`` (and ``hero.glb`` / ``char.glb``, two of the real
glTF characters, when ``../shared/data/real`` is there).  Each recipe must exit 0 without a
traceback; each command of the errors block must exit 2 with one line on stderr that names what
to fix (the ``# names TOKEN`` comment after it).

Every fenced block of the README with a language takes part; an HTML comment on the line
before the fence says how (none: ``fast``):

    <!-- walk: fast -->          a recipe the test suite runs too (tests/test_readme_recipes.py)
    <!-- walk: skip -->          not run (the ``make`` commands of a clone)
    <!-- walk: install -->       the install commands (run here, not by the test suite)
    <!-- walk: data -->          needs hero.glb / char.glb (skipped when the real data is absent)
    <!-- walk: slow ... -->      run here only (a fine-tuning run: `hmc-usd train` gets --steps)
    <!-- walk: errors -->        each line must fail with one line naming its TOKEN

A ``python`` block is run by the environment's python.

Stdlib only: the test suite imports this file for the extraction and the checks.  Environment:
PY (the Python that makes the venv, default python3), TORCH_PIN, TORCH_INDEX (as the Makefile),
REAL (the real characters, default <repo>/../shared/data/real), CHECK_DIR (kept afterwards;
default a new temporary folder), WALK_TRAIN_STEPS (default 20).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
_MARK = re.compile(r"^<!--\s*walk:\s*(.*?)\s*-->\s*$")
_FENCE = re.compile(r"^```(\w*)\s*$")
_NAMES = re.compile(r"\s+#\s*names\s+(\S+)\s*$")


@dataclass
class Block:
    """One marked fenced block of the README: its tags, language, text and first line (1-based)."""

    tags: frozenset
    lang: str
    text: str
    line: int
    needs: set = field(default_factory=set)

    @property
    def name(self) -> str:
        first = next((ln for ln in self.text.splitlines() if ln.strip() and not ln.startswith("#")), "")
        return f"README:{self.line} [{' '.join(sorted(self.tags))}] {first.strip()[:70]}"


def blocks(readme: Path = README) -> list[Block]:
    """Every fenced block with a language, in README order, tagged by the ``<!-- walk: TAGS -->``
    line before it (default ``fast``); ``skip`` blocks are left out."""
    lines = readme.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        f = _FENCE.match(lines[i])
        if f and f.group(1):
            end = next(j for j in range(i + 1, len(lines)) if lines[j].strip() == "```")
            m = _MARK.match(lines[i - 1]) if i else None
            tags = frozenset(m.group(1).split()) if m else frozenset({"fast"})
            if "skip" not in tags:
                out.append(Block(tags, f.group(1), "\n".join(lines[i + 1:end]) + "\n", i + 2))
            i = end
        i += 1
    return out


def error_commands(block: Block) -> list[tuple[str, str]]:
    """``(command, token)`` per line of an errors block (``cmd   # names TOKEN``)."""
    out = []
    for ln in block.text.splitlines():
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        m = _NAMES.search(ln)
        if not m:
            raise ValueError(f"errors block line without '# names TOKEN': {ln!r}")
        out.append((ln[: m.start()].strip(), m.group(1)))
    return out


def run_block(block: Block, cwd: Path, env: dict, train_steps: int | None = None, timeout: float = 900):
    """Run a recipe block in ``cwd``; returns (rc, stdout, stderr, seconds)."""
    text = block.text
    if train_steps is not None:
        text = re.sub(r"^(hmc-usd train .*)$", rf"\1 --steps {train_steps}", text, flags=re.M)
    if block.lang == "python":
        cmd, stdin = ["python", "-"], text
    else:
        cmd, stdin = ["bash", "-e", "-o", "pipefail", "-c", text], None
    t = time.monotonic()
    r = subprocess.run(cmd, cwd=cwd, env=env, input=stdin, capture_output=True, text=True, timeout=timeout)
    return r.returncode, r.stdout, r.stderr, time.monotonic() - t


def recipe_problem(rc: int, stderr: str) -> str | None:
    """Why a recipe's run is not a success (None when it is)."""
    if rc != 0:
        return f"exit {rc}: {stderr.strip()[-600:]}"
    if "Traceback (most recent call last)" in stderr:
        return f"a traceback on stderr: {stderr.strip()[-600:]}"
    return None


def error_problem(command: str, token: str, rc: int, stdout: str, stderr: str) -> str | None:
    """Why a provoked error is not one line naming what to fix (None when it is)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    if rc != 2:
        return f"{command}: exit {rc}, not 2 ({stderr.strip()[-300:]!r})"
    if len(lines) != 1:
        return f"{command}: {len(lines)} lines on stderr, not one: {stderr.strip()[-600:]!r}"
    if token.lower() not in lines[0].lower():
        return f"{command}: the error does not name {token}: {lines[0]!r}"
    return None


def run_errors(block: Block, cwd: Path, env: dict) -> list[str]:
    problems = []
    for command, token in error_commands(block):
        r = subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
        p = error_problem(command, token, r.returncode, r.stdout, r.stderr)
        print(f"   {'ok  ' if p is None else 'FAIL'} {command}\n        -> {r.stderr.strip()}", flush=True)
        if p:
            problems.append(p)
    return problems


def prepare(work: Path, real: Path | None) -> set:
    """The recipes' folder: a copy of sample_stages/ and, with the real data, hero.glb / char.glb."""
    work.mkdir(parents=True, exist_ok=True)
    shutil.copytree(REPO / "sample_stages", work / "sample_stages", dirs_exist_ok=True)
    have = set()
    if real is not None and (real / "CesiumMan.glb").is_file() and (real / "RiggedFigure.glb").is_file():
        shutil.copy(real / "CesiumMan.glb", work / "hero.glb")
        shutil.copy(real / "RiggedFigure.glb", work / "char.glb")
        have.add("data")
    return have


def _clean_copy(dst: Path):
    """The working tree's tracked and untracked, not ignored, files (no stale build/)."""
    files = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = REPO / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)


def main() -> int:
    py = os.environ.get("PY", "python3")
    real = Path(os.environ.get("REAL", REPO.parent / "shared" / "data" / "real")).resolve()
    work = Path(os.environ.get("CHECK_DIR") or tempfile.mkdtemp(prefix="hmc-newcomer."))
    steps = int(os.environ.get("WALK_TRAIN_STEPS", "20"))
    work.mkdir(parents=True, exist_ok=True)
    for sub in ("src", "dist", "hmc", "run"):
        shutil.rmtree(work / sub, ignore_errors=True)
    print(f"== the wheel, from a clean copy of {REPO}", flush=True)
    _clean_copy(work / "src")
    env = dict(os.environ)
    env.pop("VIRTUAL_ENV", None)
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if not p.startswith(str(REPO)))
    subprocess.run([py, "-m", "venv", str(work / "build-venv")], check=True)
    subprocess.run([str(work / "build-venv" / "bin" / "pip"), "wheel", "-q", "--no-deps", "-w", str(work / "dist"),
                    str(work / "src")], check=True, env=env)
    wheels = sorted((work / "dist").glob("hmc_usd-*.whl"))
    print(wheels[0], flush=True)

    all_blocks = blocks()
    (install,) = [b for b in all_blocks if "install" in b.tags]
    text = install.text.replace("dist/hmc_usd-0.1.0-py3-none-any.whl", f"dist/{wheels[0].name}")
    text = text.replace("python3 -m venv", f"{py} -m venv")
    torch_index = os.environ.get("TORCH_INDEX", "https://download.pytorch.org/whl/cpu")
    if torch_index != "https://download.pytorch.org/whl/cpu":
        text = text.replace("https://download.pytorch.org/whl/cpu", torch_index)
    print(f"== README:{install.line}: the install block, in {work}", flush=True)
    t = time.monotonic()
    r = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", text], cwd=work, env=env, text=True,
                       capture_output=True)
    print(f"   {time.monotonic() - t:.0f} s, exit {r.returncode}", flush=True)
    if r.returncode != 0:
        print(r.stderr[-3000:], file=sys.stderr)
        if "--index-url" in text:
            print("check-newcomer: the README's install block failed (above); retrying torch through "
                  "scripts/install_torch.sh, as make does", file=sys.stderr)
            subprocess.run([str(REPO / "scripts" / "install_torch.sh"), str(work / "hmc" / "bin" / "pip")],
                           check=True, env=env)
            subprocess.run([str(work / "hmc" / "bin" / "pip"), "install", "-q", f"{wheels[0]}[batch]"], check=True,
                           env=env)
            failures = [f"README:{install.line} install block: exit {r.returncode}"]
        else:
            return 1
    else:
        failures = []

    bin_dir = work / "hmc" / "bin"
    env = dict(env, VIRTUAL_ENV=str(work / "hmc"), PATH=f"{bin_dir}{os.pathsep}{env['PATH']}")
    run_dir = work / "run"
    have = prepare(run_dir, real) | {"batch"}
    done = skipped = 0
    for b in all_blocks:
        if "install" in b.tags:
            continue
        if "data" in b.tags and "data" not in have:
            print(f"-- skipped (no {real}): {b.name}", flush=True)
            skipped += 1
            continue
        if "errors" in b.tags:
            print(f"== {b.name}", flush=True)
            failures += run_errors(b, run_dir, env)
            done += 1
            continue
        rc, out, err, secs = run_block(b, run_dir, env, train_steps=steps if "slow" in b.tags else None)
        p = recipe_problem(rc, err)
        print(f"== {'ok  ' if p is None else 'FAIL'} {secs:6.1f} s  {b.name}", flush=True)
        if p:
            failures.append(f"{b.name}: {p}")
        done += 1
    print(f"\ncheck-newcomer: {done} blocks run, {skipped} skipped, {len(failures)} problems ({work})")
    for f in failures:
        print(f"  - {f}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
