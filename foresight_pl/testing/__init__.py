"""Reusable test helpers for plugin authors (importable without pytest)."""

from foresight_pl.testing.backbone_contract import check_backbone_contract
from foresight_pl.testing.head_contract import check_head_contract

__all__ = ["check_backbone_contract", "check_head_contract"]
