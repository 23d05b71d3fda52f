"""foresight-pl: tell a robot team, while a rollout still runs, that it is heading for failure."""

from foresight_pl.errors import CheckpointError, ConfigError, DataError, ForesightError

__version__ = "0.1.0"
__all__ = ["CheckpointError", "ConfigError", "DataError", "ForesightError", "__version__"]
