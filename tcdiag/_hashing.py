"""SHA-256 of a file, for provenance (every output's metadata, the output folder's manifest)."""

from __future__ import annotations

import hashlib
import mmap


def file_sha256(path) -> str:
    """The file's SHA-256 (hex), hashed in one ``update`` over a memory map: hashlib releases the
    GIL for the whole file (read block by block, a hashing thread had to take the GIL back after
    every block, and waited behind the decode's numpy work each time)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        try:
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                h.update(m)
        except (ValueError, OSError):  # empty file, or not mappable (a pipe, some network file systems)
            for block in iter(lambda: f.read(16 << 20), b""):
                h.update(block)
    return h.hexdigest()
