"""LightningCLI subclass behind `foresight fit|validate|test|predict`."""

from __future__ import annotations

import itertools
import sys
import warnings
from collections.abc import Sequence
from typing import Any

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

from foresight_pl.errors import CheckpointError, ConfigError, foresight_cause


class ForesightCLI(LightningCLI):
    """LightningCLI over any LightningModule / LightningDataModule named by class_path in the config."""

    def before_instantiate_classes(self) -> None:
        """Resolve `auto` dimensions (action_dim, chunk_len, state_dim, exec_horizon, img_size) from data.shards."""
        # deferred: loaded when the command runs, so its --help stays fast
        from foresight_pl.data.auto_dims import resolve_config_auto

        resolve_config_auto(self.config[self.subcommand] if self.subcommand else self.config)

    def instantiate_classes(self) -> None:
        """Instantiate model, data and trainer; a ForesightError raised inside surfaces as itself."""
        try:
            super().instantiate_classes()
        except (Exception, SystemExit) as err:
            # jsonargparse folds errors raised in __init__ into a parser error; keep ours readable.
            cause = foresight_cause(err)
            if cause is None:
                raise
            raise cause from None

    def _parse_ckpt_path(self) -> None:
        """Check --ckpt_path before Lightning reads it: weights only, a Lightning checkpoint, one-line errors."""
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and str(ckpt_path) not in _LIGHTNING_CKPT_ALIASES:
            # deferred: loaded when the command runs, so its --help stays fast
            from foresight_pl.io.checkpoints import read_lightning_checkpoint

            read_lightning_checkpoint(ckpt_path, "--ckpt_path checkpoint")
        try:
            super()._parse_ckpt_path()
        except (SystemExit, ConfigError) as err:  # jsonargparse rejected the hyper-parameters in the file
            # (a parser error is a ConfigError under `foresight`'s one-line parser errors, SystemExit otherwise)
            raise CheckpointError(
                f"--ckpt_path checkpoint {str(ckpt_path)!r}: its recorded hyper-parameters do not fit the configured "
                "model (another model class or options it does not accept)"
            ) from err

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        """Lightning's kwargs for Trainer.<subcommand>, with weights_only=True for any checkpoint it loads."""
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if "weights_only" in self._subcommand_method_arguments.get(subcommand, ()):
            kwargs["weights_only"] = True  # never unpickle code from --ckpt_path, whatever torch's default
        return kwargs

    def _run_subcommand(self, subcommand: str) -> None:
        """Run the verb; a checkpoint whose weights do not fit the model is a CheckpointError naming the file."""
        try:
            super()._run_subcommand(subcommand)
        except RuntimeError as err:
            ckpt_path = self.config_init[subcommand].get("ckpt_path")
            if ckpt_path and "Error(s) in loading state_dict" in str(err):
                first = str(err).strip().splitlines()
                detail = " ".join(line.strip() for line in first[1:3])
                raise CheckpointError(
                    f"--ckpt_path checkpoint {str(ckpt_path)!r} does not match the configured model: {detail}"
                ) from None
            raise


# Lightning's special --ckpt_path values (resolved by the Trainer, not files).
_LIGHTNING_CKPT_ALIASES = {"last", "best", "hpc", "registry"}


def run_lightning_cli(args: list[str]) -> ForesightCLI:
    """Parse `args` (verb first) and run it: models and data modules are chosen by class_path.

    A config file with a top-level `base: FILE` is merged on top of that file first (trainer/config_base.py).
    A class_path may be a plugin's entry-point name (`class_path: cosmos_ac`): names are resolved through
    the registries before jsonargparse sees the config, and a misspelt name or dotted path fails with a
    "did you mean" (foresight_pl.registry.resolve_cli_args).
    """
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.registry import resolve_cli_args
    from foresight_pl.trainer.config_base import expand_config_bases

    resolved = resolve_cli_args(expand_config_bases(list(args)))
    _check_auto(resolved)
    with warnings.catch_warnings():
        # Sub-commands such as `extract` rewrite their argv into a Lightning verb on purpose.
        warnings.filterwarnings("ignore", message=".*LightningCLI's args parameter is intended.*")
        return _build(args if resolved == list(args) else resolved)


def _check_auto(args: list[str]) -> None:
    """Refuse, with the fix, an `auto` in a --config for a parameter whose type has no 'auto' (docs/plugins.md)."""
    from pathlib import Path

    import yaml

    from foresight_pl.data.auto_dims import check_auto_types

    for key, value in itertools.pairwise(args):
        if key != "--config":
            continue
        is_file = "\n" not in value and len(value) < 4096 and Path(value).is_file()
        try:
            config = yaml.safe_load(Path(value).read_text() if is_file else value)
        except (OSError, yaml.YAMLError):
            continue  # jsonargparse reports an unreadable config
        check_auto_types(config, f"config {value}" if is_file else "config")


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
