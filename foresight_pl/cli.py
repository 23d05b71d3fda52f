"""The `foresight` console script: own sub-commands plus the Lightning verbs through LightningCLI."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Sequence

from foresight_pl.errors import ForesightError

# Sub-commands that need no model are dispatched here, before LightningCLI (Lightning#20374):
# name -> ("module:function", one-line help). Each function takes the remaining argv.
COMMANDS: dict[str, tuple[str, str]] = {
    "data": ("foresight_pl.data.cli:main", "make, convert, validate, inspect and split rollout shards"),
    "plugins": ("foresight_pl.cli:plugins_main", "list registered backbones and detector heads"),
    "extract": ("foresight_pl.features.extraction:extract_main", "extract world-model features (LightningCLI predict)"),
    "evaluate": ("foresight_pl.evaluation.cli:main", "3-fold protocol: train, calibrate, test, α sweep, report"),
    "demo": ("foresight_pl.demo:main", "run the whole pipeline on generated demo data"),
    "cache-tokens": ("foresight_pl.predictor.cli:cache_tokens_main", "precompute encoder tokens for AC training"),
    "monitor": ("foresight_pl.monitor.cli:main", "replay an episode through the online FailureMonitor"),
}

# Verbs that go to LightningCLI (each is a Trainer method).
LIGHTNING_VERBS = {
    "fit": "train a model (AC predictor or failure detector) from a config",
    "validate": "run the validation loop of a trained model",
    "test": "run the test loop of a trained model",
    "predict": "run the predict loop of a trained model",
}


def _resolve(target: str) -> Callable[[Sequence[str]], int | None]:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _usage() -> str:
    lines = ["usage: foresight <command> [options]", "", "commands:"]
    for name, (_, text) in COMMANDS.items():
        lines.append(f"  {name:<10} {text}")
    for name, text in LIGHTNING_VERBS.items():
        lines.append(f"  {name:<10} {text} (LightningCLI: foresight {name} --help)")
    lines.append("")
    lines.append("Run `foresight <command> --help` for the options of one command.")
    return "\n".join(lines)


def plugins_main(argv: Sequence[str] = ()) -> int:
    """Print group -> name -> distribution==version -> object path for every plugin."""
    import argparse

    from foresight_pl.registry import plugin_table

    argparse.ArgumentParser(prog="foresight plugins", description=plugins_main.__doc__).parse_args(list(argv))
    rows = plugin_table()
    group = None
    for row in rows:
        if row.group != group:
            group = row.group
            print(group)
        print(f"  {row.name:<14} {row.distribution}=={row.version:<10} {row.value}")
    if not rows:
        print("no plugins registered (is foresight-pl installed with `pip install -e .`?)")
    return 0


def lightning_main(argv: Sequence[str]) -> None:
    """Run LightningCLI on `argv` (the verb first)."""
    from foresight_pl.trainer.cli import run_lightning_cli

    run_lightning_cli(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; ForesightErrors print their message and exit with code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if not argv or argv[0] in {"-h", "--help", "help"}:
            print(_usage())
            return 0
        command, rest = argv[0], argv[1:]
        if command in COMMANDS:
            code = _resolve(COMMANDS[command][0])(rest)
            return int(code or 0)
        if command in LIGHTNING_VERBS:
            lightning_main(argv)
            return 0
        print(f"foresight: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    except ForesightError as err:
        print(f"foresight: error: {err}", file=sys.stderr)
        return 2


def console_main() -> None:
    """setuptools console-script wrapper that turns main()'s return value into the exit code."""
    sys.exit(main())


if __name__ == "__main__":
    console_main()
