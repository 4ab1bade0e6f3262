"""One process per run directory: an exclusive lock held for the life of `train`, `learn` and `collect`.

Two processes on one run would overwrite each other's stored episodes, move each other's live logs into
``damaged/`` and, on hardware, command the same motors. The lock is ``flock`` on ``<run>/.lock``, which the
kernel releases when its holder dies however it dies (kill -9 included), so a crash never leaves a run locked
and ``--resume`` needs no clean-up. The file names the holder (pid, command, start time) for the refusal.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path
from types import TracebackType
from typing import Self

from minitaur_hil.system.rundir import RunDir, RunDirError

__all__ = ["LOCK_NAME", "RunLock", "RunLockedError", "lock_run"]

LOCK_NAME = ".lock"


class RunLockedError(RunDirError):
    """Another live process holds the run directory."""

    def __init__(self, root: Path, holder: str) -> None:
        self.root, self.holder = root, holder
        super().__init__(
            f"{root} is in use by {holder}: one process per run directory. Wait for it to end (or stop it), "
            "or choose another --run-dir"
        )


class RunLock:
    """``with RunLock(run_root, "train"):`` — the directory (and only it) is created if missing."""

    def __init__(self, root: Path, command: str) -> None:
        self.root, self.command = root, command
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.root / LOCK_NAME

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> Self:
        """:raises RunLockedError: when a live process holds it (its pid and command named)."""
        if self._fd is not None:
            return self
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe_holder(fd)
            os.close(fd)
            raise RunLockedError(self.root, holder) from None
        except BaseException:
            os.close(fd)
            raise
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({self.command}, since {started})\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Idempotent. The file stays (removing it would race with a process about to lock it)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # closing releases the flock

    def __enter__(self) -> Self:
        return self.acquire()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


def lock_run(run: RunDir, command: str, *, new_run: bool) -> RunLock:
    """Check the run directory (nothing written yet), then take its lock for ``command``'s life.

    :raises RunDirError: naming the path, or the process that holds it (:class:`RunLockedError`).
    """
    run.check(new_run=new_run)
    try:
        return RunLock(run.root, command).acquire()
    except OSError as exc:  # e.g. a read-only or missing parent folder
        raise RunDirError(f"--run-dir {run.root}: {exc.strerror or exc}") from exc


def _describe_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 256, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return f"another process, {text}" if text else "another process"
