"""Files written whole or not at all (facts layer: numpy-free, jax-free)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, IO


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> None:
    """write(binary file object) into a temporary file beside `path`, flushed to disk, then
    renamed into place: a reader (or a run killed midway) sees the old file or the new one,
    never half of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    """`atomic_write` of a UTF-8 text."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))
