"""V-JEPA 2 encoder and V-JEPA 2-AC predictor (specs/vjepa2.md), compatible with the official checkpoints."""

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.backbones.vjepa2.presets import ENCODER_PRESETS, PREDICTOR_PRESETS

__all__ = ["ENCODER_PRESETS", "PREDICTOR_PRESETS", "ACPredictor", "VJEPA2Encoder"]
