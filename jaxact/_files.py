"""Files written whole or not at all, and told apart by their first bytes (facts layer:
numpy-free, jax-free)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Callable, IO, Iterator


@contextlib.contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` with the same suffix (writers that pick the format from
    the name -- matplotlib, imageio, numpy's open_memmap -- write there); renamed onto `path`
    when the block ends normally, removed when it raises: a reader, or a run killed midway,
    sees the old file or the new one, never half of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> None:
    """write(binary file object) into a temporary file beside `path`, flushed to disk, then
    renamed into place (`atomic_target`)."""
    with atomic_target(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: str | Path, text: str) -> None:
    """`atomic_write` of a UTF-8 text."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: str | Path, obj, indent: int = 1) -> None:
    """`obj` as JSON at `path`, written whole or not at all (a benchmark stopped by a device
    call's limit leaves no half file)."""
    atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


ZIP_MAGIC = b"PK\x03\x04"  # an npz archive is a zip


def first_bytes(path: str | Path, what: str, n: int = 4) -> bytes:
    """The first `n` bytes of the file at `path`; a ValueError naming it where there is none
    to read (missing: "no such file"; a directory, no permission: "cannot read a `what` from
    it (the OS's reason)")."""
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read {what} from it ({e.strerror})") from None
