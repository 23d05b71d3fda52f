"""Fixtures of the plugin's tests: one torch thread (shared 2-core CI machine) and the tiny backbone."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny():
    """The tiny random backbone of tiny_for_tests (seeded), in eval mode."""
    from foresight_cosmos.backbone import CosmosACBackbone

    torch.manual_seed(0)
    return CosmosACBackbone.tiny_for_tests().eval()
