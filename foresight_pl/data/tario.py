"""A small streaming tar reader (USTAR, GNU long names, pax paths) that is strict about truncation.

Python's tarfile parses every header field in pure Python (~70 us per member); shards hold five members
per call, so reading them dominated validation. This reader parses only what WebDataset needs (name,
size, type) and checks the header checksum, every data length and the end-of-archive marker, so a tar cut
anywhere, even exactly between two members, is reported instead of read as a shorter archive.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

from foresight_pl.data.remote import open_read

BLOCK = 512
_REGULAR = (b"0", b"\0", b"7")  # regular file, old-style regular file, contiguous file
_SKIP = (b"1", b"2", b"3", b"4", b"5", b"6", b"g")  # links, devices, directories, fifos, global pax header


class TarFormatError(ValueError):
    """The bytes are not a complete, well-formed tar archive."""


def _octal(field: bytes, what: str, offset: int) -> int:
    if field[:1] and field[0] & 0x80:  # GNU base-256 for large values
        return int.from_bytes(field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise TarFormatError(f"bad {what} field {field!r} in the header at byte {offset}") from None


def _checksum_ok(header: bytes) -> bool:
    stored = _octal(header[148:156], "checksum", 0)
    unsigned = sum(header[:148]) + 8 * 32 + sum(header[156:])  # the checksum field counts as spaces
    return stored == unsigned


def _pax_path(data: bytes) -> str | None:
    # records are "<len> <key>=<value>\n"
    pos, path = 0, None
    while pos < len(data):
        space = data.index(b" ", pos)
        length = int(data[pos:space])
        key, _, value = data[space + 1 : pos + length - 1].partition(b"=")
        if key == b"path":
            path = value.decode("utf-8")
        pos += length
    return path


_PIECE = 16 * 2**20  # members are read in pieces: a header's declared size never sizes an allocation


def _file_size(f: object) -> int | None:
    """Size in bytes of an open local file (None for a stream of unknown length)."""
    try:
        return os.fstat(f.fileno()).st_size  # type: ignore[attr-defined]
    except (AttributeError, OSError, ValueError):
        return None


def _read_upto(f: object, n: int) -> bytes:
    """Up to n bytes, read in pieces of at most 16 MiB (stops early at the end of the stream)."""
    pieces, left = [], n
    while left > 0:
        piece = f.read(min(left, _PIECE))  # type: ignore[attr-defined]
        if not piece:
            break
        pieces.append(piece)
        left -= len(piece)
    return b"".join(pieces)


def iter_tar_members(path: str | os.PathLike) -> Iterator[tuple[str, bytes]]:
    """(member name, data) of every regular file, in archive order; TarFormatError if truncated or corrupt.

    `path` is a local file or a URL (`data.remote.open_read`: streamed, never copied to disk).
    """
    with open_read(path) as f:
        total = _file_size(f)
        offset = 0
        long_name: str | None = None
        while True:
            header = f.read(BLOCK)
            if len(header) < BLOCK:
                where = "at the end of the file" if not header else f"in a header ({len(header)} of 512 bytes)"
                raise TarFormatError(f"archive ends {where} at byte {offset + len(header)} without the end marker")
            if header == bytes(BLOCK):
                return  # end-of-archive marker (two zero blocks; the second is not needed to stop)
            if not _checksum_ok(header):
                raise TarFormatError(f"header checksum mismatch at byte {offset} (not a tar, or corrupt)")
            size = _octal(header[124:136], "size", offset)
            typeflag = header[156:157]
            name = header[:100].split(b"\0", 1)[0].decode("utf-8", "replace")
            if header[257:262] == b"ustar":
                prefix = header[345:500].split(b"\0", 1)[0].decode("utf-8", "replace")
                if prefix:
                    name = f"{prefix}/{name}"
            padded = -(-size // BLOCK) * BLOCK
            if total is not None and offset + BLOCK + size > total:
                # checked before reading: a crafted header (size 2^62) must not size an allocation
                have = max(total - offset - BLOCK, 0)
                raise TarFormatError(f"member {long_name or name} is cut off: {have} of {size} data bytes present")
            data = _read_upto(f, padded)
            if len(data) < padded:
                # `data` includes the zero padding to the next block: count data and padding apart.
                if len(data) >= size:
                    raise TarFormatError(
                        f"member {long_name or name} is cut off in its padding: all {size} data bytes present, "
                        f"{len(data) - size} of {padded - size} padding bytes"
                    )
                raise TarFormatError(f"member {long_name or name} is cut off: {len(data)} of {size} data bytes present")
            data = data[:size]
            offset += BLOCK + padded
            if typeflag == b"L":
                long_name = data.rstrip(b"\0").decode("utf-8", "replace")
            elif typeflag == b"x":
                try:
                    long_name = _pax_path(data) or long_name
                except ValueError:
                    raise TarFormatError(f"member {name}: malformed pax header") from None
            elif typeflag in _REGULAR:
                yield (long_name or name), data
                long_name = None
            elif typeflag in _SKIP:
                long_name = None
            else:
                raise TarFormatError(f"member {name}: unsupported tar entry type {typeflag!r}")
