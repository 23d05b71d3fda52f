"""`base:` in a Lightning-verb config file: the file's keys merged on top of a shared base file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from foresight_pl.errors import ConfigError

BASE_KEY = "base"  # top-level key naming the file (relative to this one) whose keys this file overrides


def load_config(path: str | Path, _chain: tuple[Path, ...] = ()) -> Any:
    """A config file's YAML with its `base:` chain merged under it (mappings key by key; lists, scalars replaced)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"cannot read config {path}: {' '.join(str(err).split())}") from None
    if not isinstance(raw, dict) or BASE_KEY not in raw:
        return raw
    ref = raw.pop(BASE_KEY)
    if not isinstance(ref, str) or not ref:
        raise ConfigError(f"config {path}: `{BASE_KEY}` must name a YAML file relative to it, found {ref!r}")
    base_path = (path.parent / ref).resolve()
    if base_path in _chain or base_path == path.resolve():
        raise ConfigError(f"config {path}: `{BASE_KEY}: {ref}` makes a cycle ({' -> '.join(map(str, _chain))})")
    if not base_path.is_file():
        raise ConfigError(f"config {path}: `{BASE_KEY}: {ref}` names no file (looked for {base_path})")
    base = load_config(base_path, (*_chain, path.resolve()))
    if not isinstance(base, dict):
        raise ConfigError(f"config {base_path} (the base of {path}): expected a YAML mapping, found {base!r}")
    return deep_merge(base, raw)


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`: mappings merged key by key, anything else replaced.

    A mapping naming another `class_path` replaces the base's whole mapping, as jsonargparse drops the
    init_args of a class that is swapped for another.
    """
    if "class_path" in over and over.get("class_path") != base.get("class_path"):
        return dict(over)
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def has_base(path: str) -> bool:
    """Whether `path` is a config file with a top-level `base:` key (YAML text and missing files: False)."""
    if "\n" in path or len(path) > 4096:
        return False
    p = Path(path)
    try:
        if not p.is_file():
            return False
        raw = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError):
        return False  # jsonargparse reports the file itself
    return isinstance(raw, dict) and BASE_KEY in raw


def _merged_text(path: str) -> str:
    """The merged YAML text of a config with a base, plugin names in class_path resolved (registry)."""
    from foresight_pl.registry import resolve_class_paths

    return yaml.safe_dump(resolve_class_paths(load_config(path)), sort_keys=False)


def expand_config_bases(args: list[str]) -> list[str]:
    """CLI args with every `--config FILE` that has a `base:` replaced by the merged YAML text."""
    out: list[str] = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == "--config" and i + 1 < len(args) and has_base(args[i + 1]):
            out += [arg, _merged_text(args[i + 1])]
            i += 2
            continue
        if arg.startswith("--config=") and has_base(arg.split("=", 1)[1]):
            arg = "--config=" + _merged_text(arg.split("=", 1)[1])
        out.append(arg)
        i += 1
    return out
