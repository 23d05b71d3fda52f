"""LightningCLI subclass behind `foresight fit|validate|test|predict`."""

from __future__ import annotations

import sys

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI


class ForesightCLI(LightningCLI):
    """LightningCLI over any LightningModule / LightningDataModule named by class_path in the config."""


def run_lightning_cli(args: list[str]) -> ForesightCLI:
    """Parse `args` (verb first) and run it: models and data modules are chosen by class_path."""
    return ForesightCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        # Modules configure their own optimisers (paper hyper-parameters); YAML optimizer groups are off.
        auto_configure_optimizers=False,
        # When called from the console script the args are sys.argv[1:]; passing them again only makes
        # LightningCLI warn. DDP re-launches the same sys.argv in every rank, so both paths agree.
        args=None if args == sys.argv[1:] else args,
    )
