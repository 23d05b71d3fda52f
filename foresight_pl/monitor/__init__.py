"""Stage 6: deployment: the online FailureMonitor, checkpoint loading and episode replay."""

from foresight_pl.monitor.failure_monitor import FailureMonitor, MonitorStep, load_backbone, load_detector

__all__ = ["FailureMonitor", "MonitorStep", "load_backbone", "load_detector"]
