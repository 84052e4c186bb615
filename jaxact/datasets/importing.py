"""What every importer (hdf5.py, lerobot.py) does around reading its source: claim the
destination, then check -> batch -> flush the episodes into a temporary directory beside it,
renamed into place only when complete (a failed import leaves the old `dst`, or nothing).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Iterable, Mapping

from jaxact.datasets import format as F
from jaxact.datasets import validate as V
from jaxact.spec import RobotSpec


def claim_destination(dst: Path, overwrite: bool, what: str = "import") -> None:
    """Remove what dead writers left beside `dst`; refuse an existing `dst` unless `overwrite`
    (`what` opens the error: "import", or "export" for an exporter)."""
    F.clean_stale(dst)
    if dst.exists() and not overwrite:
        raise ValueError(f"{what}: {dst} already exists (pass --overwrite)")


def write_import(
    dst: Path,
    episodes: Iterable[tuple[dict, int, str, Mapping[str, str | None]]],
    spec: RobotSpec,
    source: str,
    tool: str,
    episodes_per_part: int,
    extra_meta: Mapping[str, Any] | None = None,
) -> F.Dataset:
    """Write `episodes` — (episode, index, where, names) tuples, read lazily — as a new native
    dataset at `dst`, `episodes_per_part` to a part so memory stays bounded.

    Each episode is checked (`validate.check_episode`: `where` opens its errors, `names` maps
    this format's keys to the source's) and must share the first one's image size. An OSError
    (disk full, permissions) is restated naming `tool` and `dst`; on any failure the temporary
    directory is removed.
    """
    tmp = F.tmp_sibling(dst, "import")
    try:
        batch: list[dict] = []
        written = False
        image_shape = None  # the first episode's; every later one must match it
        for ep, index, where, names in episodes:
            image_shape = V.check_episode(ep, spec, index, image_shape, where=where,
                                          names=names)["image_shape"]
            batch.append(ep)
            if len(batch) == episodes_per_part:
                written = F.write_or_append(tmp, batch, spec, written, source, extra_meta)
                batch = []
        if batch:
            F.write_or_append(tmp, batch, spec, written, source, extra_meta)
        F.replace_dir(tmp, dst)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError):
            raise F.write_failed(tool, dst, err, "nothing was written") from err
        raise
    return F.open_dataset(dst)
