"""The console script's quick exit (``hmc_usd.cli.main.entry``): exit codes, streams and log files
come out as with an ordinary exit; exit handlers run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGE = REPO / "sample_stages" / "walk_to_tall.usda"


def _entry(*args, extra: str = "") -> subprocess.CompletedProcess:
    code = ("import sys; sys.argv = ['hmc-usd'] + sys.argv[1:]\n" + extra
            + "from hmc_usd.cli.main import entry\nentry()\n")
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_exit_codes_and_the_error_line():
    done = _entry("info", "no_such_stage.usda")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("hmc-usd: error: ")
    assert _entry("--help").returncode == 0


def test_streams_log_files_and_exit_handlers_are_flushed(tmp_path):
    log, mark, late = tmp_path / "run.log", tmp_path / "atexit.txt", tmp_path / "thread.txt"
    extra = (f"import atexit; atexit.register(lambda: open({str(mark)!r}, 'w').write('ran'))\n"
             "import threading, time\n"  # a non-daemon thread still writing when the command returns
             f"threading.Thread(target=lambda: (time.sleep(1.0), open({str(late)!r}, 'w').write('done'))).start()\n")
    done = _entry("--log-file", log, "retarget", STAGE, "-t", "/World/Tall", "--frames", "1:3", "-m", "rest-pose",
                  "-o", tmp_path / "out.usdc", "--json", extra=extra)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["frame_count"] == 3  # the whole JSON document reached the pipe
    assert mark.read_text() == "ran"
    assert late.read_text() == "done"  # waited for, as an ordinary exit waits
    assert "total:" in log.read_text()  # the log file's last record
    assert (tmp_path / "out.usdc").is_file()


def test_a_commands_own_exit_code_is_kept(monkeypatch):
    """``raise click.exceptions.Exit(n)`` / ``ctx.exit(n)`` in a command: the process exits n (click returns
    it without standalone mode; it used to be dropped, so a failed batch exited 0)."""
    import sys
    import types

    import click

    from hmc_usd.cli import main as cli_main

    probe = types.ModuleType("hmc_exit_probe")

    @click.command("probe")
    @click.argument("code", type=int)
    def probe_cmd(code):
        if code:
            raise click.exceptions.Exit(code)

    probe.probe_cmd = probe_cmd
    monkeypatch.setitem(sys.modules, "hmc_exit_probe", probe)
    monkeypatch.setitem(cli_main.COMMANDS, "probe", "hmc_exit_probe:probe_cmd")
    assert cli_main.main(["probe", "3"]) == 3
    assert cli_main.main(["probe", "0"]) == 0
