"""Reusable test helpers for plugin authors (importable without pytest)."""

from foresight_pl.testing.backbone_contract import check_backbone_contract

__all__ = ["check_backbone_contract"]
