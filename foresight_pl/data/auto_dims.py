"""`auto` in configs: action_dim, chunk_len, state_dim, exec_horizon and img_size read from the shards' index.

A config may say `action_dim: auto` (and so on) for any component; before the LightningCLI instantiates
anything, `resolve_config_auto` reads `data.init_args.shards`'s index.json (local or URL) and writes the
numbers into the config, so one config runs a 7-D arm and a 23-D mobile manipulator alike. The resolved
values are what `config.yaml` and checkpoints record.
"""

from __future__ import annotations

import types
import typing
from typing import Any, Literal

from foresight_pl.data.schema import ShardIndex
from foresight_pl.errors import ConfigError

AUTO = "auto"
AUTO_KEYS = ("action_dim", "chunk_len", "state_dim", "exec_horizon", "img_size")

#: The type of a parameter that may be `auto` in a config (`action_dim: AutoInt = 4`): jsonargparse checks
#: types before `auto` is resolved, so a parameter typed plain `int` refuses `auto` (check_auto_types says so).
AutoInt = int | Literal["auto"]


def auto_values(index: ShardIndex, where: str) -> dict[str, Any]:
    """What `auto` means for each key, from one shard index (a value may be a ConfigError to raise on use)."""
    horizons = sorted({e.exec_horizon for e in index.episodes if e.exec_horizon is not None})
    h, w = index.image_size
    return {
        "action_dim": index.action_dim,
        "chunk_len": index.chunk_len,
        "state_dim": index.state_dim,
        "exec_horizon": (
            horizons[0]
            if len(horizons) == 1
            else ConfigError(f"exec_horizon: auto: {where} has episodes with exec_horizon {horizons or 'unset'}")
        ),
        # The encoder resizes the short side to img_size / crop_ratio and centre-crops a square, so the short
        # side is the size that keeps the recorded resolution.
        "img_size": min(h, w),
    }


def resolve_auto(init_args: dict[str, Any], index: ShardIndex, where: str) -> dict[str, Any]:
    """Copy of `init_args` with every `auto` among AUTO_KEYS replaced from the index; ConfigError if unknowable."""
    values = auto_values(index, where)
    out = dict(init_args)
    for key in AUTO_KEYS:
        if out.get(key) != AUTO:
            continue
        value = values[key]
        if isinstance(value, ConfigError):
            raise value
        if key == "state_dim" and value is None and out.get("use_state"):
            raise ConfigError(f"state_dim: auto with use_state: true, but {where} has no states (state_dim null)")
        out[key] = value
    return out


def _has_auto(node: Any) -> bool:
    if isinstance(node, dict):
        return any((k in AUTO_KEYS and v == AUTO) or _has_auto(v) for k, v in node.items())
    if isinstance(node, list):
        return any(_has_auto(v) for v in node)
    return False


def _walk(node: Any, index: ShardIndex, where: str) -> Any:
    if isinstance(node, dict):
        node = resolve_auto(node, index, where)
        return {k: _walk(v, index, where) for k, v in node.items()}
    if isinstance(node, list):
        return [_walk(v, index, where) for v in node]
    return node


def shards_of(config: dict[str, Any]) -> str | None:
    """The shard directory a LightningCLI config reads (`data.init_args.shards` or `data.shards`)."""
    data = config.get("data")
    if not isinstance(data, dict):
        return None
    shards = (data.get("init_args") or {}).get("shards", data.get("shards"))
    return str(shards) if shards is not None else None


def resolve_config_dict(config: dict[str, Any]) -> dict[str, Any]:
    """A config dict with every `auto` resolved from its data's shards; unchanged when it has none."""
    if not _has_auto(config):
        return config
    shards = shards_of(config)
    if shards is None:
        raise ConfigError(
            "the config sets a dimension to 'auto' but has no data.init_args.shards to read it from; "
            "set the numbers, or point data.shards at a rollout shard directory"
        )
    where = f"{shards} (index.json)"
    try:
        index = ShardIndex.from_path(shards)
    except Exception as err:
        raise ConfigError(f"cannot resolve 'auto' dimensions from {where}: {err}") from None
    return _walk(config, index, where)


def resolve_config_auto(config: Any) -> None:
    """Resolve `auto` in a parsed jsonargparse Namespace in place (LightningCLI.before_instantiate_classes)."""
    raw = config.as_dict() if hasattr(config, "as_dict") else config
    if not _has_auto(raw):
        return
    resolved = resolve_config_dict(raw)
    _assign(config, resolved)


def _assign(ns: Any, resolved: dict[str, Any]) -> None:
    """Write resolved values back into a Namespace where they differ (keeps its other contents as they are)."""
    for key, value in resolved.items():
        current = ns.get(key, None)
        if hasattr(current, "as_dict") and isinstance(value, dict):
            _assign(current, value)
        elif isinstance(current, list) and isinstance(value, list) and len(current) == len(value):
            for i, (c, v) in enumerate(zip(current, value)):
                if hasattr(c, "as_dict") and isinstance(v, dict):
                    _assign(c, v)
                elif c != v:
                    current[i] = v
        elif current != value:
            ns[key] = value


def admits_auto(hint: Any) -> bool:
    """Whether a parameter's type hint accepts the string 'auto' (Literal['auto'], str or Any, alone or in a union)."""
    if hint is Any or hint is str:
        return True
    origin = typing.get_origin(hint)
    if origin is Literal:
        return AUTO in typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        return any(admits_auto(a) for a in typing.get_args(hint))
    return False


def check_auto_types(config: Any, where: str = "config") -> None:
    """ConfigError for an `auto` given to a class whose parameter is typed without 'auto' (e.g. `action_dim: int`).

    Walks class_path / init_args mappings; classes that do not import are left to jsonargparse.
    """
    import importlib
    import inspect

    if isinstance(config, list):
        for item in config:
            check_auto_types(item, where)
        return
    if not isinstance(config, dict):
        return
    init = config.get("init_args")
    path = config.get("class_path")
    if isinstance(path, str) and "." in path and isinstance(init, dict):
        autos = [k for k in AUTO_KEYS if init.get(k) == AUTO]
        if autos:
            module, _, name = path.rpartition(".")
            try:
                cls = getattr(importlib.import_module(module), name)
                params = inspect.signature(cls.__init__).parameters
                hints = typing.get_type_hints(cls.__init__)
            except Exception:  # jsonargparse reports a class that does not import
                hints, params = {}, {}
            for key in autos:
                if key in params and key in hints and not admits_auto(hints[key]):
                    raise ConfigError(
                        f"{where}: {path} takes {key}: {getattr(hints[key], '__name__', hints[key])}, which refuses "
                        f"'auto'; type the parameter `int | Literal['auto']` (foresight_pl.data.auto_dims.AutoInt) "
                        f"to read it from the shards' index.json, or give the number"
                    )
    for value in config.values():
        check_auto_types(value, where)
