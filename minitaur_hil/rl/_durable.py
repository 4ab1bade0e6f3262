"""Files that survive a kill -9 or a power cut whole or not at all: write a temporary file in the same folder,
flush and fsync it, ``os.replace`` it over the target, then fsync the folder so that the rename itself is on
the disk. The one implementation of the package; everything outside ``rl/`` imports it as
:mod:`minitaur_hil.durable`. It lives here because ``rl/`` imports nothing else of ours (it can be lifted out,
as CleanRL's single files can) and writes durable files itself (checkpoints, exported policies).

The temporary file is named ``.tmp-<target name>.<random>.tmp``, so stores that sweep leftovers at start-up
may match either end (``.tmp-*`` or ``*.tmp``); it is removed again when the write fails. Standard library only.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_open", "copy_atomic", "fsync_dir", "write_atomic"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a folder so that a rename in it survives a power cut (a no-op where the platform or file system
    cannot: the rename has happened either way)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _create_temporary(target: Path) -> tuple[Path, int]:
    """A new file next to ``target``, created as an ordinary file is (0666 less the umask; ``mkstemp`` would
    make it 0600), never over an existing one."""
    while True:
        tmp = target.with_name(f".tmp-{target.name}.{secrets.token_hex(4)}.tmp")
        try:
            return tmp, os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], *, mode: int | None = None) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new contents to; they replace ``path`` when the block ends without an
    exception (fsynced, renamed, folder fsynced). On an exception (a full disk) the temporary file is removed
    and ``path`` is left as it was.

    :param mode: permission bits for the new file (default: those of an ordinary new file, 0666 less the umask).
    """
    target = Path(path)
    tmp, fd = _create_temporary(target)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(target.parent)


def write_atomic(path: str | os.PathLike[str], data: bytes | str, *, mode: int | None = None) -> Path:
    """Replace ``path`` with ``data`` (str as UTF-8) through :func:`atomic_open`; returns the path."""
    with atomic_open(path, mode=mode) as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def copy_atomic(
    source: str | os.PathLike[str], path: str | os.PathLike[str], *, mode: int | None = None
) -> Path:
    """Replace ``path`` with a copy of ``source`` through :func:`atomic_open`; returns the path."""
    with Path(source).open("rb") as src, atomic_open(path, mode=mode) as fh:
        shutil.copyfileobj(src, fh)
    return Path(path)
