"""`foresight evaluate --config configs/eval/<name>.yaml [--key value ...]`: the 3-fold protocol and report."""

from __future__ import annotations

from collections.abc import Sequence

from foresight_pl.evaluation.config import parse_eval_config


def print_summary(outputs) -> None:
    """Print the results table and where every report file is."""
    print()
    print(outputs.files["md"].read_text().rstrip())
    print()
    print(f"report: {outputs.output_dir}")
    for key in ("md", "csv", "json", "sweep", "scores", "run"):
        print(f"  {key:<7} {outputs.files[key]}")
    if outputs.figures:
        print(f"  figures {outputs.output_dir / 'figures'} ({len(outputs.figures)} files)")


def main(argv: Sequence[str] = ()) -> int:
    """Parse the eval config, run the protocol, print the table; ForesightErrors reach the CLI dispatcher."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.evaluation.protocol import run_evaluation

    cfg = parse_eval_config(list(argv))
    outputs = run_evaluation(cfg)
    print_summary(outputs)
    return 0
