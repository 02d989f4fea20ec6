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
