"""-v / --log-file: status as stdlib logging records, the command's output untouched."""

from __future__ import annotations

import logging

from corpus import good
from hmc_usd.cli.main import main


def test_verbose_logs_step_timings_at_info(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    out = tmp_path / "o.usdc"
    assert main(["-v", "retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", str(out)]) == 0
    cap = capsys.readouterr()
    info = [ln for ln in cap.err.splitlines() if ln.startswith("hmc-usd: info: ")]
    steps = {ln.split(": ")[2] for ln in info}
    assert {"read stage, source and target", "method total", "write layers", "total"} <= steps, cap.err
    assert "wrote" in cap.out and "\r" not in cap.err  # the summary is output (stdout), no bar in a pipe
    assert not logging.getLogger("hmc_usd").handlers  # nothing left behind for the next in-process run


def test_quiet_by_default(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    assert main(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", str(tmp_path / "o.usdc")]) == 0
    assert capsys.readouterr().err == ""


def test_log_file_gets_records_and_the_error_line(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    log = tmp_path / "run.log"
    out = tmp_path / "o.usdc"
    assert main(["--log-file", str(log), "retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", str(out)]) == 0
    text = log.read_text()
    assert "INFO hmc_usd.cli.retarget: write layers:" in text and "DEBUG hmc_usd.progress" in text
    capsys.readouterr()
    assert main(["--log-file", str(log), "retarget", s, "-t", "/World/Nope", "-m", "rest-pose",
                 "-o", str(tmp_path / "p.usdc")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/World/Nope" in err[0]  # the console still gets exactly one line
    assert "ERROR hmc_usd: hmc-usd: error:" in log.read_text() and "/World/Nope" in log.read_text()


def test_unwritable_log_file_is_one_line(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    rc = main(["--log-file", str(tmp_path / "no" / "dir" / "x.log"), "info", s])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "x.log" in err[0] and "cannot write the log file" in err[0]
