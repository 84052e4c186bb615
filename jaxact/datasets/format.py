"""The native on-disk dataset format (see data/README.md): writer, appender, reader.

A dataset is a directory of immutable *parts* (flat, memory-mappable .npy arrays of whole
episodes) and *versions* (a meta.json that lists the parts and the episodes). `CURRENT` names the
live version and is replaced atomically, so a reader always sees a complete version, and an
append writes only the new episodes (a new part) plus a new meta.json.

Pure numpy: no jax import, so tools that only read data stay light.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from jaxact.datasets import validate as V
from jaxact.spec import RobotSpec

FORMAT_NAME = "jaxact-dataset"
FORMAT_VERSION = 1
# Version 2: some episode records carry an "origin" (the s0 / F-T zero of the episode a branch
# continues, e.g. a DAgger label). A reader that ignored it would encode those episodes against
# their first frame, so older readers are refused; a dataset without origins stays version 1.
ORIGIN_FORMAT_VERSION = 2
SUPPORTED_FORMAT_VERSIONS = (1, 2)
CURRENT_FILE = "CURRENT"
META_FILE = "meta.json"
PARTS_DIR = "parts"
LOCK_FILE = ".lock"
LOCK_TIMEOUT_S = 60.0  # how long an append waits for another writer before refusing
_VERSION_NAME = re.compile(r"v\d{6}")
# Hidden working names: .NAME.<tag>-<pid>-<hex> beside a dataset, .<name>.tmp-<pid>-<hex> inside
# one. The writer's pid lets a later writer tell a dead writer's leftovers from live work.
_TMP_TAGS = ("tmp", "import", "export", "old")


# --------------------------------------------------------------------------------------------
# writing


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _fsync_write(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _save_npy(path: Path, arrays: Sequence[np.ndarray], dtype, shape: tuple[int, ...]) -> str:
    """Write the concatenation of `arrays` as one .npy of `shape`; returns the file's sha256.

    Plain buffered writes, not a memory map: on a full disk a write into a mapped sparse file
    kills the process with SIGBUS, while write() raises OSError (ENOSPC, or EFBIG at a file-size
    limit) that the caller turns into a clean failure. The hash is taken from the bytes as they
    are written (no second read).
    """
    dtype = np.dtype(dtype)
    h = hashlib.sha256()

    class _Hashing:
        def __init__(self, f):
            self.f = f

        def write(self, b):
            h.update(b)
            return self.f.write(b)

    try:
        with open(path, "wb") as f:
            out = _Hashing(f)
            header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                      "shape": tuple(int(v) for v in shape)}
            np.lib.format.write_array_header_1_0(out, header)
            for a in arrays:
                flat = np.ascontiguousarray(a, dtype=dtype).reshape(-1).view(np.uint8)
                for s in range(0, flat.size, 1 << 22):
                    out.write(flat[s : s + (1 << 22)].data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:  # write() errors carry no file name: add it
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    return h.hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def tmp_sibling(dst: Path, tag: str) -> Path:
    """A hidden working name beside `dst` that records this process's pid (see clean_stale)."""
    assert tag in _TMP_TAGS, tag
    return dst.parent / f".{dst.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def clean_stale(dst) -> list[str]:
    """Remove what writers that died (SIGKILL, power loss) left beside `dst`; returns the names.

    A writer killed between the two renames of an overwrite leaves `dst` missing and the old
    dataset under `.NAME.old-*`: that one is renamed back, so the previous version is live again.
    Only entries whose recorded pid is no longer running are touched.
    """
    dst = Path(dst)
    if not dst.parent.is_dir():
        return []
    pat = re.compile(rf"\.{re.escape(dst.name)}\.({'|'.join(_TMP_TAGS)})-(\d+)-[0-9a-f]{{8}}")
    removed = []
    for p in sorted(dst.parent.iterdir()):
        m = pat.fullmatch(p.name)
        if not m or _pid_alive(int(m.group(2))):
            continue
        if m.group(1) == "old" and not dst.exists():
            os.rename(p, dst)
            removed.append(f"{p.name} -> {dst.name}")
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed


def _check_episodes(episodes, spec: RobotSpec, layout: Mapping[str, Any] | None):
    """Validate every episode before anything is written; returns the normalised episodes."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError(
            "write_dataset: empty dataset (expected at least one episode)" if layout is None
            else "append_episodes: no episodes given (expected at least one)"
        )
    image_shape = layout["image_shape"] if layout else None
    sim = layout["sim"] if layout else None
    sim_ep = layout["sim_episode"] if layout else None
    first = layout["first_index"] if layout else 0
    stores_images = layout["stores_images"] if layout else None
    checked = []
    for i, ep in enumerate(episodes):
        c = V.check_episode(ep, spec, first + i, image_shape, sim, sim_ep)
        if stores_images is None:
            image_shape = c["image_shape"]
            sim = {k: (a.shape[1:], a.dtype.str) for k, a in c["sim"].items()}
            sim_ep = {k: (a.shape, a.dtype.str) for k, a in c["sim_episode"].items()}
            stores_images = bool(c["images"])
        elif bool(c["images"]) != stores_images:
            raise ValueError(
                f"episode {first + i}, key 'images': "
                + ("missing, but the other episodes of the dataset have images"
                   if stores_images else "given, but the other episodes of the dataset have none")
            )
        checked.append(c)
    return checked


def _write_part(part_dir: Path, checked: list[dict], spec: RobotSpec, first_episode: int) -> dict:
    """Write one part (the arrays of `checked` episodes, concatenated) into `part_dir`.

    Returns the layout facts and `sha256` ({file key: hex digest of the whole .npy file}), which
    meta.json records so that validate_dataset can tell a damaged or edited file.
    """
    part_dir.mkdir(parents=True)
    lengths = np.array([c["length"] for c in checked], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    n = int(lengths.sum())
    sha: dict[str, str] = {}

    def save(rel: str, arrays: list[np.ndarray], rows: int) -> None:
        path = part_dir / f"{rel}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        a0 = np.asarray(arrays[0])
        sha[rel] = _save_npy(path, arrays, a0.dtype, (rows, *a0.shape[1:]))

    def save_concat(rel: str, arrays: list[np.ndarray]) -> None:
        save(rel, arrays, n)

    for key in ("state", "action") + (("ft",) if spec.has_ft else ()):
        save_concat(key, [c[key] for c in checked])
    save_concat(
        "episode_index",
        [np.full(c["length"], first_episode + i, np.int32) for i, c in enumerate(checked)],
    )
    save_concat("frame_index", [np.arange(c["length"], dtype=np.int32) for c in checked])
    if checked[0]["images"]:
        for cam in spec.cameras:
            save_concat(f"images/{cam}", [c["images"][cam] for c in checked])
    for k in checked[0]["sim"]:
        save_concat(f"sim/{k}", [c["sim"][k] for c in checked])
    for k in checked[0]["sim_episode"]:
        save(f"sim_episode/{k}", [np.stack([c["sim_episode"][k] for c in checked])], len(checked))
    save("episode_starts", [starts], len(starts))
    save("episode_lengths", [lengths], len(lengths))
    return {"num_frames": n, "num_episodes": len(checked), "starts": starts, "lengths": lengths,
            "sha256": dict(sorted(sha.items()))}


def _array_layout(checked: list[dict], spec: RobotSpec) -> dict[str, Any]:
    c = checked[0]
    arrays = {
        "state": {"shape": [spec.state_dim], "dtype": "float32"},
        "action": {"shape": [spec.action_dim], "dtype": "float32"},
        "episode_index": {"shape": [], "dtype": "int32"},
        "frame_index": {"shape": [], "dtype": "int32"},
    }
    if spec.has_ft:
        arrays["ft"] = {"shape": [spec.ft_dim], "dtype": "float32"}
    if c["images"]:
        h, w = c["image_shape"]
        for cam in spec.cameras:
            arrays[f"images/{cam}"] = {"shape": [h, w, 3], "dtype": "uint8"}
    for k, a in c["sim"].items():
        arrays[f"sim/{k}"] = {"shape": list(a.shape[1:]), "dtype": a.dtype.str}
    sim_episode = {k: {"shape": list(a.shape), "dtype": a.dtype.str} for k, a in c["sim_episode"].items()}
    return {"arrays": arrays, "sim_episode_arrays": sim_episode}


def _episode_records(checked, part_index: int, info: dict) -> list[dict]:
    return [
        {
            "part": part_index,
            "part_episode": j,
            "start": int(info["starts"][j]),
            "length": int(info["lengths"][j]),
            **({"origin": c["origin"]} if c.get("origin") is not None else {}),
            "meta": c["meta"],
        }
        for j, c in enumerate(checked)
    ]


def _format_version(records: list[dict], at_least: int = FORMAT_VERSION) -> int:
    return max(at_least, ORIGIN_FORMAT_VERSION if any("origin" in r for r in records) else 1)


def write_dataset(
    path,
    episodes: Sequence[Mapping[str, Any]],
    spec: RobotSpec,
    fps: float | None = None,
    source: str = "",
    extra_meta: Mapping[str, Any] | None = None,
    render_shape: tuple[int, int] | None = None,
    overwrite: bool = False,
    created: str | None = None,
) -> "Dataset":
    """Write a new dataset at `path` (built in a temporary sibling directory, then renamed).

    episodes: [{"state": (T, D) f32, "ft": (T, 6) f32 raw, "action": (T, D) f32,
                "images": {cam: (T, H, W, 3) uint8} (optional), "sim": {key: (T, ...)} (optional),
                "sim_episode": {key: array} (optional, per-episode layout), "meta": {...}}]
    fps overrides spec.fps (the stored spec carries the dataset's rate). `render_shape` records
    the (H, W) a render_fn produces when no images are stored. `created` (ISO 8601) replaces the
    wall-clock stamp, for byte-identical datasets from identical inputs. Returns the opened dataset.
    """
    path = Path(path)
    if fps is not None and float(fps) != spec.fps:
        spec = RobotSpec(spec.joint_names, spec.rail_dims, spec.cameras, float(fps), spec.has_ft)
    clean_stale(path)
    if path.exists() and not overwrite:
        raise ValueError(f"write_dataset: {path} already exists (pass overwrite=True, or append)")
    checked = _check_episodes(episodes, spec, None)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path, "tmp")
    try:
        info = _write_part(tmp / PARTS_DIR / "p000001", checked, spec, 0)
        stores_images = bool(checked[0]["images"])
        image_shape = checked[0]["image_shape"] if stores_images else render_shape
        meta = {
            "format": FORMAT_NAME,
            "format_version": _format_version(_episode_records(checked, 0, info)),
            "version": 1,
            "created": created or _now(),
            "updated": created or _now(),
            "source": str(source),
            "fps": spec.fps,
            "spec": spec.to_dict(),
            "has_ft": spec.has_ft,
            "cameras": [
                {
                    "name": cam,
                    "height": None if image_shape is None else int(image_shape[0]),
                    "width": None if image_shape is None else int(image_shape[1]),
                    "stored": stores_images,
                }
                for cam in spec.cameras
            ],
            **_array_layout(checked, spec),
            "parts": [{"name": "p000001", "num_frames": info["num_frames"],
                       "num_episodes": info["num_episodes"], "sha256": info["sha256"]}],
            "episodes": _episode_records(checked, 0, info),
            "extra": V._json_able("extra_meta", dict(extra_meta or {})),
        }
        _write_version(tmp, meta)
        (tmp / LOCK_FILE).touch()  # part of the dataset from the start: a lock leaves no trace
        _fsync_write(tmp / CURRENT_FILE, "v000001\n")
        replace_dir(tmp, path)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise write_failed("write_dataset", path, e,
                               "nothing was written" + (" (the existing dataset is unchanged)"
                                                        if path.exists() else "")) from e
        raise
    return open_dataset(path)


def write_failed(what: str, path: Path, err: OSError, state: str) -> OSError:
    """An OSError (disk full, file too large, permission) restated with the dataset and what
    was left: the caller's previous state, never a half-written one."""
    where = f" ({err.filename})" if err.filename else ""
    reason = err.strerror or str(err)
    return OSError(err.errno, f"{what}: writing {path} failed: {reason}{where}; {state}")


def write_or_append(path, episodes, spec: RobotSpec, written: bool, source: str,
                    extra_meta: Mapping[str, Any] | None = None) -> bool:
    """Stream episodes into a dataset part by part: the first call writes it, later ones append.
    Returns True (the new `written`), so an importer keeps memory to one part at a time."""
    if written:
        append_episodes(path, episodes)
    else:
        write_dataset(path, episodes, spec, source=source, extra_meta=extra_meta)
    return True


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def replace_dir(tmp: Path, dst: Path) -> None:
    """Move the finished directory `tmp` to `dst`, replacing any old `dst` only once `tmp` is
    complete. Where the OS can swap two directories atomically, `dst` is always either the old
    or the new one; elsewhere the old one is renamed aside first (`.NAME.old-*`, which
    clean_stale renames back if the writer dies before the second rename)."""
    if dst.exists():
        if _exchange(tmp, dst):
            shutil.rmtree(tmp)  # now holds the old dataset
            return
        trash = tmp_sibling(dst, "old")
        os.rename(dst, trash)
        os.rename(tmp, dst)
        shutil.rmtree(trash)
    else:
        os.rename(tmp, dst)


def _inner_tmp(parent: Path, name: str) -> Path:
    return parent / f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _write_version(root: Path, meta: dict) -> str:
    name = f"v{meta['version']:06d}"
    tmp = _inner_tmp(root, name)
    tmp.mkdir()
    _fsync_write(tmp / META_FILE, json.dumps(meta, indent=1, allow_nan=False))
    os.rename(tmp, root / name)
    return name


def _add_part(root: Path, checked: list[dict], spec: RobotSpec, first_episode: int) -> dict:
    """Write `checked` as a new part under a hidden name, then rename it into parts/."""
    taken = [int(p.name[1:]) for p in (root / PARTS_DIR).iterdir()
             if len(p.name) == 7 and p.name[0] == "p" and p.name[1:].isdigit()]
    name = f"p{max(taken, default=0) + 1:06d}"
    tmp_part = _inner_tmp(root / PARTS_DIR, name)
    try:
        info = _write_part(tmp_part, checked, spec, first_episode)
        os.rename(tmp_part, root / PARTS_DIR / name)
    except BaseException:
        shutil.rmtree(tmp_part, ignore_errors=True)
        raise
    return {"name": name, "num_frames": info["num_frames"], "num_episodes": info["num_episodes"],
            "sha256": info["sha256"], "starts": info["starts"], "lengths": info["lengths"]}


def _commit_version(root: Path, new: dict) -> None:
    """Write meta.json of the next version, then point CURRENT at it (atomic replace)."""
    new["version"] = int(new["version"]) + 1
    new["updated"] = _now()
    new["parts"] = [{k: p[k] for k in ("name", "num_frames", "num_episodes", "sha256") if k in p}
                    for p in new["parts"]]
    vname = _write_version(root, new)
    tmp_current = _inner_tmp(root, CURRENT_FILE)
    _fsync_write(tmp_current, vname + "\n")
    os.replace(tmp_current, root / CURRENT_FILE)


@contextlib.contextmanager
def _lock(root: Path, timeout: float = LOCK_TIMEOUT_S):
    """Hold the dataset's writer lock (flock on DATASET/.lock) for the block.

    The kernel drops the lock when its holder dies, so a SIGKILLed writer never leaves the
    dataset locked. A second writer waits up to `timeout` seconds, then is refused.
    """
    if not root.is_dir():
        raise ValueError(f"{root}: not a dataset directory (it does not exist)")
    lock = root / LOCK_FILE
    fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        deadline = time.monotonic() + max(float(timeout), 0.0)
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise ValueError(
                        f"{lock}: another writer is changing this dataset; waited "
                        f"{float(timeout):g} s for it (retry when it has finished)"
                    ) from None
                time.sleep(0.02)
        yield
    finally:
        os.close(fd)  # releases the flock


def _version_names(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and _VERSION_NAME.fullmatch(p.name))


def recover(root: Path) -> list[str]:
    """Remove what a killed writer left inside a dataset; call with the lock held.

    Left by a crash between the steps of an append or a compaction: hidden temporaries
    (`.NAME.tmp-*`), a version directory newer than CURRENT (written, never made live) and a part
    newer than every part a version lists. None of them was ever visible to a reader. Nothing
    is removed on the strength of a damaged meta.json: if CURRENT or any version does not read
    cleanly, only the hidden temporaries go. Returns the removed names.
    """
    removed = []
    for d in (root, root / PARTS_DIR):
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if p.name.startswith(".") and ".tmp-" in p.name:
                    if p.is_dir():
                        shutil.rmtree(p, ignore_errors=True)
                    else:
                        p.unlink(missing_ok=True)
                    removed.append(str(p.relative_to(root)))
    try:
        current, _ = read_meta(root)
        for v in _version_names(root):
            if v > current:
                shutil.rmtree(root / v)
                removed.append(v)
        used = {p["name"] for v in _version_names(root) for p in read_meta(root, v)[1]["parts"]}
    except ValueError:
        return removed
    newest_used = max((int(n[1:]) for n in used if re.fullmatch(r"p\d{6}", n)), default=0)
    if (root / PARTS_DIR).is_dir():
        for p in sorted((root / PARTS_DIR).iterdir()):
            if p.is_dir() and re.fullmatch(r"p\d{6}", p.name) and int(p.name[1:]) > newest_used:
                shutil.rmtree(p)
                removed.append(f"{PARTS_DIR}/{p.name}")
    return removed


def _commit_with_part(root: Path, ds: "Dataset", checked: list[dict], parts: list,
                      episodes: list, what: str) -> None:
    """A new version of `ds`: the parts `parts` (and their episode records `episodes`) kept,
    `checked` written as one more part after them. A write error (disk full) removes what was
    written and leaves `ds`'s version live (the error says so)."""
    try:
        part = _add_part(root, checked, ds.spec, len(episodes))
        new = dict(ds.meta)
        new["parts"] = parts + [part]
        new["episodes"] = episodes + _episode_records(checked, len(parts), part)
        new["format_version"] = _format_version(new["episodes"], int(ds.meta["format_version"]))
        _commit_version(root, new)
    except OSError as e:
        recover(root)
        raise write_failed(what, root, e, f"the dataset stays at version {ds.version}") from e


def append_episodes(path, episodes: Sequence[Mapping[str, Any]],
                    lock_timeout: float = LOCK_TIMEOUT_S) -> "Dataset":
    """Append episodes as a new part and a new version; readers of the old version are unaffected.

    The new part and the new meta.json are complete before `CURRENT` is atomically replaced, so a
    crash at any point leaves the previous version live; the next writer removes the crashed
    one's leftovers (`recover`). Concurrent appends are serialised by the lock: each waits up to
    `lock_timeout` seconds for the other. A write error (disk full) leaves the previous version.
    """
    root = Path(path)
    with _lock(root, lock_timeout):
        recover(root)
        ds = open_dataset(root)
        meta = ds.meta
        layout = {
            "image_shape": ds.image_shape if ds.stores_images else None,
            "stores_images": ds.stores_images,
            "sim": {k[4:]: (tuple(v["shape"]), v["dtype"]) for k, v in meta["arrays"].items()
                    if k.startswith("sim/")},
            "sim_episode": {k: (tuple(v["shape"]), v["dtype"])
                            for k, v in meta["sim_episode_arrays"].items()},
            "first_index": ds.num_episodes,
        }
        checked = _check_episodes(episodes, ds.spec, layout)
        _commit_with_part(root, ds, checked, meta["parts"], meta["episodes"], "append_episodes")
    return open_dataset(root)


def compact_dataset(path) -> "Dataset":
    """Rewrite the live version's episodes as one part, in a new version (appends leave many).

    Gathers then cost one array access per key instead of one per part. Older versions and
    their parts stay on disk until `prune_versions`.
    """
    root = Path(path)
    with _lock(root):
        recover(root)
        ds = open_dataset(root)
        if len(ds.meta["parts"]) == 1:
            return ds
        layout = {"image_shape": ds.image_shape if ds.stores_images else None,
                  "stores_images": ds.stores_images, "sim": None, "sim_episode": None,
                  "first_index": 0}
        checked = _check_episodes(list(ds.episodes()), ds.spec, layout)
        _commit_with_part(root, ds, checked, [], [], "compact_dataset")
    return open_dataset(root)


def prune_versions(path, keep: int = 1) -> list[str]:
    """Delete all but the newest `keep` versions and the parts only they used; returns the
    removed names. Readers that already opened a removed version keep working (their files stay
    mapped), but it can no longer be opened."""
    root = Path(path)
    if keep < 1:
        raise ValueError(f"prune_versions: keep must be >= 1, got {keep}")
    removed = []
    with _lock(root):
        recover(root)
        current, _ = read_meta(root)
        versions = _version_names(root)
        kept = versions[-keep:]
        if current not in kept:
            kept.append(current)
        used = {p["name"] for v in kept for p in read_meta(root, v)[1]["parts"]}
        for v in versions:
            if v not in kept:
                shutil.rmtree(root / v)
                removed.append(v)
        for p in sorted((root / PARTS_DIR).iterdir()):
            if p.name not in used:
                shutil.rmtree(p)
                removed.append(f"{PARTS_DIR}/{p.name}")
    return removed


# --------------------------------------------------------------------------------------------
# reading


class Column:
    """One array key over all parts, addressed by global row (parts concatenated virtually)."""

    def __init__(self, key: str, arrays: list[np.ndarray], offsets: np.ndarray):
        self.key = key
        self.arrays = arrays
        self.offsets = offsets  # (n_parts + 1,) global row where each part starts
        self.shape = (int(offsets[-1]), *arrays[0].shape[1:])
        self.dtype = arrays[0].dtype

    def take(self, rows: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Rows gathered from the memory-mapped parts (`out`, if given, receives them)."""
        rows = np.asarray(rows)
        shape = (*rows.shape, *self.shape[1:])
        if out is None:
            out = np.empty(shape, self.dtype)
        elif out.shape != shape or not out.flags.c_contiguous:
            raise ValueError(f"Column {self.key!r}: out must be C-contiguous {shape}, got {out.shape}")
        if len(self.arrays) == 1:
            np.take(self.arrays[0], rows.reshape(-1), axis=0, out=out.reshape(-1, *self.shape[1:]))
            return out
        flat = rows.reshape(-1)
        part = np.searchsorted(self.offsets, flat, side="right") - 1
        dst = out.reshape(-1, *self.shape[1:])
        for p in np.unique(part):
            sel = np.nonzero(part == p)[0]
            dst[sel] = self.arrays[p][flat[sel] - self.offsets[p]]
        return out

    def copy_rows(self, rows: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out[i] = row rows[i], one copy per row straight into `out` (which may be strided).

        For large rows (images) this beats fancy indexing, which gathers into a temporary
        first; it is how the pipeline fills its (B, n_cam, H, W, 3) buffer without a transpose.
        """
        rows = np.asarray(rows).reshape(-1)
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        local = rows - self.offsets[part]
        arrays = self.arrays
        for i in range(rows.size):
            out[i] = arrays[part[i]][local[i]]
        return out

    def slice(self, start: int, stop: int) -> np.ndarray:
        p = int(np.searchsorted(self.offsets, start, side="right") - 1)
        return self.arrays[p][start - self.offsets[p] : stop - self.offsets[p]]


class Dataset:
    """A read-only view of one version of a native dataset; arrays are memory-mapped."""

    def __init__(self, root: Path, version_name: str, meta: dict):
        self.root = root
        self.version_name = version_name
        self.meta = meta
        self.spec = RobotSpec.from_dict(meta["spec"])
        self._origin_cache = None
        eps = meta["episodes"]
        self.episode_lengths = np.array([e["length"] for e in eps], np.int64)
        part_frames = np.array([p["num_frames"] for p in meta["parts"]], np.int64)
        self.part_offsets = np.concatenate([[0], np.cumsum(part_frames)]).astype(np.int64)
        self.episode_starts = np.array(
            [self.part_offsets[e["part"]] + e["start"] for e in eps], np.int64
        )
        cams = meta["cameras"]
        self.stores_images = bool(cams) and bool(cams[0]["stored"])
        h, w = (cams[0]["height"], cams[0]["width"]) if cams else (None, None)
        self.image_shape = None if h is None else (int(h), int(w))
        self.columns: dict[str, Column] = {}
        for key, info in meta["arrays"].items():
            mms = []
            for p in meta["parts"]:
                file = root / PARTS_DIR / p["name"] / f"{key}.npy"
                mms.append(_load_checked(file, p["num_frames"], info))
            self.columns[key] = Column(key, mms, self.part_offsets)
        self.sim_episode: dict[str, Column] = {}
        ep_offsets = np.concatenate(
            [[0], np.cumsum([p["num_episodes"] for p in meta["parts"]])]
        ).astype(np.int64)
        for key, info in meta["sim_episode_arrays"].items():
            mms = []
            for p in meta["parts"]:
                file = root / PARTS_DIR / p["name"] / "sim_episode" / f"{key}.npy"
                mms.append(_load_checked(file, p["num_episodes"], info))
            self.sim_episode[key] = Column(key, mms, ep_offsets)

    # -- facts ----------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return int(self.meta["version"])

    @property
    def num_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def num_frames(self) -> int:
        return int(self.part_offsets[-1])

    @property
    def fps(self) -> float:
        return float(self.meta["fps"])

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.spec.cameras

    @property
    def sim_keys(self) -> tuple[str, ...]:
        return tuple(k[4:] for k in self.columns if k.startswith("sim/"))

    @property
    def sim_episode_keys(self) -> tuple[str, ...]:
        return tuple(self.sim_episode)

    def episode_meta(self, i: int) -> dict:
        return self.meta["episodes"][self._check_index(i)]["meta"]

    def _check_index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.num_episodes:
            raise ValueError(
                f"{self.root}: episode {i} out of range (the dataset has {self.num_episodes})"
            )
        return i

    # -- data -----------------------------------------------------------------------------
    def episode(self, i: int) -> dict[str, Any]:
        """Episode i as a dict shaped like write_dataset's input (memory-mapped slices)."""
        i = self._check_index(i)
        a, b = int(self.episode_starts[i]), int(self.episode_starts[i] + self.episode_lengths[i])
        out: dict[str, Any] = {"state": self.columns["state"].slice(a, b),
                               "action": self.columns["action"].slice(a, b)}
        if self.spec.has_ft:
            out["ft"] = self.columns["ft"].slice(a, b)
        if self.stores_images:
            out["images"] = {c: self.columns[f"images/{c}"].slice(a, b) for c in self.cameras}
        if self.sim_keys:
            out["sim"] = {k: self.columns[f"sim/{k}"].slice(a, b) for k in self.sim_keys}
        if self.sim_episode:
            out["sim_episode"] = {k: col.take(np.array(i)) for k, col in self.sim_episode.items()}
        origin = self.meta["episodes"][i].get("origin")
        if origin is not None:
            out["origin"] = {k: np.asarray(v, np.float32) for k, v in origin.items()}
        out["meta"] = self.episode_meta(i)
        return out

    @property
    def origin_state(self) -> np.ndarray:
        """(episodes, D) float32: the state each episode is encoded against (s0): its first
        frame's, or the recorded "origin" of an episode that continues another."""
        return self._origins()[0]

    @property
    def origin_ft(self) -> np.ndarray | None:
        """(episodes, 6) float32: the F/T reading each episode's F/T is zeroed at (None
        without F/T)."""
        return self._origins()[1]

    def _origins(self):
        if self._origin_cache is None:
            state = self.columns["state"].take(self.episode_starts)
            ft = self.columns["ft"].take(self.episode_starts) if self.spec.has_ft else None
            for i, rec in enumerate(self.meta["episodes"]):
                if "origin" in rec:
                    state[i] = rec["origin"]["state"]
                    if ft is not None:
                        ft[i] = rec["origin"]["ft"]
            self._origin_cache = (state, ft)
        return self._origin_cache

    def episodes(self) -> Iterable[dict[str, Any]]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.root)!r}, version={self.version}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, cameras={list(self.cameras)}, image_shape="
            f"{self.image_shape}, source={self.meta.get('source')!r})"
        )


def _load_checked(file: Path, rows: int, info: Mapping[str, Any]) -> np.ndarray:
    if not file.exists():
        raise ValueError(f"{file}: missing array file (meta.json lists it; expected {rows} rows)")
    try:
        mm = np.load(file, mmap_mode="r")
    except Exception as e:  # a truncated header is a ValueError, a short file an OSError
        raise ValueError(f"{file}: unreadable .npy ({e})") from e
    expect = (rows, *info["shape"])
    if mm.shape != expect or mm.dtype != np.dtype(info["dtype"]):
        raise ValueError(
            f"{file}: shape {mm.shape} dtype {mm.dtype}, expected {expect} {np.dtype(info['dtype'])}"
            f" as meta.json says"
        )
    return mm


_REQUIRED_META = (
    "format", "format_version", "version", "fps", "spec", "cameras", "arrays",
    "sim_episode_arrays", "parts", "episodes",
)


def read_json_object(file: Path, missing: str, expected: str = "an object") -> dict:
    """The JSON object in `file`; a missing file (`missing` says what that means), invalid JSON
    or another JSON type is a ValueError naming the file."""
    if not file.exists():
        raise ValueError(f"{file}: missing ({missing})")
    try:
        obj = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{file}: not valid JSON ({e})") from e
    if not isinstance(obj, dict):
        raise ValueError(f"{file}: holds a JSON {type(obj).__name__}, expected {expected}")
    return obj


def read_meta(root: Path, version: int | str | None = None) -> tuple[str, dict]:
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a dataset directory (it does not exist)")
    if version is None:
        current = root / CURRENT_FILE
        if not current.exists():
            raise ValueError(f"{current}: missing (expected the name of the live version)")
        name = current.read_text(errors="replace").strip()
        if not _VERSION_NAME.fullmatch(name):
            raise ValueError(f"{current}: holds {name[:40]!r}, expected the name of a version "
                             f"directory such as 'v000001'")
    else:
        name = version if isinstance(version, str) else f"v{int(version):06d}"
    file = root / name / META_FILE
    meta = read_json_object(file, f"version {name!r} not found in {root}",
                            f"an object with keys {list(_REQUIRED_META)}")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"{file}: missing keys {missing} (expected {list(_REQUIRED_META)})")
    if meta["format"] != FORMAT_NAME:
        raise ValueError(f"{file}: key 'format' is {meta['format']!r}, expected {FORMAT_NAME!r}")
    if meta["format_version"] not in SUPPORTED_FORMAT_VERSIONS:
        raise ValueError(
            f"{file}: unknown format version {meta['format_version']!r} (this jaxact reads "
            f"versions {list(SUPPORTED_FORMAT_VERSIONS)}; upgrade jaxact)"
        )
    if not meta["episodes"]:
        raise ValueError(f"{file}: empty dataset (key 'episodes' lists no episode)")
    try:
        spec = RobotSpec.from_dict(meta["spec"])
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{file}, key 'spec': {e}") from e
    _check_meta_layout(file, meta, spec)
    return name, meta


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_meta_layout(file: Path, meta: dict, spec: RobotSpec) -> None:
    """The parts / episodes / arrays / cameras records agree with each other and the spec."""
    def bad(key: str, what: str):
        raise ValueError(f"{file}, key {key!r}: {what}")

    if not isinstance(meta["parts"], list) or not meta["parts"]:
        bad("parts", "expected a non-empty list of {name, num_frames, num_episodes}")
    for i, part in enumerate(meta["parts"]):
        if not (isinstance(part, dict) and isinstance(part.get("name"), str)
                and _is_int(part.get("num_frames")) and _is_int(part.get("num_episodes"))
                and part["num_frames"] >= 0 and part["num_episodes"] >= 0):
            bad(f"parts[{i}]", f"{part!r:.120}, expected {{name: str, num_frames: int >= 0, "
                               f"num_episodes: int >= 0}}")
        if "/" in part["name"] or part["name"].startswith("."):
            bad(f"parts[{i}]", f"name {part['name']!r} is not a part directory name")
    if not isinstance(meta["episodes"], list):
        bad("episodes", "expected a list of {part, part_episode, start, length, meta}")
    seen = [[] for _ in meta["parts"]]
    for i, e in enumerate(meta["episodes"]):
        ok = isinstance(e, dict) and all(_is_int(e.get(k)) for k in ("part", "start", "length"))
        if not ok or not 0 <= e["part"] < len(meta["parts"]):
            bad(f"episodes[{i}]", f"{e!r:.120}, expected {{part: index into 'parts', start: int, "
                                  f"length: int, ...}}")
        part = meta["parts"][e["part"]]
        if e["length"] < 1 or e["start"] < 0 or e["start"] + e["length"] > part["num_frames"]:
            bad(f"episodes[{i}]", f"rows {e['start']}..{e['start'] + e['length']} of part "
                                  f"{part['name']!r}, which has {part['num_frames']} frames "
                                  f"(expected length >= 1 inside the part)")
        seen[e["part"]].append(e)
    for part, eps in zip(meta["parts"], seen):
        frames = sum(e["length"] for e in eps)
        if len(eps) != part["num_episodes"] or frames != part["num_frames"]:
            bad("parts", f"part {part['name']!r} says {part['num_episodes']} episodes / "
                         f"{part['num_frames']} frames but 'episodes' lists {len(eps)} / {frames}")
    for group in ("arrays", "sim_episode_arrays"):
        if not isinstance(meta[group], dict):
            bad(group, "expected {key: {shape, dtype}}")
        for key, info in meta[group].items():
            try:
                ok = (isinstance(info, dict) and isinstance(info["shape"], list)
                      and all(_is_int(v) and v >= 0 for v in info["shape"])
                      and np.dtype(info["dtype"]) is not None)
            except (KeyError, TypeError):
                ok = False
            if not ok or ".." in key or key.startswith("/"):
                bad(f"{group}/{key}", f"{info!r:.120}, expected {{shape: [int, ...], dtype: str}}")
    need = ["state", "action", "episode_index", "frame_index"] + (["ft"] if spec.has_ft else [])
    lacking = [k for k in need if k not in meta["arrays"]]
    if lacking:
        bad("arrays", f"lacks {lacking} (every dataset of this spec has {need})")
    for k, width in (("state", spec.state_dim), ("action", spec.action_dim)):
        if meta["arrays"][k]["shape"] != [width]:
            bad(f"arrays/{k}", f"shape {meta['arrays'][k]['shape']}, expected [{width}] "
                               f"(the spec's {len(spec.joint_names)} joints)")
    cams = meta["cameras"]
    if (not isinstance(cams, list) or [c.get("name") if isinstance(c, dict) else None
                                       for c in cams] != list(spec.cameras)
            or any(not {"height", "width", "stored"} <= set(c) for c in cams)):
        bad("cameras", f"{cams!r:.160}, expected one {{name, height, width, stored}} per spec "
                       f"camera {list(spec.cameras)}")


def open_dataset(path, version: int | str | None = None) -> Dataset:
    """Open the live version (or `version`) of the dataset at `path`, memory-mapping its arrays."""
    root = Path(path)
    name, meta = read_meta(root, version)
    return Dataset(root, name, meta)


def _check_part_checksums(ds: Dataset, part: dict, pdir: Path) -> None:
    """Every file of the part hashes to what meta.json recorded (parts written before checksums
    existed have no `sha256` record and are only checked for layout and values)."""
    sha = part.get("sha256")
    if sha is None:
        return
    keys = (list(ds.meta["arrays"]) + [f"sim_episode/{k}" for k in ds.meta["sim_episode_arrays"]]
            + ["episode_starts", "episode_lengths"])
    lacking = [k for k in keys if k not in sha]
    if lacking:
        raise ValueError(f"{ds.root / ds.version_name / META_FILE}: part {part['name']!r} records "
                         f"no checksum for {lacking} (expected one per file)")
    for key in keys:
        file = pdir / f"{key}.npy"
        if not file.exists():
            raise ValueError(f"{file}: missing array file (meta.json lists it)")
        got = _file_sha256(file)
        if got != sha[key]:
            raise ValueError(
                f"{file}: sha256 {got[:16]}... does not match {str(sha[key])[:16]}... recorded in "
                f"meta.json (the file was changed or damaged after it was written)"
            )


def validate_dataset(path, version=None, check_values: bool = True) -> Dataset:
    """Open a dataset and check it end to end: checksums of every file (where recorded), layout,
    index arrays, and (optionally) values."""
    ds = open_dataset(path, version)
    where = lambda p, key: f"{ds.root / PARTS_DIR / p / key}.npy"  # noqa: E731
    ep0 = 0
    for pi, part in enumerate(ds.meta["parts"]):
        pdir = ds.root / PARTS_DIR / part["name"]
        _check_part_checksums(ds, part, pdir)
        recs = [e for e in ds.meta["episodes"] if e["part"] == pi]
        lengths = _load_checked(pdir / "episode_lengths.npy", part["num_episodes"],
                                {"shape": [], "dtype": "int64"})
        if len(recs) != part["num_episodes"] or not np.array_equal(
            lengths, [e["length"] for e in recs]
        ):
            raise ValueError(
                f"{pdir / 'episode_lengths.npy'}: {lengths.tolist()} does not match meta.json's "
                f"episode lengths {[e['length'] for e in recs]}"
            )
        epi = ds.columns["episode_index"].arrays[pi]
        fri = ds.columns["frame_index"].arrays[pi]
        for j, e in enumerate(recs):
            s, n = e["start"], e["length"]
            if not (np.all(epi[s : s + n] == ep0 + j) and np.array_equal(fri[s : s + n], np.arange(n))):
                raise ValueError(
                    f"{where(part['name'], 'episode_index')}: episode {ep0 + j} rows {s}..{s + n} "
                    f"have the wrong episode/frame index (expected {ep0 + j} and 0..{n - 1})"
                )
        ep0 += len(recs)
        if check_values:
            for key, col in ds.columns.items():
                a = col.arrays[pi]
                if np.issubdtype(a.dtype, np.floating):
                    for s in range(0, len(a), 65536):
                        block = np.asarray(a[s : s + 65536])
                        if not np.all(np.isfinite(block)):
                            r = s + int(np.argwhere(~np.all(np.isfinite(block.reshape(len(block), -1)), 1))[0, 0])
                            e = int(epi[r])
                            raise ValueError(
                                f"{where(part['name'], key)}: episode {e}, key {key!r}: non-finite "
                                f"value at frame {int(fri[r])} (expected finite numbers)"
                            )
    for i, rec in enumerate(ds.meta["episodes"]):  # an origin is checked as when it was written
        if "origin" in rec:
            V._check_origin(f"{ds.root / ds.version_name / META_FILE}: episode {i}",
                            rec["origin"], ds.spec)
    return ds
