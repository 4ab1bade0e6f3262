"""rl's private copy of :mod:`minitaur_hil.durable` (temporary file, fsync, ``os.replace``, fsync of the folder).

A copy, not an import, because ``rl/`` stands alone (it imports nothing else of ours, so it can be lifted out
as CleanRL's single files can), and rl writes durable files itself: checkpoints (``save_checkpoint``, which
``rl.gym_trainer`` calls inside rl, so handing bytes to a caller outside would not cover it) and exported
policies. Keep the two the same: temporary name ``.tmp-<target name>.<random>.tmp``, ordinary permissions, the
folder fsync (tests/test_durable.py runs both through the same tests).
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a folder so that a rename in it survives a power cut (a no-op where that is unsupported)."""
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
def atomic_open(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file whose contents replace ``path`` (fsynced, renamed, folder fsynced) when the block ends
    without an exception; on an exception the temporary file is removed and ``path`` is left as it was."""
    target = Path(path)
    tmp, fd = _create_temporary(target)
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(target.parent)
