"""One writer per dataset: a lock in the folder a command writes (docs/reliability.md §7), a
lock file locally and a lease object under an `s3://` prefix (docs/data-contract.md §5).

`mmcd-data ingest` and `split` (the dataset folder or prefix) and `mmcd-model fit` (its run
folder) take the lock for as long as they write; a second writer is refused at once with one
line naming the holder, before it touches anything (two ingests into one folder would remove
each other's temporaries and leave a dataset without a manifest). Readers (`verify`, `info`,
`eval`, a fit reading a case folder) never take it.

The lock is one strict-JSON record of who writes (`Holder`: command, host, pid, start time, a
token of this hold), in a file `.mmcd-writer.lock` or an object `.mmcd-writer.lease`. It is
created only if absent, which the kernel (O_CREAT | O_EXCL) or the store (a conditional put)
makes atomic: of two writers exactly one creates it. It is removed when the writer leaves, also
on an exception, on Ctrl-C and on SIGTERM (turned into an interrupt here, so the usual clean-up
runs). A record whose holder is gone (same host, the pid no longer alive, e.g. after `kill -9`
or a power cut) is taken over with a note on stderr; one from another host, or whose pid is
alive, is not: the message names the file or object to remove by hand if that writer is known
to be gone. `RecordLock` is that rule, once; `LocalLock` and `ObjectLease` say only where the
record lives.

`held(folder, command)` is what the commands call, and `lock_for` is the one place a folder gets
its lock, so a local folder and an `s3://` prefix are held the same way.
"""

from __future__ import annotations

import abc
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

from mmcd_data.errors import UserError
from mmcd_data.io import object_client
from mmcd_data.io.strict_json import encode_json

LOCK_FILE = ".mmcd-writer.lock"
LEASE_OBJECT = ".mmcd-writer.lease"  # hidden: no reader sees it, no publish touches it
LOCK_FORMAT = "mmcd.writer-lock/1"  # the holder record, in a lock file and a lease object alike
READ_PATIENCE_S = 0.5  # how long a lock file may be empty or half-written (see LocalLock)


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


class RecordLock(abc.ABC):
    """The one lock rule, for a lock file and a lease object alike: the holder's record created
    only if absent (which the file system or the store makes atomic), a gone holder's record
    taken over, and only this hold's own record removed on release. A subclass says where the
    records live: `_create` (only if absent; False when it exists), `_read_bytes` (None when
    absent) and `_remove`."""

    kind: str  # "lock" or "lease", for messages
    where: str  # what is locked: the folder or the URL
    record: str  # the record, as the user would name it to remove it by hand
    remove_word: str  # how the user removes it: "remove" (a file) or "delete" (an object)
    record_word: str  # "file" or "object"
    folder_word: str  # "folder" or "prefix"
    read_patience_s: float  # how long an unreadable record may still be being written
    name: str  # the record's name in the folder or under the prefix

    def __init__(self) -> None:
        self.holder: Holder | None = None

    # --- where the records live: a subclass's three operations ---------------------------------
    @abc.abstractmethod
    def _create(self, name: str, data: bytes) -> bool:
        """Create record `name` holding `data` only if it is absent; False when it exists."""

    @abc.abstractmethod
    def _read_bytes(self, name: str) -> bytes | None:
        """Record `name`'s bytes, None when it is absent."""

    @abc.abstractmethod
    def _remove(self, name: str) -> None:
        """Remove record `name` (absent already is fine)."""

    # --- the rule --------------------------------------------------------------------------------
    def acquire(self, holder: Holder) -> Holder | None:
        """Take the lock for `holder`; return the gone holder taken over (None if it was free).
        Raise LockHeld naming the holder when another live writer has it."""
        if self._create(self.name, holder.encode()):
            self.holder = holder
            return None
        current = self._read(self.name)
        if current is None:
            raise LockHeld(
                f"{self.record}: a writer {self.kind} without a readable holder; if no mmcd "
                f"command is writing this {self.folder_word}, {self.remove_word} the "
                f"{self.record_word} and run again"
            )
        if not current.gone():
            raise LockHeld(
                f"{self.where} is being written by {current.describe()}; wait for it to finish, "
                f"or {self.remove_word} {self.record} if that process is gone"
            )
        self._take_over(current, holder)
        self.holder = holder
        return current

    def release(self) -> None:
        """Give the lock back if this hold still has it; never remove another writer's."""
        if self.holder is None:
            return
        if self._read(self.name, patience_s=0) == self.holder:
            self._remove(self.name)
        self.holder = None

    def _take_over(self, gone: Holder, holder: Holder) -> None:
        """Replace the record of a gone holder. Two newcomers may both find it gone: a guard
        record, itself created only if absent, lets one of them replace it; the other then finds
        the new, live holder and is refused. A guard whose own holder is gone is cleared first."""
        guard = self.name + ".takeover"
        if not self._create(guard, holder.encode()):
            stuck = self._read(guard)
            if stuck is None or not stuck.gone():
                raise LockHeld(
                    f"{self.where}: another writer is taking over the {self.kind} of gone "
                    f"{gone.describe()}; run again in a moment"
                )
            self._remove(guard)
            if not self._create(guard, holder.encode()):
                raise LockHeld(
                    f"{self.where}: another writer is taking over the {self.kind} of gone "
                    f"{gone.describe()}"
                )
        try:
            if self._read(self.name, patience_s=0) not in (gone, None):
                self._refuse_newer()
            self._remove(self.name)
            if not self._create(self.name, holder.encode()):
                self._refuse_newer()
        finally:
            self._remove(guard)

    def _refuse_newer(self) -> None:
        """Another newcomer replaced the gone holder's record first."""
        newer = self._read(self.name)
        raise LockHeld(
            f"{self.where} is being written by {newer.describe() if newer else 'another writer'}"
        )

    def _read(self, name: str, patience_s: float | None = None) -> Holder | None:
        """The holder a record names, or None when there is none or it stays unreadable."""
        patience = self.read_patience_s if patience_s is None else patience_s
        deadline = time.monotonic() + patience
        while True:
            data = self._read_bytes(name)
            found = Holder.decode(data) if data is not None else None
            if data is None or found is not None or time.monotonic() >= deadline:
                return found
            time.sleep(0.02)


class LocalLock(RecordLock):
    """A lock file in a local (or shared POSIX) folder, created with O_CREAT | O_EXCL."""

    kind, name = "lock", LOCK_FILE
    remove_word, record_word, folder_word = "remove", "file", "folder"
    # A lock file is created empty and written a moment later: a reader that finds it empty or
    # half-written waits for the record before calling it unreadable.
    read_patience_s = READ_PATIENCE_S

    def __init__(self, folder: str | os.PathLike):
        super().__init__()
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.where, self.record = str(self.folder), str(self.path)

    def acquire(self, holder: Holder) -> Holder | None:
        self.folder.mkdir(parents=True, exist_ok=True)
        return super().acquire(holder)

    def _create(self, name: str, data: bytes) -> bool:
        try:
            fd = os.open(self.folder / name, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        return True

    def _read_bytes(self, name: str) -> bytes | None:
        try:
            return (self.folder / name).read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            return None

    def _remove(self, name: str) -> None:
        (self.folder / name).unlink(missing_ok=True)


class ObjectLease(RecordLock):
    """A lease object under an `s3://` prefix, created with a conditional put
    (If-None-Match: *), which the store makes atomic (docs/data-contract.md §5)."""

    kind, name = "lease", LEASE_OBJECT
    remove_word, record_word, folder_word = "delete", "object", "prefix"
    read_patience_s = 0.0  # a put is atomic: an object is whole or absent, never half-written

    def __init__(self, url: str | os.PathLike):
        super().__init__()
        self.remote = object_client.Remote.of(url)
        self.fs = object_client.filesystem()
        self.where, self.record = self.remote.url, f"{self.remote.url}/{LEASE_OBJECT}"

    def _create(self, name: str, data: bytes) -> bool:
        with object_client.storage_errors(self.where):
            try:
                self.fs.pipe_file(self.remote.path(name), data, mode="create")
            except FileExistsError:
                return False
        return True

    def _read_bytes(self, name: str) -> bytes | None:
        with object_client.storage_errors(self.where):
            try:
                return self.fs.cat_file(self.remote.path(name))
            except FileNotFoundError:
                return None

    def _remove(self, name: str) -> None:
        with object_client.storage_errors(self.where), contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self.remote.path(name))


def lock_for(folder: str | os.PathLike) -> RecordLock:
    """The lock that guards `folder`: a lock file in a local folder, a lease object under an
    `s3://` prefix. Every writer takes its lock here (through `held`)."""
    if object_client.is_url(folder):
        return ObjectLease(folder)
    return LocalLock(folder)


class Terminated(KeyboardInterrupt):
    """SIGTERM while holding a lock: an interrupt, so `finally` blocks release it and clean up."""


@contextlib.contextmanager
def held(folder: str | os.PathLike, command: str) -> Iterator[RecordLock]:
    """Hold the writer lock of `folder` for the block; refuse at once (LockHeld) if another
    writer has it. The folder is created if it does not exist."""
    lock = lock_for(folder)
    previous = _on_sigterm_interrupt()  # before the lock exists, so no SIGTERM can leave it behind
    try:
        gone = lock.acquire(Holder.me(command))
        if gone is not None:
            print(
                f"note: took over the writer {lock.kind} of {lock.where} from {gone.describe()}, "
                "which is no longer running",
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
