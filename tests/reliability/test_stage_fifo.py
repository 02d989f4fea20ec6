"""A stage that is, or composes, a FIFO is one line (exit 2), never a hang: retarget, info, preview.

Each case is bounded: a watchdog opens the FIFO's writing end after 30 s, so a regression fails
(the command then reads an empty layer) instead of hanging the suite.
"""

from __future__ import annotations

import os
import threading
import time

import pytest

from hmc_usd.cli.main import main


def _watchdog(fifo, seconds=30.0):
    def release():
        time.sleep(seconds)
        try:
            fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            os.close(fd)
        except OSError:
            pass

    t = threading.Thread(target=release, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("command", [
    ["retarget", "{stage}", "-t", "/World/Tall", "-o", "{out}"],
    ["info", "{stage}"],
    ["preview", "{stage}", "-o", "{png}"],
])
@pytest.mark.parametrize("where", ["sublayer", "itself"])
def test_a_fifo_layer_is_one_line_not_a_hang(tmp_path, capsys, command, where):
    fifo = tmp_path / "layer.usda"
    os.mkfifo(fifo)
    _watchdog(fifo)
    if where == "sublayer":
        stage = tmp_path / "shot.usda"
        stage.write_text('#usda 1.0\n(\n    subLayers = [@./layer.usda@]\n)\n')
    else:
        stage = fifo
    args = [a.format(stage=stage, out=tmp_path / "o.usdc", png=tmp_path / "o.png") for a in command]
    t0 = time.monotonic()
    rc = main(args)
    err = capsys.readouterr().err.strip()
    assert time.monotonic() - t0 < 25, "waited on the FIFO"
    assert rc == 2, err
    assert "not a regular file" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o.usdc").exists() and not (tmp_path / "o.png").exists()
