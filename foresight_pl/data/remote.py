"""Shard directories by URL: local paths, http(s):// through the standard library, any other fsspec URL.

A shard directory is named by a local path or by a URL (`https://host/data/rollouts`, `s3://bucket/rollouts`,
`gs://...`, `file:///...`, any protocol fsspec knows). Readers open members of it through `open_read`,
which streams the bytes (a tar is never copied to a local file first), so the strict tar reader
(`tario`) sees a cut-off remote shard exactly as it sees a cut-off local one.

http(s) uses `urllib` (one streaming GET per file; no Range requests, so any static file server works, and
no aiohttp is needed). Every other scheme goes through fsspec (extra `foresight-pl[remote]`) plus the
protocol's own package (`s3fs` for s3://, `gcsfs` for gs://), named in the error when it is missing.
"""

from __future__ import annotations

import http.client
import io
import os
import re
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import IO, Any

from foresight_pl.errors import DataError

_URL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")
HTTP_TIMEOUT_S = 60.0  # per read: a server silent this long is given up on
HTTP_DEADLINE_S = 3600.0  # per file: a server that trickles (every read arrives in time) is given up on too
HTTP_MAX_BYTES = 8 * 2**30  # per file, and never more than its Content-Length: an endless body is cut off
_READ_BUFFER = 1 << 20


def is_url(path: object) -> bool:
    """True for `scheme://...` strings (http, s3, gs, file, ...), False for local paths."""
    return isinstance(path, str) and bool(_URL_RE.match(path))


def join(root: str | os.PathLike, name: str) -> str | Path:
    """`root/name` for a local directory (a Path) or a URL (a string, one '/' between the parts)."""
    if is_url(root):
        return str(root).rstrip("/") + "/" + name
    return Path(root) / name


def _is_http(url: str) -> bool:
    return url.split("://", 1)[0].lower() in ("http", "https")


class _HTTPStream(io.RawIOBase):
    """A streaming GET body as a raw binary stream; http.client errors become OSError (as local I/O errors)."""

    def __init__(self, url: str):
        self.url = url
        self.deadline = time.monotonic() + HTTP_DEADLINE_S
        self.read_total = 0
        try:
            self.response = urllib.request.urlopen(url, timeout=HTTP_TIMEOUT_S)
        except urllib.error.HTTPError as err:
            raise FileNotFoundError(f"{url}: HTTP {err.code} {err.reason}") from None
        except (urllib.error.URLError, http.client.HTTPException, TimeoutError) as err:
            raise OSError(f"{url}: {err}") from None
        length = self.response.headers.get("Content-Length")
        self.max_bytes = min(HTTP_MAX_BYTES, int(length)) if length and length.isdigit() else HTTP_MAX_BYTES

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        if time.monotonic() > self.deadline:
            raise OSError(
                f"{self.url}: not read within the {HTTP_DEADLINE_S:g} s deadline ({self.read_total} bytes arrived; "
                "the server is too slow)"
            )
        if self.read_total >= self.max_bytes:  # the body goes on past its limit: one byte more tells
            view = memoryview(b)[:1]
        else:
            view = memoryview(b)[: self.max_bytes - self.read_total]
        try:
            n = self.response.readinto(view)
        except http.client.IncompleteRead as err:  # the server promised more bytes than it sent
            raise OSError(f"{self.url}: connection closed early ({err})") from None
        except (http.client.HTTPException, TimeoutError) as err:
            raise OSError(f"{self.url}: {err}") from None
        if n and self.read_total >= self.max_bytes:
            raise OSError(f"{self.url}: the body is longer than its limit of {self.max_bytes} bytes")
        self.read_total += n or 0
        return n

    def close(self) -> None:
        if not self.closed:
            self.response.close()
        super().close()


def _fs(url: str) -> tuple[Any, str]:
    """(fsspec filesystem, path inside it) of a URL; DataError naming the missing package."""
    try:
        # deferred: the optional extra foresight-pl[remote]
        import fsspec
    except ImportError:
        raise DataError(
            f"{url}: reading {url.split('://')[0]}:// URLs needs fsspec: pip install 'foresight-pl[remote]'"
        ) from None
    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as err:  # fsspec names the protocol's package (s3fs, gcsfs, ...)
        raise DataError(f"{url}: no fsspec filesystem for this URL: {err}") from None


def open_read(path: str | os.PathLike) -> IO[bytes]:
    """A buffered binary stream over a local file or a URL (streamed, never copied); OSError if unreadable."""
    if not is_url(path):
        return open(path, "rb", buffering=_READ_BUFFER)
    url = str(path)
    if _is_http(url):
        return io.BufferedReader(_HTTPStream(url), buffer_size=_READ_BUFFER)
    fs, inner = _fs(url)
    try:
        return fs.open(inner, "rb", block_size=_READ_BUFFER)
    except FileNotFoundError:
        raise
    except Exception as err:  # each fsspec backend raises its own types for auth / network failures
        raise OSError(f"{url}: {err}") from None


def read_bytes(path: str | os.PathLike) -> bytes:
    """All bytes of a local file or URL; OSError (FileNotFoundError if absent) on failure."""
    with open_read(path) as f:
        return f.read()


def file_size(path: str | os.PathLike) -> int | None:
    """Size in bytes of a file (local or URL); None when it does not exist."""
    if not is_url(path):
        p = Path(path)
        return p.stat().st_size if p.is_file() else None
    url = str(path)
    if _is_http(url):
        request = urllib.request.Request(url, method="HEAD")
        try:
            with urllib.request.urlopen(request, timeout=HTTP_TIMEOUT_S) as resp:
                length = resp.headers.get("Content-Length")
        except urllib.error.HTTPError as err:
            if err.code == 404:
                return None
            raise OSError(f"{url}: HTTP {err.code} {err.reason}") from None
        except (urllib.error.URLError, http.client.HTTPException, TimeoutError) as err:
            raise OSError(f"{url}: {err}") from None
        if length is None:
            raise OSError(f"{url}: the server sent no Content-Length")
        return int(length)
    fs, inner = _fs(url)
    try:
        return int(fs.size(inner))
    except FileNotFoundError:
        return None


def exists(path: str | os.PathLike) -> bool:
    """True when the file exists (local or URL)."""
    return file_size(path) is not None


def list_tars(root: str | os.PathLike) -> list[str] | None:
    """Names of the *.tar files in a shard directory; None where the store cannot list (plain http)."""
    if not is_url(root):
        return sorted(p.name for p in Path(root).glob("*.tar"))
    url = str(root)
    if _is_http(url):
        return None  # http has no directory listing; validate then checks the listed shards only
    fs, inner = _fs(url)
    try:
        return sorted(os.path.basename(p) for p in fs.glob(inner.rstrip("/") + "/*.tar"))
    except Exception:  # a store without listing rights: report nothing rather than fail validation
        return None
