"""LightningCLI subclass behind `foresight fit|validate|test|predict`."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

from foresight_pl.errors import ForesightError


class ForesightCLI(LightningCLI):
    """LightningCLI over any LightningModule / LightningDataModule named by class_path in the config."""

    def before_instantiate_classes(self) -> None:
        """Resolve `auto` dimensions (action_dim, chunk_len, state_dim, exec_horizon, img_size) from data.shards."""
        from foresight_pl.data.auto_dims import resolve_config_auto

        resolve_config_auto(self.config[self.subcommand] if self.subcommand else self.config)

    def instantiate_classes(self) -> None:
        """Instantiate model, data and trainer; a ForesightError raised inside surfaces as itself."""
        try:
            super().instantiate_classes()
        except (Exception, SystemExit) as err:
            # jsonargparse folds errors raised in __init__ into a parser error; keep ours readable.
            cause = _foresight_cause(err)
            if cause is None:
                raise
            raise cause from None


def _foresight_cause(err: BaseException) -> ForesightError | None:
    seen: set[int] = set()
    stack = [err]
    while stack:
        e = stack.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, ForesightError):
            return e
        stack += [e.__cause__, e.__context__]
    return None


def run_lightning_cli(args: list[str]) -> ForesightCLI:
    """Parse `args` (verb first) and run it: models and data modules are chosen by class_path.

    A class_path may be a plugin's entry-point name (`class_path: cosmos_ac`): names are resolved through
    the registries before jsonargparse sees the config, and a misspelt name or dotted path fails with a
    "did you mean" (foresight_pl.registry.resolve_cli_args).
    """
    from foresight_pl.registry import resolve_cli_args

    resolved = resolve_cli_args(list(args))
    with warnings.catch_warnings():
        # Sub-commands such as `extract` rewrite their argv into a Lightning verb on purpose.
        warnings.filterwarnings("ignore", message=".*LightningCLI's args parameter is intended.*")
        return _build(args if resolved == list(args) else resolved)


def _build(args: list[str]) -> ForesightCLI:
    return ForesightCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        # predict (`foresight extract`) has no log directory of its own: saving config.yaml would litter
        # the working directory, so only training/evaluation verbs save their resolved config.
        save_config_callback=None if args[:1] == ["predict"] else SaveConfigCallback,
        # Modules configure their own optimisers (paper hyper-parameters); YAML optimizer groups are off.
        auto_configure_optimizers=False,
        # When called from the console script the args are sys.argv[1:]; passing them again only makes
        # LightningCLI warn. DDP re-launches the same sys.argv in every rank, so both paths agree.
        args=None if args == sys.argv[1:] else args,
    )


def fit_main(argv: Sequence[str]) -> None:
    """`foresight fit --config X.yaml [overrides]`: Trainer.fit of the model and data named by class_path."""
    run_lightning_cli(["fit", *argv])


def validate_main(argv: Sequence[str]) -> None:
    """`foresight validate`: Trainer.validate."""
    run_lightning_cli(["validate", *argv])


def test_main(argv: Sequence[str]) -> None:
    """`foresight test`: Trainer.test."""
    run_lightning_cli(["test", *argv])


def predict_main(argv: Sequence[str]) -> None:
    """`foresight predict`: Trainer.predict."""
    run_lightning_cli(["predict", *argv])
