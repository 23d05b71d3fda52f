"""The console script: help, plugin listing, error handling without tracebacks."""

from __future__ import annotations

import subprocess
import sys

from foresight_pl.cli import main


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "foresight_pl", *args], capture_output=True, text=True, timeout=timeout
    )


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("data", "plugins", "demo", "fit", "validate", "test", "predict"):
        assert f"  {command} " in out


def test_unknown_command_exits_2(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


def test_plugins_lists_group_name_distribution_and_path(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "foresight_pl.backbones" in out and "foresight_pl.detectors" in out
    assert "foresight_pl.backbones.vjepa2.backbone:VJEPA2Backbone" in out
    assert "foresight-pl==0.1.0" in out


def test_fit_help_works_through_console_script():
    result = _run("fit", "--help")
    assert result.returncode == 0, result.stderr
    assert "--trainer.max_epochs" in result.stdout and "--model" in result.stdout


# One option each verb's --help must show: proof that the verb's own parser answered, not a generic one.
HELP_SHOWS = {
    "data": "synth",
    "fit": "--trainer.max_epochs",
    "cache-tokens": "--batch-frames",
    "extract": "--trainer.callbacks",
    "evaluate": "--methods",
    "deploy": "--method",
    "monitor": "replay",
    "serve": "--policy-timeout",
    "validate": "--ckpt_path",
    "test": "--ckpt_path",
    "predict": "--return_predictions",
    "plugins": "--help",
    "demo": "--pretrain-episodes",
}


def test_every_verb_is_in_the_table_and_the_top_help():
    from foresight_pl.cli import VERBS, _usage

    assert set(VERBS) == set(HELP_SHOWS)
    usage = _usage()
    for verb, (_, text) in VERBS.items():
        assert f"  {verb:<13} {text}" in usage


def test_every_verb_help_works(capsys):
    for verb, shown in HELP_SHOWS.items():
        try:
            code = main([verb, "--help"])
        except SystemExit as exit_:  # argparse-style parsers exit after printing help
            code = exit_.code
        out = capsys.readouterr().out
        assert code in (0, None), verb
        assert "usage:" in out and shown in out, (verb, out[:300])
