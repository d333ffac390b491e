"""OS file locks on run and sweep directories.

`drat train` holds an exclusive `fcntl.flock` on `RUN_DIR/.drat.lock` for as long as it
uses the directory, and `drat sweep` one on `SWEEP_DIR/.drat.lock`. The kernel drops the
lock when the process ends, however it ends (SIGKILL included), so a stale lock file never
blocks anyone. While held, the file holds the holder's PID, which is what a refused second
user is told; on release it is emptied again, so a run directory's files are the same
before and after a command that only looked at it.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

LOCK_FILE = ".drat.lock"


class LockError(Exception):
    """A directory another process holds (or one that cannot be locked at all)."""


def _holder(path: Path) -> str:
    for _ in range(5):  # the holder writes its PID right after taking the lock
        try:
            text = path.read_text().strip()
        except OSError:
            text = ""
        if text:
            return text
        time.sleep(0.05)
    return "unknown"


class DirectoryLock:
    """`with DirectoryLock(folder, "run directory"):` — refuses at once if already held."""

    def __init__(self, folder: str | Path, what: str) -> None:
        self.folder = Path(folder)
        self.what = what
        self.path = self.folder / LOCK_FILE
        self.fd: int | None = None

    def acquire(self) -> DirectoryLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise LockError(
                f"cannot lock the {self.what} {str(self.folder)!r} "
                f"({exc.strerror or exc}: {exc.filename or self.path})."
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise self._in_use() from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def refuse_if_held(self) -> None:
        """Raise the LockError `acquire` would, when another process holds the lock; change
        nothing (no lock file is made, none is written). A cheap early answer: a command
        asks before loading what it needs, then takes the lock for real."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return  # no lock file: nobody holds it (acquire reports unusable folders)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise self._in_use() from None
        finally:
            os.close(fd)  # closing drops a lock this probe took

    def _in_use(self) -> LockError:
        return LockError(
            f"the {self.what} {str(self.folder)!r} is in use by another drat process "
            f"(PID {_holder(self.path)}, which holds {str(self.path)!r}); wait for it to "
            "finish or stop it, then run this command again. Two processes writing one "
            "directory would interleave their iterations."
        )

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, exc_type, exc, tb) -> None:
        if getattr(exc_type, "simulates_kill", False) and self.fd is not None:
            # drat_cli.train.SimulatedCrash: drop the lock as the kernel does when the process
            # is killed (closing the descriptor), leaving the PID in the file
            os.close(self.fd)
            self.fd = None
            return
        self.release()
