"""Entry-point registries for backbones and detector heads: lazy, shared by built-ins and plugins."""

from __future__ import annotations

import difflib
import importlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any

from foresight_pl.errors import CheckpointError, ConfigError, PluginError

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

    def problems(self) -> dict[str, str]:
        """name -> what is wrong (duplicate, broken import, wrong type) for every registered plugin that fails."""
        found: dict[str, str] = {}
        for name, eps in sorted(self._entry_points().items()):
            origins = sorted({f"{ep.dist.name if ep.dist else '?'} ({ep.value})" for ep in eps})
            if len(origins) > 1:
                found[name] = f"duplicate: registered by {', '.join(origins)}"
                continue
            try:
                self.get(name)
            except PluginError as err:
                text = str(err)
                found[name] = ("wrong type: " if "must be a subclass" in text else "broken: ") + text
        return found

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


# --------------------------------------------------------------------------------------------------
# Entry-point names as class_path in configs
# --------------------------------------------------------------------------------------------------


def _dotted(value: str) -> str:
    """Entry-point value `pkg.mod:Attr` -> jsonargparse class_path `pkg.mod.Attr`."""
    return value.replace(":", ".")


def _is_entry_point_style(name: str) -> bool:
    # Registry names are lowercase (`vjepa2`, `cosmos_ac`); short class names (`CSVLogger`) are left to jsonargparse.
    return name == name.lower()


def _check_importable(path: str, registries: tuple[Registry, ...]) -> None:
    """Raise a ConfigError with "did you mean" when the dotted class_path `path` does not import."""
    module_name, _, attr = path.rpartition(".")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        known = [_dotted(i.value) for r in registries for i in r.infos()]
        close = difflib.get_close_matches(path, known, n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(f"class_path {path!r}: cannot import module {module_name!r} ({err}).{hint}") from None
    if not hasattr(module, attr):
        public = [a for a in dir(module) if not a.startswith("_") and isinstance(getattr(module, a), type)]
        close = difflib.get_close_matches(attr, public, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(repr(f'{module_name}.{c}') for c in close)}?" if close else ""
        raise ConfigError(f"class_path {path!r}: module {module_name!r} has no class {attr!r}.{hint}")


def resolve_class_path(value: str, registries: tuple[Registry, ...] | None = None) -> str:
    """A class_path as written in a config -> the dotted path jsonargparse imports.

    A registered entry-point name (`cosmos_ac`) becomes its class's path; a lowercase name that is not
    registered is a PluginError with "did you mean"; a dotted path that does not import is a ConfigError
    with "did you mean"; a capitalised short class name (`CSVLogger`) is returned unchanged.
    """
    registries = registries if registries is not None else (BACKBONES, DETECTORS)
    if "." in value:
        _check_importable(value, registries)
        return value
    for registry in registries:
        eps = registry._entry_points()
        if value in eps:
            return _dotted(eps[value][0].value)
    if not _is_entry_point_style(value):
        return value
    names = sorted({n for r in registries for n in r.names()})
    close = difflib.get_close_matches(value, names, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    groups = " / ".join(repr(r.group) for r in registries)
    raise PluginError(
        f"class_path {value!r} is neither a registered plugin name nor a dotted class path.{hint} "
        f"Registered: {', '.join(names) or 'none'} (entry-point groups {groups})."
    )


def _registries_for(key: str | None) -> tuple[Registry, ...] | None:
    """The registries a class_path under `key` may name: a `backbone` only backbones; elsewhere any (None)."""
    return (BACKBONES,) if key is not None and key.rsplit(".", 1)[-1] == "backbone" else None


def resolve_class_paths(config: Any, key: str | None = None) -> Any:
    """A copy of a parsed config (dicts / lists) with every `class_path` resolved by :func:`resolve_class_path`.

    `key` is the name the mapping sits under: a class_path under `backbone` is looked up (and its
    "did you mean" drawn) among backbones only.
    """
    if isinstance(config, dict):
        out = {k: resolve_class_paths(v, k) for k, v in config.items()}
        if isinstance(out.get("class_path"), str):
            out["class_path"] = resolve_class_path(out["class_path"], _registries_for(key))
        return out
    if isinstance(config, list):
        return [resolve_class_paths(v, key) for v in config]
    return config


def resolve_cli_args(args: list[str]) -> list[str]:
    """LightningCLI arguments with plugin names resolved in `--config` files and `--*.class_path` / `--*.backbone`.

    A config file that names a plugin is passed on as its resolved YAML text (jsonargparse accepts a
    YAML string wherever it accepts a config path); other files and arguments pass unchanged.
    """
    out: list[str] = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("--") and "=" in arg:
            key, value = arg.split("=", 1)
            out.append(f"{key}={_resolve_arg(key, value)}")
            i += 1
        elif arg.startswith("--") and i + 1 < len(args) and not args[i + 1].startswith("--"):
            out += [arg, _resolve_arg(arg, args[i + 1])]
            i += 2
        else:
            out.append(arg)
            i += 1
    return out


def _resolve_arg(key: str, value: str) -> str:
    # deferred: yaml on first use; importing this module stays light (torch-free)
    import yaml

    if key == "--config" and "\n" not in value and len(value) < 4096 and Path(value).is_file():  # not YAML text
        raw = yaml.safe_load(Path(value).read_text())
        resolved = resolve_class_paths(raw)
        return value if resolved == raw else yaml.safe_dump(resolved, sort_keys=False)
    if value.strip() in NONE_VALUES:
        return value  # jsonargparse's None (`--model.init_args.backbone null`), not a plugin name
    if (key.endswith(".class_path") or key.endswith(".backbone")) and value.replace("_", "").replace("-", "").replace(
        ".", ""
    ).isalnum():
        owner = key.removesuffix(".class_path").lstrip("-")
        return resolve_class_path(value, _registries_for(owner))
    return value


# What jsonargparse reads as None on the command line (YAML's null spellings and Python's None).
NONE_VALUES = frozenset({"null", "Null", "NULL", "~", "None"})

ALLOW_IMPORT_ENV = "FORESIGHT_ALLOW_IMPORT"  # =1: a received checkpoint may name any importable class


def _class_paths(spec: Any) -> Iterator[str]:
    if isinstance(spec, dict):
        if isinstance(spec.get("class_path"), str):
            yield spec["class_path"]
        for v in spec.values():
            yield from _class_paths(v)
    elif isinstance(spec, list):
        for v in spec:
            yield from _class_paths(v)


def check_received_class_paths(spec: Any, where: str) -> None:
    """CheckpointError unless every `class_path` a file records (a checkpoint's backbone) names a registered plugin
    (by name or class path): importing an arbitrary path from a received file would run its code.
    `FORESIGHT_ALLOW_IMPORT=1` opts in to any class path (for checkpoints of unregistered code you trust)."""
    if os.environ.get(ALLOW_IMPORT_ENV) == "1":
        return
    registered = {_dotted(ep.value) for r in (BACKBONES, DETECTORS) for eps in r._entry_points().values() for ep in eps}
    names = {n for r in (BACKBONES, DETECTORS) for n in r.names()}
    for path in _class_paths(spec):
        if path not in registered and path not in names:
            raise CheckpointError(
                f"{where}: it records the class_path {path!r}, which is not a registered plugin "
                f"({', '.join(sorted(names)) or 'none'}); a checkpoint may only name registered plugins, since "
                f"importing a path runs its code (set {ALLOW_IMPORT_ENV}=1 to import it anyway, for a file you trust)"
            )
