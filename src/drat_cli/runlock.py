"""OS file locks on run and sweep directories.

`drat train` holds an exclusive `fcntl.flock` on `RUN_DIR/.drat.lock` for as long as it
uses the directory, and `drat sweep` one on `SWEEP_DIR/.drat.lock`. The kernel drops the
lock when the process ends, however it ends (SIGKILL included), so a stale lock file never
blocks anyone. While held, the file holds the holder's PID, which is what a refused second
user is told. On release a lock file the process created is removed, and one it found is
emptied again, so a directory's files are the same before and after a command that only
looked at it or refused it. A process that locked a file its holder removed on release
notices (the path no longer names it) and locks the new one instead.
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
        self.created = False  # this process made the lock file (and removes it on release)

    def acquire(self) -> DirectoryLock:
        for _ in range(20):  # a holder that removes its lock file on release: take the new one
            created = True
            try:
                try:
                    fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                except FileExistsError:
                    created = False
                    fd = os.open(self.path, os.O_RDWR)
            except FileNotFoundError:
                continue  # removed between the two opens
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
            if not self._is_at_path(fd):  # the holder removed it as it released it
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd, self.created = fd, created
            return self
        raise LockError(
            f"cannot lock the {self.what} {str(self.folder)!r}: its lock file keeps changing."
        )

    def _is_at_path(self, fd: int) -> bool:
        try:
            return os.stat(self.path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            return False

    def _remove(self) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass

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
        """Drop the lock; a lock file this process created is removed (while still held, so
        that nobody can lock the file being removed), one it found is emptied again."""
        if self.fd is None:
            return
        try:
            if self.created:
                self._remove()
            else:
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
