"""An `s3://` URL and the client that reaches it: the one URL rule, a prefix as fsspec names it,
the s3fs filesystem of the current environment, and a failure of the store as one line without
a credential in it (docs/data-contract.md §5).

Below both users of object storage: `object_store` (a dataset's objects: the cache, verify's
fresh copy, publishing) and `writer_lock` (the lease object of a prefix, the writer lock's
object-store form), so neither imports the other to reach a URL.

Endpoint, credentials and region come from the environment as boto reads them, or from an
fsspec configuration (docs/data-contract.md §5); s3fs is imported only when a URL is used:
`pip install -e .[s3]`.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmcd_data.errors import UserError

SCHEME = "s3"
SECRET_ENV = (
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_ACCESS_KEY_ID",
)  # blanked in messages
URL_RE = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$")


# --- URLs and prefixes ---------------------------------------------------------------------------
def is_url(path: object) -> bool:
    """Whether `path` names a remote location (`scheme://…`) rather than a local path. A scheme
    other than s3 is refused here, so it can never be taken for a local folder named `gs:`."""
    m = URL_RE.match(str(path))
    if m is None:
        return False
    if m.group(1).lower() != SCHEME:
        raise UserError(f"{path}: only {SCHEME}:// URLs are supported for object storage")
    return True


def join(location: str | os.PathLike, relative: str) -> str:
    """`location/relative` for a URL or a local path, as a message shows it."""
    return (
        f"{str(location).rstrip('/')}/{relative}"
        if is_url(location)
        else str(Path(location) / relative)
    )


@dataclass(frozen=True)
class Remote:
    """One s3:// prefix: the URL as the user gave it and the fsspec path (`bucket/prefix`)."""

    url: str
    key: str

    @classmethod
    def of(cls, url: str | os.PathLike) -> Remote:
        m = URL_RE.match(str(url))
        key = m.group(2).strip("/") if m else ""
        if not key or ".." in key.split("/"):
            raise UserError(f"{url}: name a bucket and a prefix, e.g. s3://bucket/datasets/mmcd")
        return cls(str(url).rstrip("/"), key)

    def path(self, relative: str) -> str:
        return f"{self.key}/{relative}"


# --- the client, and what its errors may show ----------------------------------------------------
_CLIENTS: dict[
    tuple, Any
] = {}  # one client per environment: building one costs a few tenths of a second


def filesystem() -> Any:
    """The s3fs filesystem for the current environment. Listings are never cached, so a command
    sees the objects as they are now; a changed endpoint or credential gets a new client."""
    try:
        import fsspec
        import s3fs  # noqa: F401 — imported for its error: fsspec would say less
    except ImportError:
        raise UserError("s3:// paths need s3fs and fsspec: pip install -e .[s3]") from None
    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith(("AWS_", "FSSPEC_"))))
    if env not in _CLIENTS:
        _CLIENTS.clear()
        _CLIENTS[env] = fsspec.filesystem(
            SCHEME, skip_instance_cache=True, use_listings_cache=False
        )
    return _CLIENTS[env]


def redact(text: str) -> str:
    """`text` with the value of every credential variable blanked out."""
    for name in SECRET_ENV:
        value = os.environ.get(name)
        if value and len(value) >= 4:
            text = text.replace(value, "***")
    return text


@contextlib.contextmanager
def storage_errors(url: str) -> Iterator[None]:
    """A failure of the object store (no credentials, no bucket, refused, unreachable) as one
    UserError naming the URL, with no credential in it."""
    try:
        yield
    except (UserError, KeyboardInterrupt):
        raise
    except Exception as e:  # noqa: BLE001 — botocore's errors share no base with OSError
        if not is_client_error(e):
            raise
        detail = " ".join(str(e).split()) or e.__class__.__name__
        raise UserError(
            redact(f"{url}: object storage: {e.__class__.__name__}: {detail}")
        ) from None


def is_client_error(e: BaseException) -> bool:
    if isinstance(e, OSError):  # s3fs turns most S3 errors into OSError subclasses
        return True
    try:
        from botocore.exceptions import BotoCoreError, ClientError
    except ImportError:
        return False
    return isinstance(e, (BotoCoreError, ClientError))
