"""Checks on episodes before they are written, and on a stored dataset before it is trusted.

Every error is a `ValueError` whose message names where (file or episode), the key, what was
found and what was expected, so a user can fix an importer or a recording without a debugger.
Nothing here writes: the writer runs these checks on *all* episodes before touching the disk.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from jaxact.spec import RobotSpec

EPISODE_KEYS = ("state", "action", "ft", "images", "sim", "sim_episode", "origin", "meta")
ORIGIN_KEYS = ("state", "ft")


def _finite_check(where: str, key: str, x: np.ndarray) -> None:
    if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ValueError(
            f"{where}, key {key!r}: non-finite value {x[tuple(bad)]} at index {tuple(bad.tolist())}"
            f" (expected finite numbers; NaN/inf usually means a dropped sensor reading)"
        )


def _float_array(where: str, key: str, x: Any, width: int, length: int | None) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{where}, key {key!r}: dtype {a.dtype} is not numeric (expected float32)")
    expect = f"(T, {width})" if length is None else f"({length}, {width})"
    if a.ndim != 2 or a.shape[1] != width or (length is not None and a.shape[0] != length):
        raise ValueError(f"{where}, key {key!r}: shape {a.shape}, expected {expect}")
    a = a.astype(np.float32, copy=False)
    _finite_check(where, key, a)
    return a


def check_episode(
    ep: Mapping[str, Any],
    spec: RobotSpec,
    index: int,
    image_shape: tuple[int, int] | None = None,
    sim_layout: Mapping[str, tuple[tuple[int, ...], str]] | None = None,
    sim_episode_layout: Mapping[str, tuple[tuple[int, ...], str]] | None = None,
    where: str | None = None,
    names: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Validate one episode dict and return it normalised (float32 low-dim arrays, uint8 images).

    `image_shape` / `sim_layout` / `sim_episode_layout`, when given, are what the other episodes of
    the dataset have: every episode must agree with them (one dataset, one layout). `names` maps
    this format's keys ("state", "images/<cam>", ...) to the source's (an importer's
    "/observations/qpos"), so that errors name the key the user can find in their file.
    """
    where = where or f"episode {index}"
    if names:
        try:
            return check_episode(ep, spec, index, image_shape, sim_layout, sim_episode_layout,
                                 where)
        except ValueError as e:
            msg = str(e)
            for ours, theirs in names.items():
                if theirs:
                    msg = msg.replace(f"key {ours!r}", f"key {theirs!r}")
            raise ValueError(msg) from None
    if not isinstance(ep, Mapping):
        raise ValueError(f"{where}: expected a dict with keys {list(EPISODE_KEYS)}, got {type(ep)}")
    unknown = sorted(set(ep) - set(EPISODE_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown} (expected a subset of {list(EPISODE_KEYS)})")
    required = ["state", "action"] + (["ft"] if spec.has_ft else [])
    missing = [k for k in required if k not in ep]
    if missing:
        raise ValueError(
            f"{where}: missing keys {missing} (a {spec.state_dim}-D robot with has_ft="
            f"{spec.has_ft} needs {required})"
        )
    state = _float_array(where, "state", ep["state"], spec.state_dim, None)
    length = state.shape[0]
    if length < 1:
        raise ValueError(f"{where}, key 'state': episode has 0 frames (expected at least 1 step)")
    out: dict[str, Any] = {"state": state, "length": length}
    out["action"] = _float_array(where, "action", ep["action"], spec.action_dim, length)
    if spec.has_ft:
        out["ft"] = _float_array(where, "ft", ep["ft"], spec.ft_dim, length)
    elif "ft" in ep and ep["ft"] is not None:
        raise ValueError(f"{where}, key 'ft': the spec says has_ft=False but F/T data was given")

    images = ep.get("images") or {}
    out["images"] = {}
    if images:
        if set(images) != set(spec.cameras):
            raise ValueError(
                f"{where}, key 'images': cameras {sorted(images)}, expected exactly the spec's "
                f"cameras {list(spec.cameras)}"
            )
        for cam in spec.cameras:
            img = np.asarray(images[cam])
            k = f"images/{cam}"
            if img.dtype != np.uint8:
                raise ValueError(f"{where}, key {k!r}: dtype {img.dtype}, expected uint8 RGB")
            if img.ndim != 4 or img.shape[-1] != 3:
                raise ValueError(f"{where}, key {k!r}: shape {img.shape}, expected (T, H, W, 3)")
            if img.shape[0] != length:
                raise ValueError(
                    f"{where}, key {k!r}: {img.shape[0]} frames but 'state' has {length} "
                    f"(expected one image per state)"
                )
            hw = tuple(int(v) for v in img.shape[1:3])
            if image_shape is None:
                image_shape = hw
            elif hw != tuple(image_shape):
                raise ValueError(
                    f"{where}, key {k!r}: image size {hw[0]}x{hw[1]}, expected "
                    f"{image_shape[0]}x{image_shape[1]} (all cameras and episodes share one size; "
                    f"resize at import with --image-size)"
                )
            out["images"][cam] = img
    out["image_shape"] = image_shape

    out["sim"] = _check_group(where, "sim", ep.get("sim") or {}, sim_layout, length)
    out["sim_episode"] = _check_group(
        where, "sim_episode", ep.get("sim_episode") or {}, sim_episode_layout, None
    )
    clash = sorted(set(out["sim"]) & set(out["sim_episode"]))
    if clash:
        raise ValueError(
            f"{where}: keys {clash} appear in both 'sim' and 'sim_episode' (render_fn receives "
            f"one dict of both, so names must be distinct)"
        )
    out["origin"] = _check_origin(where, ep.get("origin"), spec)
    meta = ep.get("meta") or {}
    if not isinstance(meta, Mapping):
        raise ValueError(f"{where}, key 'meta': expected a dict, got {type(meta).__name__}")
    out["meta"] = _json_able(where, dict(meta))
    return out


def _check_origin(where: str, origin: Any, spec: RobotSpec) -> dict[str, list] | None:
    """An episode's own reference, when it is not its first frame: {"state": (D,), "ft": (6,)}
    -- s0 and the F/T zero of the episode it continues (a branch that starts mid-episode
    learns in that episode's frame). None: the first frame is the reference."""
    if origin is None:
        return None
    if not isinstance(origin, Mapping):
        raise ValueError(f"{where}, key 'origin': expected a dict with keys {list(ORIGIN_KEYS)}, "
                         f"got {type(origin).__name__}")
    want = ["state"] + (["ft"] if spec.has_ft else [])
    if sorted(origin) != sorted(want):
        raise ValueError(f"{where}, key 'origin': keys {sorted(origin)}, expected {want} (the "
                         f"state and F/T reading the episode's encoding is relative to)")
    out = {}
    for k in want:
        width = spec.state_dim if k == "state" else spec.ft_dim
        a = np.asarray(origin[k])
        if a.dtype.kind not in "fiu" or a.shape != (width,):
            raise ValueError(f"{where}, key 'origin/{k}': shape {a.shape} dtype {a.dtype}, "
                             f"expected ({width},) numbers")
        a = a.astype(np.float32)
        _finite_check(where, f"origin/{k}", a)
        out[k] = [float(v) for v in a]  # float32 -> JSON -> float32 is exact
    return out


def _check_group(where, group, arrays, layout, length):
    arrays = {str(k): np.asarray(v) for k, v in dict(arrays).items()}
    if layout is not None and set(arrays) != set(layout):
        raise ValueError(
            f"{where}, key {group!r}: arrays {sorted(arrays)}, expected {sorted(layout)} like the "
            f"other episodes of the dataset"
        )
    for k, a in arrays.items():
        key = f"{group}/{k}"
        if a.dtype.kind not in "fiub":
            raise ValueError(f"{where}, key {key!r}: dtype {a.dtype} is not numeric")
        if length is not None and (a.ndim < 1 or a.shape[0] != length):
            raise ValueError(
                f"{where}, key {key!r}: shape {a.shape}, expected ({length}, ...) — one row per "
                f"state"
            )
        if layout is not None:
            tail, dtype = layout[k]
            got_tail = a.shape[1:] if length is not None else a.shape
            if tuple(got_tail) != tuple(tail) or a.dtype != np.dtype(dtype):
                raise ValueError(
                    f"{where}, key {key!r}: per-row shape {tuple(got_tail)} dtype {a.dtype}, "
                    f"expected {tuple(tail)} {dtype} like the other episodes"
                )
        _finite_check(where, key, a)
    return arrays


def _json_able(where: str, meta: dict) -> dict:
    import json

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o).__name__)

    try:
        text = json.dumps(meta, default=default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}, key 'meta': not JSON-serialisable ({e})") from e
    return json.loads(text)


def check_rail_dims(rail_dims, state_dim: int, where: str = "rail dims") -> tuple[int, ...]:
    dims = tuple(int(d) for d in rail_dims)
    bad = [d for d in dims if not 0 <= d < state_dim]
    if bad:
        raise ValueError(
            f"{where}: {bad} out of range for a {state_dim}-D state (expected indices in "
            f"[0, {state_dim}))"
        )
    if len(set(dims)) != len(dims):
        raise ValueError(f"{where}: {dims} has duplicates (expected distinct indices)")
    return dims


def check_image_size(dataset_shape, model_shape, where: str) -> None:
    if model_shape is None:
        return
    model_shape = tuple(int(v) for v in model_shape)
    if dataset_shape is None:
        raise ValueError(
            f"{where}: the model was built for {model_shape[0]}x{model_shape[1]} images but the "
            f"dataset stores none (pass render_fn to render them from the 'sim' arrays)"
        )
    if tuple(dataset_shape) != model_shape:
        raise ValueError(
            f"{where}: images are {dataset_shape[0]}x{dataset_shape[1]} but the model was built "
            f"for {model_shape[0]}x{model_shape[1]} (re-import with --image-size "
            f"{model_shape[0]},{model_shape[1]} or build the model for this size)"
        )
