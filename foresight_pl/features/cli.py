"""`foresight extract`: the feature stage's command (LightningCLI predict with the feature-shard writer)."""

from __future__ import annotations

from collections.abc import Sequence


def extract_main(argv: Sequence[str]) -> int:
    """`foresight extract --config X.yaml [overrides]`: LightningCLI predict with the feature writer."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.trainer.cli import run_lightning_cli

    args = list(argv)
    if not any(a in ("-h", "--help") for a in args) and not any(a.startswith("--return_predictions") for a in args):
        # Records go to disk as they come; keeping them in memory too would grow with the data set.
        args.append("--return_predictions=false")
    run_lightning_cli(["predict", *args])
    return 0
