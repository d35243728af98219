"""Files written whole or not at all: a temporary name beside the target, flushed to disk, then
renamed over it; on any failure the temporary is removed, so nothing half-written is left."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["temp_name", "write_bytes", "write_text", "savez"]


def temp_name(path: Path) -> Path:
    """``.<name>.<pid>.tmp`` beside ``path``: what a killed writer leaves, and what the sweep's
    clean-up of torn temporaries (``.*.tmp``) removes."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _replace_from(path: Path, write):
    path = Path(path)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path, data: bytes):
    _replace_from(path, lambda f: f.write(data))


def write_text(path, text: str):
    write_bytes(path, text.encode("utf-8"))


def savez(path, **arrays):
    """``np.savez`` of ``arrays`` (no pickles) to ``path``, atomically."""
    _replace_from(path, lambda f: np.savez(f, **arrays))
