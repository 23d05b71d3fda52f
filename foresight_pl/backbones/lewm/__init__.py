"""LeWorldModel (LeWM): a JEPA world model trained end to end from pixels (encoder, predictor, SIGReg)."""

from foresight_pl.backbones.lewm.backbone import LeWMBackbone
from foresight_pl.backbones.lewm.sigreg import sigreg

__all__ = ["LeWMBackbone", "sigreg"]
