"""Replace an output directory whole: write beside it, swap the new one in when complete, never touch a foreign one.

A command that replaces a directory (`deploy`'s OUT, `data convert/synth/merge --overwrite`) writes into
``.<name>.foresight-tmp-<pid>`` beside the target, and only when everything is written exchanges the two
directories (one ``renameat2(RENAME_EXCHANGE)`` on Linux; elsewhere two renames a microsecond apart), then
removes the old one. A failed or interrupted (Ctrl-C) run removes its temp directory; a killed one leaves it
beside the target, where the next run of any command that stages there removes it. The target is never
emptied first, so it holds the old output or the new one. A non-empty target holding anything the command
does not recognise as its own output is refused before any work is done.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from foresight_pl.errors import ConfigError

TMP_TAG = ".foresight-tmp-"


def stage_path(target: Path) -> Path:
    """The temp directory beside `target` this process writes into: parent/.<name>.foresight-tmp-<pid>."""
    return target.parent / f".{target.name}{TMP_TAG}{os.getpid()}"


def foreign_entries(target: Path, owned: Callable[[Path], bool]) -> list[str]:
    """Names of the entries of directory `target` that `owned` does not recognise (sorted; [] if absent/empty)."""
    if not target.is_dir():
        return []
    return sorted(p.name for p in target.iterdir() if not owned(p))


def refuse_foreign(target: Path, owned: Callable[[Path], bool], what: str) -> None:
    """ConfigError if `target` is a file, or a directory holding an entry that is not `what` foresight wrote."""
    if target.exists() and not target.is_dir():
        raise ConfigError(f"{target}: expected a directory for {what}, found a file (nothing was changed)")
    alien = foreign_entries(target, owned)
    if alien:
        shown = ", ".join(alien[:3]) + (", ..." if len(alien) > 3 else "")
        raise ConfigError(
            f"{target}: holds {len(alien)} entr{'y' if len(alien) == 1 else 'ies'} that {what} does not consist of "
            f"({shown}); foresight replaces only a directory it wrote itself: choose a new or empty directory "
            "(nothing was changed)"
        )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_stages(target: Path) -> list[Path]:
    """Remove temp directories of killed runs beside `target` (their pid is no longer running); -> removed."""
    removed = []
    prefix = f".{target.name}{TMP_TAG}"
    if not target.parent.is_dir():
        return removed
    for p in target.parent.iterdir():
        tail = p.name[len(prefix) :]
        if p.name.startswith(prefix) and tail.isdigit() and int(tail) != os.getpid() and not _pid_alive(int(tail)):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with renameat2(RENAME_EXCHANGE); False where the system has no such call."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):  # an old kernel or a file system without it
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def swap_in(stage: Path, target: Path, carry: Sequence[str] = ()) -> None:
    """Put the complete directory `stage` at `target`; the old target's `carry` entries move into it first."""
    if not target.exists():
        os.rename(stage, target)
        return
    for name in carry:  # entries the new output keeps from the old (e.g. a resumable sim's parts)
        if (target / name).exists() and not (stage / name).exists():
            os.rename(target / name, stage / name)
    if not _exchange(stage, target):
        old = target.parent / f".{target.name}.foresight-old-{os.getpid()}"
        os.rename(target, old)
        os.rename(stage, target)
        stage = old
    shutil.rmtree(stage)  # now the old directory


@contextmanager
def staged_replace(
    target: str | os.PathLike, owned: Callable[[Path], bool], what: str, carry: Sequence[str] = ()
) -> Iterator[Path]:
    """Yield an empty temp directory beside `target`; on success swap it in whole, on any exception remove it.

    Refuses (ConfigError, before anything is written) a target holding entries `owned` does not recognise."""
    target = Path(target)
    refuse_foreign(target, owned, what)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_stages(target)
    stage = stage_path(target)
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
        swap_in(stage, target, carry)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
