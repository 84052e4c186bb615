"""Normalization statistics, computed over *encoded* states and actions, and (un)normalization.

Statistics are plain numpy (they are computed once, on the host, over a training split and then
travel as JSON in the dataset and checkpoint metadata); `normalize`/`unnormalize` are pure
jax.numpy and jit/vmap-able. The same definitions serve the numpy policy through `xp=numpy`.

Modes:
  - mean_std: (x - mean) / max(std, floor)
  - min_max:  map [min, max] to [-1, 1]
  - quantile: map [q01, q99] to [-1, 1] (robust to outliers)
The floor keeps near-constant dims (e.g. the X rail in episode-relative frame, which moves by
~1e-5 within an episode) from blowing up to huge normalized values.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

import numpy as np

MODES = ("mean_std", "min_max", "quantile")
DEFAULT_FLOOR = 1e-2
_FIELDS = ("mean", "std", "min", "max", "q01", "q99")


@dataclasses.dataclass(frozen=True)
class Stats:
    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    count: int
    floor: float = DEFAULT_FLOOR

    def __post_init__(self) -> None:
        shapes = {f: np.shape(getattr(self, f)) for f in _FIELDS}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"Stats fields must share one shape, got {shapes}")
        if self.floor <= 0:
            raise ValueError(f"Stats floor must be positive, got {self.floor}")

    @property
    def dim(self) -> int:
        return int(np.shape(self.mean)[-1])

    def to_dict(self) -> dict[str, Any]:
        # float64 -> Python float -> repr is exact, so JSON round-trips losslessly.
        d: dict[str, Any] = {f: np.asarray(getattr(self, f), np.float64).tolist() for f in _FIELDS}
        d["count"] = int(self.count)
        d["floor"] = float(self.floor)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "stats") -> "Stats":
        missing = [k for k in (*_FIELDS, "count") if k not in d]
        if missing:
            raise ValueError(f"{where}: missing keys {missing} (expected {list(_FIELDS)} + count)")
        arrays = {f: np.asarray(d[f], np.float64) for f in _FIELDS}
        for f, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{where}: field {f!r} has non-finite values")
        return cls(**arrays, count=int(d["count"]), floor=float(d.get("floor", DEFAULT_FLOOR)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Stats):
            return NotImplemented
        return (
            all(np.array_equal(getattr(self, f), getattr(other, f)) for f in _FIELDS)
            and self.count == other.count
            and self.floor == other.floor
        )

    __hash__ = None  # type: ignore[assignment]


def compute(x, mask=None, floor: float = DEFAULT_FLOOR) -> Stats:
    """Statistics over every leading axis of x (..., D); `mask` (...,) keeps only valid rows.

    For actions of shape (N, H, D), pass the padding mask (N, H) so padded chunk steps are
    excluded.
    """
    x = np.asarray(x, np.float64)
    if x.ndim < 1 or x.shape[-1] == 0:
        raise ValueError(f"stats need an array of shape (..., D) with D > 0, got {x.shape}")
    rows = x.reshape(-1, x.shape[-1])
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != x.shape[:-1]:
            raise ValueError(f"mask shape {mask.shape} must equal x.shape[:-1] = {x.shape[:-1]}")
        rows = rows[mask.reshape(-1)]
    if rows.shape[0] == 0:
        raise ValueError("stats need at least one (unmasked) row, got none")
    if not np.all(np.isfinite(rows)):
        bad = np.argwhere(~np.isfinite(rows))[0]
        raise ValueError(f"stats input has non-finite values (first at row {bad[0]}, dim {bad[1]})")
    q01, q99 = np.quantile(rows, [0.01, 0.99], axis=0)
    return Stats(
        mean=rows.mean(0),
        std=rows.std(0),
        min=rows.min(0),
        max=rows.max(0),
        q01=q01,
        q99=q99,
        count=int(rows.shape[0]),
        floor=floor,
    )


def _scale_offset(stats: Stats, mode: str, xp):
    """normalized = (x - offset) / scale, for the chosen mode."""
    if mode == "mean_std":
        return xp.maximum(xp.asarray(stats.std), stats.floor), xp.asarray(stats.mean)
    if mode == "min_max":
        lo, hi = xp.asarray(stats.min), xp.asarray(stats.max)
    elif mode == "quantile":
        lo, hi = xp.asarray(stats.q01), xp.asarray(stats.q99)
    else:
        raise ValueError(f"unknown normalization mode {mode!r}: expected one of {list(MODES)}")
    return xp.maximum((hi - lo) / 2, stats.floor), (hi + lo) / 2


def _xp_default():
    from jaxact.encodings import default_xp  # jax.numpy, imported on first use

    return default_xp()


def _check_dim(x, stats: Stats) -> None:
    if x.shape[-1:] != (stats.dim,):
        raise ValueError(f"array of shape {x.shape} does not match {stats.dim}-D statistics")


def normalize(x, stats: Stats, mode: str = "mean_std", xp=None):
    xp = xp or _xp_default()
    x = xp.asarray(x)
    _check_dim(x, stats)
    scale, offset = _scale_offset(stats, mode, xp)
    return ((x - offset) / scale).astype(x.dtype)


def unnormalize(x, stats: Stats, mode: str = "mean_std", xp=None):
    xp = xp or _xp_default()
    x = xp.asarray(x)
    _check_dim(x, stats)
    scale, offset = _scale_offset(stats, mode, xp)
    return (x * scale + offset).astype(x.dtype)


def to_json(stats: Mapping[str, Stats]) -> str:
    """A {key: Stats} mapping (e.g. state, ft, action) as JSON text."""
    return json.dumps({k: v.to_dict() for k, v in stats.items()}, sort_keys=True)


def from_json(text: str, where: str = "normalization stats") -> dict[str, Stats]:
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected an object of {{key: stats}}, got {type(raw).__name__}")
    return {k: Stats.from_dict(v, where=f"{where}[{k!r}]") for k, v in raw.items()}
