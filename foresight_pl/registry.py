"""Entry-point registries for backbones and detector heads: lazy, shared by built-ins and plugins."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from foresight_pl.errors import PluginError

BACKBONE_GROUP = "foresight_pl.backbones"
DETECTOR_GROUP = "foresight_pl.detectors"


@dataclass(frozen=True)
class PluginInfo:
    """One registered plugin: its entry-point name, distribution and object path."""

    group: str
    name: str
    distribution: str
    version: str
    value: str


class Registry:
    """Name → class lookup over one entry-point group; imports a plugin only when it is asked for."""

    def __init__(self, group: str, kind: str, base_path: str) -> None:
        self.group = group
        self.kind = kind
        # The base class is named by path so that importing the registry stays cheap.
        self._base_path = base_path
        self._cache: dict[str, type] = {}

    def _entry_points(self) -> dict[str, list[EntryPoint]]:
        # Re-read on every call so packages installed after import (tests, notebooks) are seen.
        found: dict[str, list[EntryPoint]] = {}
        for ep in entry_points(group=self.group):
            found.setdefault(ep.name, []).append(ep)
        return found

    def names(self) -> list[str]:
        """Sorted names of every registered plugin of this group."""
        return sorted(self._entry_points())

    def infos(self) -> list[PluginInfo]:
        """Name, distribution, version and object path of every registered plugin."""
        rows = []
        for name, eps in sorted(self._entry_points().items()):
            for ep in eps:
                dist = ep.dist
                rows.append(
                    PluginInfo(
                        self.group,
                        name,
                        dist.name if dist is not None else "?",
                        dist.version if dist is not None else "?",
                        ep.value,
                    )
                )
        return rows

    def _base(self) -> type:
        module_name, _, attr = self._base_path.partition(":")
        module = __import__(module_name, fromlist=[attr])
        return getattr(module, attr)

    def get(self, name: str) -> type:
        """The class registered as `name`; unknown names raise a PluginError suggesting close ones."""
        if name in self._cache:
            return self._cache[name]
        available = self._entry_points()
        if name not in available:
            close = difflib.get_close_matches(name, list(available), n=3, cutoff=0.5)
            hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            listing = ", ".join(
                f"{n} ({eps[0].dist.name if eps[0].dist else '?'})" for n, eps in sorted(available.items())
            )
            raise PluginError(
                f"Unknown {self.kind} {name!r}.{hint} Available: {listing or 'none'}. "
                f"Third-party {self.kind}s register under the entry-point group {self.group!r}."
            )
        eps = available[name]
        if len({(ep.value, ep.dist.name if ep.dist else None) for ep in eps}) > 1:
            dists = ", ".join(f"{ep.dist.name if ep.dist else '?'} ({ep.value})" for ep in eps)
            raise PluginError(f"{self.kind} {name!r} is registered by more than one distribution: {dists}.")
        ep = eps[0]
        dist_name = ep.dist.name if ep.dist else "?"
        try:
            obj = ep.load()
        except Exception as err:  # any import failure of a plugin is reported with its origin
            raise PluginError(f"{self.kind} {name!r} from {dist_name!r} ({ep.value}) failed to import: {err}") from err
        base = self._base()
        if not (isinstance(obj, type) and issubclass(obj, base)):
            raise PluginError(
                f"{self.kind} {name!r} from {dist_name!r} ({ep.value}) must be a subclass of "
                f"{base.__module__}.{base.__qualname__}, found {obj!r}."
            )
        self._cache[name] = obj
        return obj

    def create(self, name: str, **kwargs: Any) -> Any:
        """Instantiate the plugin registered as `name` with keyword arguments."""
        return self.get(name)(**kwargs)


BACKBONES = Registry(BACKBONE_GROUP, "backbone", "foresight_pl.backbones.base:Backbone")
DETECTORS = Registry(DETECTOR_GROUP, "detector head", "foresight_pl.detectors.base:DetectorHead")


def plugin_table() -> list[PluginInfo]:
    """Every plugin of every group, for `foresight plugins`."""
    return BACKBONES.infos() + DETECTORS.infos()
