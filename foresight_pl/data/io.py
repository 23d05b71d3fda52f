"""File writing shared by every stage: one atomic JSON writer for index, splits, bands and run files."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 1) -> Path:
    """Write `obj` as JSON (NaN refused, trailing newline) to a temp file beside `path`, then rename it over.

    A reader (another rank, a monitor polling for bands, a crashed run's resume) sees the old file or the
    new one, never half of one: os.replace is atomic on POSIX and Windows within one file system.
    """
    path = Path(path)
    text = json.dumps(obj, indent=indent, allow_nan=False) + "\n"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def index_format(index: str | os.PathLike) -> str | None:
    """The `format` an index.json declares ("unreadable" when it is not a JSON object; None when it names none)."""
    try:
        return json.loads(Path(index).read_text()).get("format")
    except (ValueError, AttributeError, UnicodeDecodeError):
        return "unreadable"
