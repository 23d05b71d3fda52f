"""Typed checks of what an eval config passes on: every key must be a parameter (did-you-mean), every value its type."""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from foresight_pl.errors import ConfigError

# The name the head's keyword arguments had before; it is refused with the one to use.
OLD_HEAD_KWARGS = "head_args"


def did_you_mean(key: str, allowed: Iterable[str]) -> str:
    """' Did you mean 'x'?' for the closest allowed name, or '' when none is close."""
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    return f" Did you mean {close[0]!r}?" if close else ""


def check_keys(values: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Raise a ConfigError naming the first key of `values` that is not in `allowed` (with did-you-mean)."""
    allowed = sorted(allowed)
    for key in values:
        if key == OLD_HEAD_KWARGS and "head_kwargs" in allowed:
            raise ConfigError(f"{where}: unknown key 'head_args': the head's arguments are called 'head_kwargs'")
        if key not in allowed:
            raise ConfigError(f"{where}: unknown key {key!r}.{did_you_mean(key, allowed)} Expected one of {allowed}")


def parameters(target: Callable[..., Any], skip: Iterable[str] = ()) -> dict[str, Any] | None:
    """Parameter name -> type hint of a function, a class's __init__ or a dataclass; None if it takes **kwargs."""
    func = target.__init__ if isinstance(target, type) else target
    sig = inspect.signature(func)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
        return None
    try:
        hints = typing.get_type_hints(func)
    except Exception:  # an annotation that does not resolve (a plugin's forward reference): names only
        hints = {}
    skipped = {"self", *skip}
    return {
        name: hints.get(name, Any)
        for name, p in sig.parameters.items()
        if name not in skipped and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.POSITIONAL_ONLY)
    }


def check_typed(values: Mapping[str, Any], params: Mapping[str, Any] | None, where: str) -> None:
    """Every key of `values` a parameter in `params` and every value of its type, else a ConfigError naming it."""
    if params is None:  # the target takes **kwargs: any key may be right
        return
    check_keys(values, params, where)
    for key, value in values.items():
        if not fits(params[key], value):
            raise ConfigError(f"{where}.{key}: expected {type_name(params[key])}, found {value!r}")


def fits(hint: Any, value: Any) -> bool:
    """Whether a parsed YAML value fits a type hint (scalars, Literal, unions, lists, dicts; other types pass)."""
    if hint is Any or hint is inspect.Parameter.empty:
        return True
    if hint is None or hint is type(None):
        return value is None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        return any(fits(a, value) for a in args)
    if origin is typing.Literal:
        return value in args
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple, Sequence) or hint in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            return len(value) == len(args) and all(fits(a, v) for a, v in zip(args, value, strict=True))
        return all(fits(args[0] if args else Any, v) for v in value)
    if origin in (dict, Mapping) or hint is dict:
        return isinstance(value, dict)
    if dataclasses.is_dataclass(hint):
        return isinstance(value, (dict, hint))
    return True  # a class jsonargparse or the target itself checks


def type_name(hint: Any) -> str:
    """A type hint as written in a signature: 'float | None', "'adam' | 'lbfgs'"."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " | ".join(type_name(a) for a in args)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if hint is type(None):
        return "None"
    return getattr(hint, "__name__", str(hint))


def check_config_tree(raw: Any, cls: type, where: str, keys: str = "") -> None:
    """Check the keys of a raw YAML mapping against a dataclass, recursing into its dataclass (and list) fields."""
    if not isinstance(raw, Mapping):
        return
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    check_keys({k: v for k, v in raw.items() if k != "__path__"}, names, f"{where}, {keys}" if keys else where)
    for key, value in raw.items():
        sub = _dataclass_in(hints.get(key))
        if sub is None:
            continue
        path = f"{keys}.{key}" if keys else key
        if isinstance(value, list):
            for i, item in enumerate(value):
                check_config_tree(item, sub, where, f"{path}[{i}]")
        else:
            check_config_tree(value, sub, where, path)


def _dataclass_in(hint: Any) -> type | None:
    """The dataclass a field holds directly, in a list, or as `X | None`; None otherwise."""
    if hint is None:
        return None
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if dataclasses.is_dataclass(arg):
            return arg
    return None
