"""World-model backbones: the Backbone interface and the built-in V-JEPA 2 implementation."""

from foresight_pl.backbones.base import Backbone

__all__ = ["Backbone"]
