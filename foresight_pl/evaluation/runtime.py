"""How evaluation's many small fits run: torch's thread count, and Lightning's per-fit banners silenced."""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Set torch's intra-op thread count for a block (None: leave it), restoring it afterwards."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Silence Lightning's per-fit banners and hints: evaluate runs dozens of small fits."""
    # Imported here, not at the top: its first import sets its loggers' levels, so it must come before the
    # override below, and `torch_threads` alone (the demo's data stage) does not need Lightning.
    import lightning.pytorch  # noqa: F401

    names = ("lightning.pytorch", "lightning.fabric", "lightning")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            # "does not have many workers", "log_every_n_steps", sanity-check hints: not actionable here.
            warnings.filterwarnings("ignore", module=r"lightning\..*")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
