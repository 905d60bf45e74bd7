"""One writer per dataset: a lock file in the folder a command writes (docs/reliability.md §7).

`mmcd-data ingest` and `split` (the dataset folder) and `mmcd-model fit` (its run folder) take
the lock for as long as they write; a second writer is refused at once with one line naming the
holder, before it touches anything (two ingests into one folder would remove each other's
temporaries and leave a dataset without a manifest). Readers (`verify`, `info`, `eval`, a fit
reading a case folder) never take it.

The lock is a small strict-JSON file, `.mmcd-writer.lock`, holding who writes (command, host,
pid, start time). It is created with O_CREAT | O_EXCL, which the kernel makes atomic: of two
writers exactly one creates it. It is removed when the writer leaves, also on an exception, on
Ctrl-C and on SIGTERM (turned into an interrupt here, so the usual clean-up runs). A lock whose
holder is gone (same host, the pid no longer alive, e.g. after `kill -9` or a power cut) is
taken over with a note on stderr; one from another host, or whose pid is alive, is not: it names
the file to remove by hand if that writer is known to be gone.

`held(folder, command)` is what the commands call. A lock is anything with `acquire(holder)` and
`release()` (`WriterLock`); `lock_for` picks one for a folder, so an object-store lease (a
conditional put) can take the place of the file for an `s3://` folder without the commands
changing.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

from mmcd_data.errors import UserError
from mmcd_data.io.strict_json import encode_json

LOCK_FILE = ".mmcd-writer.lock"
LOCK_FORMAT = "mmcd.writer-lock/1"
# A lock file is created empty and written a moment later; a reader that finds it empty or
# half-written waits this long for the record before calling it unreadable.
READ_PATIENCE_S = 0.5


@dataclass(frozen=True)
class Holder:
    """Who writes: the record a lock carries."""

    command: str  # e.g. "mmcd-data ingest"
    host: str
    pid: int
    since: str  # UTC, ISO 8601
    token: str = field(
        default_factory=lambda: uuid.uuid4().hex
    )  # this hold, so a release never removes another's lock
    format: str = LOCK_FORMAT

    @classmethod
    def me(cls, command: str) -> Holder:
        now = dt.datetime.now(dt.UTC).replace(microsecond=0)
        return cls(
            command, socket.gethostname(), os.getpid(), now.isoformat().replace("+00:00", "Z")
        )

    def describe(self) -> str:
        return f"`{self.command}` (pid {self.pid} on {self.host}, since {self.since})"

    def encode(self) -> bytes:
        return encode_json(asdict(self)) + b"\n"

    @classmethod
    def decode(cls, data: bytes) -> Holder | None:
        """The record, or None for an empty, half-written or foreign file."""
        try:
            d = json.loads(data)
            if not isinstance(d, dict) or d.get("format") != LOCK_FORMAT:
                return None
            return cls(
                str(d["command"]), str(d["host"]), int(d["pid"]), str(d["since"]), str(d["token"])
            )
        except (ValueError, KeyError, TypeError):
            return None

    def gone(self) -> bool:
        """True only when we can tell: same host and no process with its pid."""
        if self.host != socket.gethostname():
            return False
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # alive, another user's
            return False
        return False


class LockHeld(UserError):
    """Another writer holds the folder: one line naming it."""


class WriterLock(Protocol):
    where: str  # what is locked, for messages

    def acquire(self, holder: Holder) -> Holder | None:
        """Take the lock for `holder`; return the gone holder taken over (None if it was free).
        Raise LockHeld naming the holder when another live writer has it."""

    def release(self) -> None:
        """Give the lock back if this hold still has it; never remove another writer's."""


class LocalLock:
    """A lock file in a local (or shared POSIX) folder."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.where = str(self.folder)
        self.holder: Holder | None = None

    def acquire(self, holder: Holder) -> Holder | None:
        self.folder.mkdir(parents=True, exist_ok=True)
        if self._create(self.path, holder):
            self.holder = holder
            return None
        current = self._read(self.path)
        if current is None:
            raise LockHeld(
                f"{self.path}: a writer lock without a readable holder; if no mmcd command is "
                "writing this folder, remove the file and run again"
            )
        if not current.gone():
            raise LockHeld(
                f"{self.where} is being written by {current.describe()}; wait for it to finish, "
                f"or remove {self.path} if that process is gone"
            )
        self._take_over(current, holder)
        self.holder = holder
        return current

    def release(self) -> None:
        if self.holder is None:
            return
        with contextlib.suppress(FileNotFoundError):
            if self._read(self.path, patience_s=0) == self.holder:
                self.path.unlink()
        self.holder = None

    def _take_over(self, gone: Holder, holder: Holder) -> None:
        """Replace the lock of a gone holder. Two newcomers may both find it gone: a guard file,
        itself taken with O_EXCL, lets one of them replace it; the other then finds the new,
        live holder and is refused. A guard whose own holder is gone is cleared first."""
        guard = self.path.with_name(self.path.name + ".takeover")
        if not self._create(guard, holder):
            stuck = self._read(guard)
            if stuck is None or not stuck.gone():
                raise LockHeld(
                    f"{self.where}: another writer is taking over the lock of gone "
                    f"{gone.describe()}; run again in a moment"
                )
            guard.unlink(missing_ok=True)
            if not self._create(guard, holder):
                raise LockHeld(
                    f"{self.where}: another writer is taking over the lock of gone "
                    f"{gone.describe()}"
                )
        try:
            if self._read(self.path, patience_s=0) not in (gone, None):
                self._refuse_newer()
            self.path.unlink(missing_ok=True)
            if not self._create(self.path, holder):
                self._refuse_newer()
        finally:
            guard.unlink(missing_ok=True)

    def _refuse_newer(self) -> None:
        """Another newcomer replaced the gone holder's lock first."""
        newer = self._read(self.path)
        raise LockHeld(
            f"{self.where} is being written by {newer.describe() if newer else 'another writer'}"
        )

    @staticmethod
    def _create(path: Path, holder: Holder) -> bool:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, holder.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        return True

    @staticmethod
    def _read(path: Path, patience_s: float = READ_PATIENCE_S) -> Holder | None:
        deadline = time.monotonic() + patience_s
        while True:
            try:
                found = Holder.decode(path.read_bytes())
            except (FileNotFoundError, IsADirectoryError):
                return None
            if found is not None or time.monotonic() >= deadline:
                return found
            time.sleep(0.02)


def lock_for(folder: str | os.PathLike) -> WriterLock:
    """The lock that guards `folder`: a lock file for a local folder (an `s3://` folder would get a
    lease object here)."""
    return LocalLock(folder)


class Terminated(KeyboardInterrupt):
    """SIGTERM while holding a lock: an interrupt, so `finally` blocks release it and clean up."""


@contextlib.contextmanager
def held(folder: str | os.PathLike, command: str) -> Iterator[WriterLock]:
    """Hold the writer lock of `folder` for the block; refuse at once (LockHeld) if another
    writer has it. The folder is created if it does not exist."""
    lock = lock_for(folder)
    previous = _on_sigterm_interrupt()  # before the lock exists, so no SIGTERM can leave it behind
    try:
        gone = lock.acquire(Holder.me(command))
        if gone is not None:
            print(
                f"note: took over the writer lock of {lock.where} from {gone.describe()}, which is "
                "no longer running",
                file=sys.stderr,
            )
        try:
            yield lock
        finally:
            lock.release()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _on_sigterm_interrupt():
    """Turn SIGTERM into `Terminated` (main thread only: Python runs handlers there); returns the
    handler to restore, or None when none was installed."""
    if threading.current_thread() is not threading.main_thread():
        return None
    owner = os.getpid()

    def interrupt(signum, frame):
        if os.getpid() != owner:  # a forked worker inherited the handler: die as before
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated(f"signal {signum}")

    return signal.signal(signal.SIGTERM, interrupt)
