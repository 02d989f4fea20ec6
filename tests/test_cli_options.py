"""The CLI's vocabulary: help on every option, one spelling per shared option, ``--frames``, LazyGroup."""

from __future__ import annotations

import itertools
import json

import click
from click.testing import CliRunner
import numpy as np
import pytest

from hmc_usd.cli import main as cli_main
from hmc_usd.cli.main import COMMANDS, cli, main
from hmc_usd.errors import BadInputError
from hmc_usd.usd.stage import frame_list, parse_frame_range


def _commands():
    """(path, command) for every command of the group, the ``data`` subcommands included."""
    ctx = click.Context(cli, info_name="hmc-usd")
    out = []
    stack = [("hmc-usd", cli)]
    while stack:
        path, group = stack.pop()
        for name in group.list_commands(ctx):
            cmd = group.get_command(ctx, name)
            out.append((f"{path} {name}", cmd))
            if isinstance(cmd, click.Group):
                stack.append((f"{path} {name}", cmd))
    return out


COMMAND_LIST = _commands()


def _options(cmd):
    return [p for p in cmd.params if isinstance(p, click.Option) and not p.hidden]


def test_walk_reaches_every_command():
    names = {path for path, _ in COMMAND_LIST}
    assert {f"hmc-usd {c}" for c in COMMANDS} <= names
    assert {"hmc-usd data build", "hmc-usd data preview", "hmc-usd data export-testset", "hmc-usd data info"} <= names


@pytest.mark.parametrize("path,cmd", COMMAND_LIST, ids=[p for p, _ in COMMAND_LIST])
def test_every_option_has_help(path, cmd):
    missing = [p.opts[-1] for p in _options(cmd) if not (p.help or "").strip()]
    assert not missing, f"{path}: options without help: {missing}"


@pytest.mark.parametrize("path,cmd", COMMAND_LIST, ids=[p for p, _ in COMMAND_LIST])
def test_shared_spellings(path, cmd):
    for p in _options(cmd):
        opts = set(p.opts) | set(p.secondary_opts)
        assert "--out" not in opts, f"{path}: --out (use -o/--output)"
        if "--json" in opts:
            assert p.is_flag and p.name == "as_json", f"{path}: --json must be a flag"
        if "-o" in opts or "--output" in opts:
            assert {"-o", "--output"} <= opts and p.name == "output", f"{path}: -o and --output go together"
        if "-q" in opts or "--quiet" in opts:
            assert {"-q", "--quiet"} <= opts and p.is_flag, f"{path}: -q/--quiet is a flag"
        if "--frames" in opts:
            assert p.metavar.startswith("A:B"), f"{path}: --frames is a time range"
        if "--cases" in opts:
            assert isinstance(p.type, click.Path), f"{path}: --cases is a case directory (counts: --case-count)"


def test_help_hides_aliases():
    for args, alias in ((["train", "--help"], "--out"), (["data", "export-testset", "--help"], "--frames")):
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 0, result.output
        assert alias + " " not in result.output and "--output" in result.output


# -- --frames ----------------------------------------------------------------------------------------------------

#: spec → the time codes it selects (end included).
FRAME_SPECS = {
    "10": [10],
    "1:5": [1, 2, 3, 4, 5],
    "5:5": [5],
    "-3:-1": [-3, -2, -1],
    "1:10x2": [1, 3, 5, 7, 9],
    "1:9x2": [1, 3, 5, 7, 9],
    "1:10:2": [1, 3, 5, 7, 9],
    "0:1x0.25": [0, 0.25, 0.5, 0.75, 1],
    "0:1:0.25": [0, 0.25, 0.5, 0.75, 1],
    "1:10x2.5": [1, 3.5, 6, 8.5],
    "1.5:3.5x0.5": [1.5, 2, 2.5, 3, 3.5],
    "1e1:1.2e1": [10, 11, 12],
    " 1 : 3 ": [1, 2, 3],
    "1:3x5": [1],
}


@pytest.mark.parametrize("spec", sorted(FRAME_SPECS))
def test_frame_specs(spec):
    np.testing.assert_allclose(frame_list(spec), FRAME_SPECS[spec], atol=1e-12)
    r = parse_frame_range(spec)
    assert r.stepped == ("x" in spec or spec.count(":") == 2)


@pytest.mark.parametrize("start,end,step", list(itertools.product([0, 1, -2.5], [3, 7.5], [1, 2, 0.5, 3])))
def test_usd_and_older_spellings_agree(start, end, step):
    from pxr import UsdUtils

    expected = start + step * np.arange(int(np.floor((end - start) / step + 1e-9)) + 1)
    usd = [t.GetValue() for t in UsdUtils.TimeCodeRange.CreateFromFrameSpec(f"{start}:{end}x{step}")]
    for spec in (f"{start}:{end}x{step}", f"{start}:{end}:{step}"):
        np.testing.assert_allclose(frame_list(spec), expected, atol=1e-9)
        np.testing.assert_allclose(frame_list(spec), usd, atol=1e-9)


@pytest.mark.parametrize("spec,message", [
    ("", "--frames must be"), ("a:b", "'a:b'"), ("1:", "'1:'"), (":5", "':5'"), ("1:2:3:4", "'1:2:3:4'"),
    ("1x2", "'1x2'"), ("1:10X2", "'1:10X2'"), ("1:10x2:3", "'1:10x2:3'"), ("1:3x", "'1:3x'"),
    ("inf", "'inf'"), ("nan:4", "'nan:4'"), ("1e400", "finite"),
    ("5:1", "before start"), ("101:1", "ranges run forward: 1:101"), ("10:1x-1", "before start"),
    ("1:5:0", "step must be > 0"), ("1:10x0", "step must be > 0"), ("1:5:-1", "step must be > 0"),
])
def test_bad_frame_specs(spec, message):
    with pytest.raises(BadInputError, match=None) as info:
        parse_frame_range(spec)
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("command", [["retarget", "nothing.usda", "-t", "/World/T"], ["preview", "nothing.usda",
                                                                                       "-o", "x.png"], ["eval"]])
def test_bad_frames_is_a_usage_error_before_any_work(command, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*command, "--frames", "1:"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'1:'" in err[0] and err[0].startswith("hmc-usd: error:"), err
    assert list(tmp_path.iterdir()) == []


def test_preview_frames_lists():
    from hmc_usd.cli.options import parse_frame_spec

    np.testing.assert_array_equal(parse_frame_spec("1,3,6", lists=True), [1, 3, 6])
    assert parse_frame_spec("1:6x2", lists=True).step == 2
    for bad in ("1,b", ",", "1,nan"):
        with pytest.raises(BadInputError, match="--frames must be"):
            parse_frame_spec(bad, lists=True)
    with pytest.raises(BadInputError):
        parse_frame_spec("1,3")  # a list only where the command takes one


# -- hidden aliases ----------------------------------------------------------------------------------------------

def _params(cmd, args):
    return cmd.make_context(cmd.name, list(args)).params


def test_train_out_alias(caplog):
    train = cli.get_command(None, "train")
    assert str(_params(train, ["-o", "run"])["output"]) == "run"
    with caplog.at_level("WARNING", logger="hmc_usd"):
        assert str(_params(train, ["--out", "run"])["output"]) == "run"
    assert "--out is deprecated; use -o/--output" in caplog.text


def test_eval_json_path_alias(caplog):
    ev = cli.get_command(None, "eval")
    p = _params(ev, ["--json"])
    assert p["as_json"] and p["output"] is None
    with caplog.at_level("WARNING", logger="hmc_usd"):
        p = _params(ev, ["--json", "eval.json", "-q"])
    assert not p["as_json"] and str(p["output"]) == "eval.json" and p["quiet"]
    assert "--json PATH is deprecated" in caplog.text
    p = _params(ev, ["--json=r.json", "--markdown"])
    assert str(p["output"]) == "r.json" and p["markdown"]
    assert _params(ev, ["--json", "-"])["as_json"]
    assert _params(ev, ["--json", "--markdown"])["as_json"]


def test_export_testset_frames_alias():
    data = cli.get_command(None, "data")
    export = data.get_command(None, "export-testset")
    assert _params(export, ["--frame-count", "3"])["n_frames"] == 3
    assert _params(export, ["--frames", "4"])["n_frames"] == 4


def test_export_testset_cases_alias(caplog):
    export = cli.get_command(None, "data").get_command(None, "export-testset")
    assert _params(export, ["--case-count", "3"])["n_cases"] == 3
    with caplog.at_level("WARNING", logger="hmc_usd"):
        assert _params(export, ["--cases", "4"])["n_cases"] == 4
    assert "--cases is deprecated; use --case-count" in caplog.text
    result = CliRunner().invoke(cli, ["data", "export-testset", "--help"])
    assert "--case-count" in result.output and "--cases " not in result.output


def test_eval_command_line_records_output():
    from hmc_usd.cli.eval import _command

    line = _command(["rest-pose"], ["real"], ["ret", "rec", "cyc"], None, (), "1:10x2", "out/r.json", None, None)
    assert line == "hmc-usd eval --methods rest-pose --sets real --frames 1:10x2 -o out/r.json"


# -- LazyGroup ---------------------------------------------------------------------------------------------------

@pytest.fixture
def broken_commands(monkeypatch):
    commands = dict(COMMANDS, ghost="hmc_usd.cli.no_such_module:ghost_cmd",
                    shaky="hmc_usd.cli.info:no_such_attr")
    monkeypatch.setattr(cli_main, "COMMANDS", commands)
    return commands


def test_lazy_group_missing_module_fails_loudly(broken_commands, capsys):
    assert main(["ghost", "x"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "command 'ghost' is unavailable: its module hmc_usd.cli.no_such_module is missing" in err[0]
    assert main(["shaky"]) == 1
    assert "hmc_usd.cli.info has no no_such_attr" in capsys.readouterr().err


def test_lazy_group_help_lists_broken_commands(broken_commands, capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "ghost" in out and "unavailable" in out and "retarget" in out


def test_lazy_group_dependency_import_error_is_named(monkeypatch, capsys):
    import importlib

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "hmc_usd.cli.coarsen":
            raise ModuleNotFoundError("No module named 'scipy'", name="scipy")
        return real(name, *a, **k)

    monkeypatch.setattr(cli_main.importlib, "import_module", fake)
    assert main(["coarsen", "x.usda", "-p", "/X", "-o", "y.usda"]) == 1
    err = capsys.readouterr().err
    assert "command 'coarsen' is unavailable: importing hmc_usd.cli.coarsen failed" in err and "scipy" in err


def test_json_flag_commands_print_json(tmp_path, capsys):
    from usd_fixtures import make_target_stage

    stage = make_target_stage(tmp_path / "t.usda")
    assert main(["info", str(stage), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)
