"""msgpack with numpy arrays in openpi's wire layout, decoded against a strict allow-list.

openpi's policy server and its `openpi_client` send an array as the msgpack map
``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4", b"shape": [H, W, 3]}`` and a numpy scalar as
``{b"__npgeneric__": True, b"data": <number>, b"dtype": "<f4"}``. This module writes and reads that layout
itself, and the reader accepts nothing else: no msgpack ext type, no dtype but :data:`DTYPES` and fixed-width
text (never ``object``, so no Python object is ever built from the wire: the pickle-over-the-network class of
bug cannot happen here), a shape that matches the bytes, and only maps, lists, strings, bytes, numbers, booleans and nil
around the arrays. Anything else is a :class:`CodecError` that says what was found where.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from foresight_pl.errors import DataError

ND_KEY, GEN_KEY = b"__ndarray__", b"__npgeneric__"
MAX_NDIM = 8  # frames are 3-D, chunks 2-D; anything deeper is not an observation
# Accepted array dtypes (little-endian or byte-order free, as numpy writes them on every common machine).
DTYPES: dict[str, np.dtype] = {
    np.dtype(name).str: np.dtype(name)
    for name in (
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "uint64",
        "int64",
        "float16",
        "float32",
        "float64",
    )
}
# Fixed-width text arrays (numpy's "<U5", "|S5", e.g. a prompt as np.array("pick")): plain characters, no objects.
_TEXT = re.compile(r"^(<U|\|S)[1-9][0-9]{0,3}$")
_SCALARS = (str, bytes, int, float, bool, type(None))


class CodecError(DataError):
    """A message that is not msgpack of the allowed types in openpi's numpy layout."""


def _reject_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack ext type {code} ({len(data)} bytes) found: only the numpy map layout is accepted")


def allowed(name: Any) -> bool:
    """Whether a numpy dtype string (``dtype.str``) is on the allow-list: numbers, bools, fixed-width text."""
    return isinstance(name, str) and (name in DTYPES or _TEXT.match(name) is not None)


def _dtype(value: Any, where: str) -> np.dtype:
    name = value.decode("ascii", "replace") if isinstance(value, bytes) else value
    if not allowed(name):
        raise CodecError(
            f"{where}: dtype {value!r} is not allowed; expected one of {sorted(DTYPES)} or text (<U n, |S n)"
        )
    return DTYPES.get(name) or np.dtype(name)


def _array(obj: dict, where: str) -> np.ndarray:
    if set(obj) != {ND_KEY, b"data", b"dtype", b"shape"}:
        raise CodecError(f"{where}: an ndarray map holds exactly __ndarray__, data, dtype, shape; found {list(obj)}")
    dtype = _dtype(obj[b"dtype"], where)
    shape, data = obj[b"shape"], obj[b"data"]
    if not isinstance(data, bytes):
        raise CodecError(f"{where}: ndarray data must be msgpack bin, found {type(data).__name__}")
    ok = isinstance(shape, list) and len(shape) <= MAX_NDIM
    if not ok or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise CodecError(f"{where}: ndarray shape must be a list of <= {MAX_NDIM} non-negative ints, found {shape!r}")
    if math.prod(shape) * dtype.itemsize != len(data):
        raise CodecError(
            f"{where}: ndarray of shape {tuple(shape)} and dtype {dtype.str} needs "
            f"{math.prod(shape) * dtype.itemsize} bytes, found {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _generic(obj: dict, where: str) -> np.generic:
    if set(obj) != {GEN_KEY, b"data", b"dtype"}:
        raise CodecError(f"{where}: an npgeneric map holds exactly __npgeneric__, data, dtype; found {list(obj)}")
    dtype, value = _dtype(obj[b"dtype"], where), obj[b"data"]
    if not isinstance(value, (int, float)):  # bool is an int
        raise CodecError(f"{where}: npgeneric data must be a number, found {type(value).__name__}")
    try:
        return np.array(value, dtype=dtype)[()]
    except (OverflowError, ValueError) as err:
        raise CodecError(f"{where}: npgeneric {value!r} does not fit dtype {dtype.str}: {err}") from None


def _check(obj: Any, where: str) -> Any:
    """Walk the decoded tree: arrays from their maps, every other value of an allowed type."""
    if isinstance(obj, dict):
        if ND_KEY in obj:
            return _array(obj, where or "message")
        if GEN_KEY in obj:
            return _generic(obj, where or "message")
        out = {}
        for key, value in obj.items():
            if not isinstance(key, (str, bytes)):
                raise CodecError(f"{where}: map keys must be strings, found {type(key).__name__} {key!r}")
            name = key if isinstance(key, str) else key.decode("utf-8", "replace")
            out[key] = _check(value, f"{where}/{name}" if where else name)
        return out
    if isinstance(obj, list):
        return [_check(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, _SCALARS):
        return obj
    raise CodecError(f"{where or 'message'}: value of type {type(obj).__name__} is not allowed")


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode one message: bytes -> nested dict/list of numbers, strings and numpy arrays; CodecError if not."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected a binary msgpack message, found {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise CodecError(f"message of {len(data)} bytes is over the limit of {max_bytes} bytes")
    import msgpack  # the [serve] extra

    try:
        # timestamp=0 decodes msgpack's timestamp ext (-1) to a Timestamp object, which _check then refuses
        obj = msgpack.unpackb(bytes(data), raw=False, ext_hook=_reject_ext, timestamp=0, strict_map_key=False)
    except CodecError:
        raise
    except Exception as err:  # msgpack's ExtraData / FormatError / StackError / ValueError on garbage bytes
        raise CodecError(f"not a msgpack message ({type(err).__name__}{': ' + str(err) if str(err) else ''})") from None
    return _check(obj, "")


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if not allowed(obj.dtype.str):
            raise CodecError(f"cannot send an array of dtype {obj.dtype}; expected one of {sorted(DTYPES)} or text")
        return {ND_KEY: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}  # fmt: skip
    if isinstance(obj, np.generic):
        if obj.dtype.str not in DTYPES:  # numeric scalars only: their data travels as a msgpack number
            raise CodecError(f"cannot send a scalar of dtype {obj.dtype}; expected one of {sorted(DTYPES)}")
        return {GEN_KEY: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, tuple):
        return list(obj)
    raise CodecError(f"cannot send a value of type {type(obj).__name__} (only arrays, numbers, strings, lists, maps)")


def packb(obj: Any) -> bytes:
    """Encode one message (dicts, lists, numbers, strings, numpy arrays) in openpi's layout -> bytes."""
    import msgpack  # the [serve] extra

    return msgpack.packb(obj, default=_default, use_bin_type=True)
