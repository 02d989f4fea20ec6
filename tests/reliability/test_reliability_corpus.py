"""Every bad input of the corpus through the CLI, in process (``hmc_usd.cli.main.main``).

Each must exit with its code, print exactly one stderr line naming the file,
the prim and the problem, write nothing (no ``-o``, no temporaries) and leave
every input byte-identical.
"""

from __future__ import annotations

import hashlib
import os

import pytest

from corpus import CASES
from hmc_usd.cli.main import main


def _snapshot(d):
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(d.rglob("*"))}


def test_corpus_is_large_enough():
    assert len(CASES) >= 60, len(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_one_line_and_writes_nothing(name, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("HMC_USD_DEBUG", raising=False)
    monkeypatch.chdir(tmp_path)
    c = CASES[name](tmp_path)
    for key, value in c.env.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / c.out
    argv = [a.replace("{out}", str(out)) for a in c.argv]
    capsys.readouterr()
    before = _snapshot(tmp_path)
    if c.setup:
        c.setup()
    try:
        rc = main(argv)
    finally:
        if c.teardown:
            c.teardown()
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert rc == c.code, (rc, captured.err)
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hmc-usd: error: "), lines[0]
    for text in c.expect:
        assert text in lines[0], (text, lines[0])
    assert "Traceback" not in captured.err and "\r" not in captured.err
    assert captured.out == ""
    assert _snapshot(tmp_path) == before, "inputs must stay byte-identical and nothing may be written"
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".") and p.endswith((".usdc", ".usda", ".usd"))]
