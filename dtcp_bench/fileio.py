"""Two file idioms every stage shares: an atomic write (a temporary sibling, then one ``os.replace``, so a
reader or a kill never sees half a file) and a file's sha256. Imports nothing of the project."""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

HASH_CHUNK = 1 << 20  # [bytes] read size when hashing a file


def sha256_file(path: str | Path) -> str:
    """The hex sha256 of a file's bytes, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _temporary(path: Path, prefix: str, suffix: str) -> Path:
    """A sibling name no other writer uses (process id and a random tag)."""
    return path.with_name(f"{prefix}{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}{suffix}")


def atomic_write_bytes(
    path: str | Path, data: bytes, *, fsync: bool = False, prefix: str = ".", suffix: str = ".tmp"
) -> None:
    """Write ``data`` to ``path`` atomically; ``fsync``: force it to disk before the rename. ``prefix`` and
    ``suffix`` name the temporary file (a dataset's clean-up finds its own by prefix)."""
    path = Path(path)
    tmp = _temporary(path, prefix, suffix)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(
    path: str | Path, text: str, *, fsync: bool = False, prefix: str = ".", suffix: str = ".tmp"
) -> None:
    """``atomic_write_bytes`` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync, prefix=prefix, suffix=suffix)
