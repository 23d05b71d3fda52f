"""The `foresight` console script: one table from every verb to its stage's entry function."""

from __future__ import annotations

import contextlib
import importlib
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NoReturn

from foresight_pl.errors import ConfigError, ForesightError, foresight_cause

# The one verb table, in pipeline order (litgpt's style): verb -> (its stage's entry function, one line of
# help). Every entry function takes the verb's remaining argv; modules are imported only when their verb runs,
# so `foresight --help` and the light verbs never pay for torch / Lightning.
VERBS: dict[str, tuple[str, str]] = {
    "data": ("foresight_pl.data.cli:main", "make, convert, validate, inspect and split rollout shards"),
    "fit": ("foresight_pl.trainer.cli:fit_main", "train the AC predictor or a failure detector from a config"),
    "cache-tokens": ("foresight_pl.predictor.cli:cache_tokens_main", "precompute encoder tokens for AC training"),
    "extract": ("foresight_pl.features.cli:extract_main", "extract world-model features z_h / z_p to feature shards"),
    "evaluate": ("foresight_pl.evaluation.cli:main", "3-fold protocol: train, calibrate, test, α sweep, report"),
    "deploy": ("foresight_pl.evaluation.deploy:main", "cross-fit one detector on every rollout for the monitor"),
    "monitor": ("foresight_pl.monitor.cli:main", "replay an episode through the online FailureMonitor"),
    "serve": ("foresight_pl.serve.cli:main", "serve the monitor beside a live policy (openpi websocket protocol)"),
    "validate": ("foresight_pl.trainer.cli:validate_main", "run the validation loop of a trained model"),
    "test": ("foresight_pl.trainer.cli:test_main", "run the test loop of a trained model"),
    "predict": ("foresight_pl.trainer.cli:predict_main", "run the predict loop of a trained model"),
    "plugins": ("foresight_pl.cli:plugins_main", "list registered backbones and detector heads"),
    "demo": ("foresight_pl.demo:main", "run the whole pipeline on generated demo data"),
}


def _resolve(target: str) -> Callable[[Sequence[str]], int | None]:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _usage() -> str:
    lines = ["usage: foresight <verb> [options]", "", "verbs:"]
    lines += [f"  {name:<13} {text}" for name, (_, text) in VERBS.items()]
    lines += ["", "Run `foresight <verb> --help` for the options of one verb."]
    return "\n".join(lines)


def plugins_main(argv: Sequence[str] = ()) -> int:
    """Print group -> name -> distribution==version -> object path for every plugin, each loaded and checked."""
    # deferred: jsonargparse only when the verb runs, so its --help stays fast
    from jsonargparse import ArgumentParser

    from foresight_pl.errors import PluginError
    from foresight_pl.registry import BACKBONES, DETECTORS

    ArgumentParser(prog="foresight plugins", description=plugins_main.__doc__).parse_args(list(argv))
    problems: dict[tuple[str, str], str] = {}
    rows = []
    for registry in (BACKBONES, DETECTORS):
        problems.update({(registry.group, n): why for n, why in registry.problems().items()})
        rows += registry.infos()
    group = None
    for row in rows:
        if row.group != group:
            group = row.group
            print(group)
        why = problems.get((row.group, row.name))
        mark = why.split(":", 1)[0].upper() if why else "ok"
        print(f"  {row.name:<14} {mark:<10} {row.distribution}=={row.version:<10} {row.value}")
    for (group, name), why in problems.items():
        print(f"{group} {name}: {why}", file=sys.stderr)
    if not rows:
        print("no plugins registered (is foresight-pl installed with `pip install -e .`?)")
    if problems:
        names = ", ".join(f"{n} ({why.split(':', 1)[0]})" for (_, n), why in problems.items())
        raise PluginError(f"foresight plugins: {len(problems)} plugin problem(s): {names}; details above")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; ForesightErrors print their message and exit with code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if not argv or argv[0] in {"-h", "--help", "help"}:
            print(_usage())
            return 0
        verb, rest = argv[0], argv[1:]
        if verb not in VERBS:
            print(f"foresight: unknown command {verb!r}\n\n{_usage()}", file=sys.stderr)
            return 2
        with _one_line_parser_errors():
            return int(_resolve(VERBS[verb][0])(rest) or 0)
    except Exception as err:
        cause = foresight_cause(err)
        if cause is None:
            raise
        _close_progress_bars()
        print(f"foresight: error: {user_message(cause)}", file=sys.stderr)
        return 2


@contextlib.contextmanager
def _one_line_parser_errors() -> Iterator[None]:
    """Turn a jsonargparse parse error (unknown key, wrong type, missing config file) into one ConfigError line
    instead of a 50-line usage dump; `--help` still prints the full usage."""
    import jsonargparse

    original = jsonargparse.ArgumentParser.error

    def error(self: Any, message: str, ex: Exception | None = None) -> NoReturn:
        if not self.exit_on_error:  # an inner parser jsonargparse tries and catches: keep its behaviour
            original(self, message, ex)
        prog = self.prog.replace(" [options]", "")
        raise ConfigError(f"{prog}: {' '.join(str(message).split())} (all options: {prog} --help)")

    jsonargparse.ArgumentParser.error = error  # type: ignore[method-assign]
    try:
        yield
    finally:
        jsonargparse.ArgumentParser.error = original  # type: ignore[method-assign]


def _close_progress_bars() -> None:
    """Close every open tqdm bar, so the error line starts a line of its own (`^foresight: error:` matches)."""
    tqdm = sys.modules.get("tqdm")  # only if a command imported it
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.close()


# torch's DataLoader re-raises a worker's exception as the same type with the message
# "Caught DataError in DataLoader worker process 0.\nOriginal Traceback (most recent call last): ...",
# ending in the line "foresight_pl.errors.DataError: <our message>".
_WORKER_RE = re.compile(r"^Caught \w+ in DataLoader worker process \d+\.\nOriginal Traceback", re.S)


def user_message(err: ForesightError) -> str:
    """The one-line message of a ForesightError, also when torch re-raised it from a DataLoader worker."""
    text = str(err)
    if _WORKER_RE.match(text):
        name = type(err).__name__
        lines = text.rstrip().splitlines()
        for i in range(len(lines) - 1, -1, -1):
            head, sep, rest = lines[i].partition(f"{name}: ")
            if sep and (head == "" or head.endswith(".")) and " " not in head:
                # the message and any lines it continues on (validate lists problems), never the traceback
                return "\n".join([rest, *lines[i + 1 :]]).strip()
    return text


def console_main() -> None:
    """setuptools console-script wrapper that turns main()'s return value into the exit code."""
    sys.exit(main())


if __name__ == "__main__":
    console_main()
