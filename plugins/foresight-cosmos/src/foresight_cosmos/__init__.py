"""Cosmos-Predict2.5 action-conditioned (AC) world model as a foresight-pl backbone (entry point `cosmos_ac`).

Import-light on purpose: diffusers and peft are imported by the modules that use them, so listing
plugins (`foresight plugins`) stays fast.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
