"""`foresight serve`: the FailureMonitor beside a live policy, over openpi's websocket + msgpack protocol.

Needs the ``[serve]`` extra (websockets, msgpack). Names are imported on first use, so that
``foresight serve`` without the extra can say what to install.
"""

from __future__ import annotations

import importlib
from typing import Any

_NAMES = {
    "MonitorClient": "foresight_pl.serve.client",
    "MonitorServer": "foresight_pl.serve.server",
    "MonitorSubscriber": "foresight_pl.serve.subscriber",
    "ServeOptions": "foresight_pl.serve.protocol",
}
__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    if name not in _NAMES:
        raise AttributeError(f"module 'foresight_pl.serve' has no attribute {name!r}")
    return getattr(importlib.import_module(_NAMES[name]), name)
