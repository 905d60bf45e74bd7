"""Datasets and case folders in object storage, `s3://bucket/prefix`, through fsspec and s3fs
(docs/data-contract.md §5).

The commands keep their local code paths: a command that writes to a URL works in a local
staging folder and *publishes* it (`staged`); a command that reads a URL works on a local copy
kept in a cache folder and refreshed by ETag (`materialise`), so a second run downloads nothing
that has not changed; `verify` checks a fresh download (`fresh_copy`), never the cache.

Object stores have no rename, so the write-then-rename rule of docs/reliability.md §2 becomes
"the manifest object last": a folder that holds a `manifest.parquet` (the dataset, each case) is
complete only while that object exists. Publishing first deletes every manifest object it is
about to replace or remove, then uploads the other objects, and uploads the new manifests last,
deepest folder first, the dataset's own at the very end. An interrupted publish leaves a prefix
without its manifest, which every reader refuses as an incomplete dataset, naming the URL; a
rerun of the same command completes it. A manifest whose bytes do not change stays: it pins the
sha256 of every shard it lists, so the shards it vouches for have not changed either (a split
adds cases and the pin beside an unchanged dataset manifest). A writer holds the prefix's lease
object while it reads and publishes (`staged`, through `writer_lock.held`: the lock of a folder
and the lease of a prefix are one rule there), so a second writer is refused at once.

Endpoint, credentials and region come from the environment as boto reads them
(`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`, `AWS_DEFAULT_REGION`,
`AWS_ENDPOINT_URL` / `AWS_ENDPOINT_URL_S3`, `~/.aws/`) or from an fsspec configuration
(`FSSPEC_S3_*`, `~/.config/fsspec/`); none is ever written into an output, and error messages
have their values blanked (`object_client`, which holds the URL rule and the client). s3fs is
imported only when a URL is used: `pip install -e .[s3]`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import writer_lock
from mmcd_data.io.atomic import remove_partials, write_json
from mmcd_data.io.digest import CHUNK

# The URL rule and the client live below this module and the writer lock (object_client); the
# commands name them here, with the rest of object storage.
from mmcd_data.io.object_client import (  # noqa: F401 (join, redact: re-exported)
    Remote,
    filesystem,
    is_url,
    join,
    redact,
    storage_errors,
)

MARKER = schema.MANIFEST  # a folder holding this object is complete (see the module docstring)
CACHE_ENV = "MMCD_OBJECT_CACHE"  # where local copies of remote folders live

T = TypeVar("T")


# --- what a prefix holds -------------------------------------------------------------------------
def hidden(relative: str) -> bool:
    """A name no reader sees and no publish touches, as locally: temporaries, a case being
    built, a writer's lock or lease."""
    return any(part.startswith(".") for part in relative.split("/"))


def listing(fs: Any, remote: Remote) -> dict[str, dict[str, Any]]:
    """relative path → {size, etag, modified} of every object under the prefix but hidden ones."""
    found = fs.find(remote.key, detail=True)
    out = {}
    for name, info in found.items():
        rel = name[len(remote.key) + 1 :]
        if info.get("type") == "directory" or not name.startswith(remote.key + "/") or hidden(rel):
            continue
        out[rel] = {
            "size": int(info["size"]),
            "etag": str(info.get("ETag", "")).strip('"'),
            "modified": str(info.get("LastModified", "")),
        }
    return out


def require_complete(remote: Remote, objects: Mapping[str, Any]) -> None:
    if not objects:
        raise UserError(f"{remote.url}: no such dataset: no object under this prefix")
    if MARKER not in objects:
        raise UserError(
            f"{remote.url}: incomplete dataset: no {MARKER} object (an upload was interrupted or "
            "is still running; rerun the command that writes it)"
        )


def exists(location: str | os.PathLike) -> bool:
    """Whether the folder at `location` is there: a local folder, or a prefix holding at least
    one object that is not hidden. Whether it is complete is each reader's own check."""
    if not is_url(location):
        return Path(location).is_dir()
    remote = Remote.of(location)
    with storage_errors(remote.url):
        return bool(listing(filesystem(), remote))


def md5_hex(path: Path) -> str:
    h = hashlib.md5(usedforsecurity=False)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def download(fs: Any, remote: Remote, relatives: list[str], folder: Path) -> None:
    """The objects `relatives` into `folder`, each renamed into place once complete."""
    if not relatives:
        return
    temps = []
    for rel in relatives:
        dest = folder / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        temps.append(dest.with_name(f".{dest.name}.{os.getpid()}.partial"))
    try:
        fs.get([remote.path(r) for r in relatives], [str(t) for t in temps])  # concurrent, streamed
        for rel, tmp in zip(relatives, temps):
            os.replace(tmp, folder / rel)
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)


def check_unchanged(fs: Any, remote: Remote, objects: Mapping[str, dict]) -> None:
    """A publish running while we read deletes the manifest object first and writes it last, so
    a manifest still as we listed it means every object we read belongs to one complete state."""
    now = listing(fs, remote).get(MARKER)
    then = objects.get(MARKER)
    if then is not None and (
        now is None or (now["etag"], now["modified"]) != (then["etag"], then["modified"])
    ):
        raise UserError(
            f"{remote.url}: the dataset changed while it was read; run the command again"
        )


# --- readers: the cache, and a fresh copy for verify ---------------------------------------------
def object_cache_root() -> Path:
    """Where the local copies of remote folders live (docs/data-contract.md §5); the trainer's
    decoded cache has its own root (`mmcd_model.data.cache.cache_root`)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mmcd" / "objects"


def cache_folder(remote: Remote) -> Path:
    """The local copy of one prefix: readable by name, unique by the URL's digest."""
    tag = hashlib.sha256(remote.url.encode()).hexdigest()[:16]
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", remote.key)[-60:].strip("-.")
    return object_cache_root() / f"{name}-{tag}"


def index_path(folder: Path) -> Path:
    return folder.with_name(folder.name + ".objects.json")  # beside the copy, never inside it


def read_index(folder: Path) -> dict[str, dict]:
    try:
        return json.loads(index_path(folder).read_text())
    except (OSError, ValueError):
        return {}


def sync_cache(fs: Any, remote: Remote, objects: Mapping[str, dict], folder: Path) -> None:
    """Make `folder` hold exactly `objects`: download what is new or changed (by ETag and size)."""
    folder.mkdir(parents=True, exist_ok=True)
    remove_partials(folder)
    index = read_index(folder)
    stale = [
        rel
        for rel, obj in sorted(objects.items())
        if index.get(rel) != obj
        or not (folder / rel).is_file()
        or (folder / rel).stat().st_size != obj["size"]
    ]
    index_path(folder).unlink(
        missing_ok=True
    )  # a crash from here on must not leave a trusted index
    download(fs, remote, stale, folder)
    for p in sorted(folder.rglob("*"), reverse=True):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and rel not in objects:
            p.unlink()
        elif p.is_dir() and not any(p.iterdir()):
            p.rmdir()
    write_json(index_path(folder), dict(objects))


def materialise(url: str | os.PathLike) -> Path:
    """A local, up-to-date copy of the complete dataset or case folder at `url` (in the cache)."""
    remote = Remote.of(url)
    with storage_errors(remote.url):
        fs = filesystem()
        objects = listing(fs, remote)
        require_complete(remote, objects)
        folder = cache_folder(remote)
        sync_cache(fs, remote, objects, folder)
        check_unchanged(fs, remote, objects)
    return folder


def readable_folder(path: str | os.PathLike) -> Path:
    """`path` itself when local; else the local copy of the remote folder. A split folder
    (`…/cases/D/test`) is read through its case folder, whose manifest says it is complete."""
    if not is_url(path):
        return Path(path)
    url = str(path).rstrip("/")
    parent, _, name = url.rpartition("/")
    if name in schema.SPLITS:
        return materialise(parent) / name
    return materialise(url)


@contextlib.contextmanager
def fresh_copy(url: str | os.PathLike) -> Iterator[tuple[Path, list[str]]]:
    """The complete folder at `url` downloaded afresh into a temporary folder (removed on exit),
    and a problem line for each object whose bytes do not match the MD5 its ETag states (single-
    part uploads only: a multipart ETag is not a digest of the bytes)."""
    remote = Remote.of(url)
    root = object_cache_root()
    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".fresh-", dir=root) as tmp:
        with storage_errors(remote.url):
            fs = filesystem()
            objects = listing(fs, remote)
            require_complete(remote, objects)
            download(fs, remote, sorted(objects), Path(tmp))
            check_unchanged(fs, remote, objects)
        problems = [
            f"{remote.url}/{rel}: bytes read differ from the object's ETag (MD5)"
            for rel, obj in sorted(objects.items())
            if re.fullmatch(r"[0-9a-f]{32}", obj["etag"])
            and md5_hex(Path(tmp) / rel) != obj["etag"]
        ]
        yield Path(tmp), problems


# --- writers: stage locally, then publish --------------------------------------------------------
def local_files(folder: Path) -> dict[str, Path]:
    """relative path → file of everything a publish uploads: hidden names (temporaries, a case
    being built) are left out, as the local readers leave them out."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and not hidden(rel):
            out[rel] = p
    return out


def put_markers(fs: Any, remote: Remote, files: Mapping[str, Path], markers: list[str]) -> None:
    """The manifest objects, last, deepest folder first: the dataset's own completes the publish."""
    for rel in sorted(markers, key=lambda m: (-m.count("/"), m)):
        fs.put_file(str(files[rel]), remote.path(rel))


def publish(fs: Any, folder: Path, remote: Remote, before: Mapping[str, dict]) -> bool:
    """Make the prefix hold exactly the files of `folder` (see the module docstring for the
    order); `before` is its listing. Returns whether anything changed."""
    files = local_files(folder)
    changed = [
        rel
        for rel, p in files.items()
        if rel not in before
        or before[rel]["size"] != p.stat().st_size
        or before[rel]["etag"] != md5_hex(p)
    ]
    gone = sorted(set(before) - set(files))
    touched = changed + gone
    if not touched:
        return False
    markers = {m for m in set(files) | set(before) if PurePosixPath(m).name == MARKER}
    if doomed := [remote.path(m) for m in touched if m in markers and m in before]:
        fs.rm(doomed)
    if uploads := [rel for rel in changed if rel not in markers]:
        fs.put([str(files[r]) for r in uploads], [remote.path(r) for r in uploads])
    if removed := [remote.path(rel) for rel in gone if rel not in markers]:
        fs.rm(removed)
    put_markers(fs, remote, files, [m for m in changed if m in markers])
    return True


def staged(
    url: str | os.PathLike, write: Callable[[Path], T], need_complete: bool, command: str
) -> T:
    """Run `write` on a local folder holding what the prefix holds now, then publish the folder
    to the prefix, holding the prefix's writer lease throughout; the published folder becomes
    the cache's copy. `need_complete`: refuse a prefix without its manifest object (split reads
    the dataset; ingest may resume into one)."""
    remote = Remote.of(url)
    root = object_cache_root()
    root.mkdir(parents=True, exist_ok=True)
    fs = filesystem()
    with writer_lock.held(remote.url, command):  # the prefix's lease object (writer_lock.lock_for)
        return publish_staged(fs, remote, root, write, need_complete)


def publish_staged(
    fs: Any, remote: Remote, root: Path, write: Callable[[Path], T], need_complete: bool
) -> T:
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=root))
    try:
        with storage_errors(remote.url):
            before = listing(fs, remote)
            if need_complete:
                require_complete(remote, before)
            folder = cache_folder(remote)
            sync_cache(fs, remote, before, folder)
            shutil.copytree(folder, staging, dirs_exist_ok=True)
        result = write(staging)
        with storage_errors(remote.url):
            if publish(fs, staging, remote, before):
                adopt(fs, remote, staging, folder)
        return result
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def adopt(fs: Any, remote: Remote, staging: Path, folder: Path) -> None:
    """The published staging folder becomes the cache's copy, so the next reader downloads
    nothing."""
    index_path(folder).unlink(missing_ok=True)
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(
        staging, folder
    )  # hidden leftovers in it are not objects: the next sync removes them
    objects = listing(fs, remote)
    if set(objects) == set(local_files(folder)):
        write_json(index_path(folder), objects)
