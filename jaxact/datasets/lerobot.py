"""LeRobot dataset v3.0 import and export (pyarrow for the tables, PyAV for the videos).

v3.0 layout (several episodes share one parquet file and one mp4 per camera):

    meta/info.json                         codebase_version, fps, features, path templates
    meta/stats.json                        per-feature statistics
    meta/tasks.parquet                     task strings -> task_index
    meta/episodes/chunk-XXX/file-YYY.parquet   one row per episode: episode_index, length, tasks,
                                           data/{chunk,file}_index, dataset_{from,to}_index,
                                           videos/{key}/{chunk_index,file_index,from_timestamp,
                                           to_timestamp}
    data/chunk-XXX/file-YYY.parquet        one row per frame: observation.state, action, ...,
                                           timestamp, frame_index, episode_index, index, task_index
    videos/{key}/chunk-XXX/file-YYY.mp4    the frames of consecutive episodes, back to back
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from jaxact.datasets import format as F
from jaxact.datasets import validate as V
from jaxact.datasets.importing import claim_destination, write_import
from jaxact.spec import FT_DIM, RobotSpec

CODEBASE_VERSION = "v3.0"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
FT_KEYS = ("observation.force_torque", "observation.ft", "observation.wrench",
           "observation.wrist_ft")
IMAGE_PREFIX = "observation.images."
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
JAXACT_META_COLUMN = "jaxact/meta"  # per-episode meta of a jaxact export, as JSON text
# Columns LeRobot writes into every frame table (its DEFAULT_FEATURES), declared or not.
DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _pa():
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


# ---------------------------------------------------------------------------------------------
# import


def _read_info(src: Path) -> dict:
    if not src.is_dir():
        raise ValueError(f"{src}: not a directory (expected a LeRobot v3.0 dataset)")
    f = src / "meta" / "info.json"
    info = F.read_json_object(f, "not a LeRobot dataset: expected meta/info.json")
    for k in ("codebase_version", "fps", "features"):
        if k not in info:
            raise ValueError(f"{f}: missing key {k!r} (expected a LeRobot v3.0 info.json)")
    if not str(info["codebase_version"]).startswith("v3"):
        raise ValueError(
            f"{f}: codebase_version {info['codebase_version']!r}, expected v3.x (convert older "
            f"datasets with lerobot's convert_dataset_v21_to_v30 first)"
        )
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 1e6:
        raise ValueError(f"{f}: key 'fps' is {fps!r}, expected a positive number (frames per s)")
    feats = info["features"]
    if not isinstance(feats, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("shape"), list) for v in feats.values()):
        raise ValueError(f"{f}: key 'features' must map each feature to {{dtype, shape: [...], "
                         f"names}}")
    return info


def _read_parquet(file: Path, columns=None):
    _, pq = _pa()
    try:
        return pq.read_table(file, columns=columns)
    except Exception as e:  # noqa: BLE001 — pyarrow's ArrowInvalid, OSError, ...
        raise ValueError(f"{file}: not a readable parquet file ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200] if str(e) else ''})") from e


def _parquet_names(file: Path) -> list[str]:
    _, pq = _pa()
    try:
        return list(pq.read_schema(file).names)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{file}: not a readable parquet file ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200] if str(e) else ''})") from e


def _feature_names(feat: dict, dim: int, prefix: str) -> list[str]:
    names = feat.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        if len(set(names)) == dim:
            return names
    return [f"{prefix}{i}" for i in range(dim)]


def _column_2d(table, key: str, where: str, width: int | None = None) -> np.ndarray:
    """A numeric (list) column as (rows, width); `width` is what info.json declares."""
    pa, _ = _pa()
    col = table.column(key).combine_chunks()
    t = col.type
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        if col.null_count:
            raise ValueError(f"{where}, column {key!r}: {col.null_count} null rows (expected a "
                             f"value in every row)")
        sizes = np.asarray(col.value_lengths().to_numpy(zero_copy_only=False))
        if width is not None and len(sizes) and (sizes != width).any():
            r = int(np.flatnonzero(sizes != width)[0])
            raise ValueError(f"{where}, column {key!r}: row {r} has {int(sizes[r])} values, "
                             f"expected {width} as meta/info.json's shape says")
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if flat.dtype == object or flat.dtype.kind not in "fiub":
            raise ValueError(f"{where}, column {key!r}: arrow type {t} is not numeric")
        if len(col) and flat.size % len(col):
            raise ValueError(f"{where}, column {key!r}: rows have different lengths")
        return flat.reshape(len(col), -1)
    values = col.to_numpy(zero_copy_only=False)
    if values.dtype == object or values.dtype.kind not in "fiub":
        raise ValueError(f"{where}, column {key!r}: arrow type {t} is not numeric")
    if width is not None and width != 1:
        raise ValueError(f"{where}, column {key!r}: one value per row, expected {width} as "
                         f"meta/info.json's shape says")
    return values[:, None]


def _av_error(e: Exception) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"


class _VideoReader:
    """Decodes episode segments of shared mp4 files, keeping each file open once."""

    def __init__(self, image_size):
        self.image_size = image_size
        self.declared_hw: tuple[int, int] | None = None  # set per camera by the caller
        self._open: dict[Path, Any] = {}

    def frames(self, path: Path, from_ts: float, to_ts: float, length: int, fps: float,
               where: str) -> np.ndarray:
        import av

        if not path.exists():
            raise ValueError(f"{path}: missing video file ({where})")
        if path not in self._open:
            try:
                container = av.open(str(path))
            except Exception as e:  # noqa: BLE001 — av.InvalidDataError, UnicodeDecodeError, ...
                raise ValueError(f"{path}: {where}: not a readable video ({_av_error(e)}); "
                                 f"expected an mp4 with one video stream") from None
            if not container.streams.video:
                container.close()
                raise ValueError(f"{path}: {where}: the file has no video stream (truncated or "
                                 f"not a video; expected an mp4 with one video stream)")
            self._open[path] = container
        container = self._open[path]
        stream = container.streams.video[0]
        tb = float(stream.time_base) if stream.time_base else 1.0 / fps
        half = 0.5 / fps
        out = []
        try:
            container.seek(int(max(from_ts - half, 0.0) / tb), stream=stream, backward=True,
                           any_frame=False)
            for frame in container.decode(stream):
                t = float(frame.pts * tb) if frame.pts is not None else float(frame.time)
                if t < from_ts - half:
                    continue
                if t >= to_ts - half or len(out) == length:
                    break
                if self.image_size is None:
                    out.append(frame.to_ndarray(format="rgb24"))
                else:
                    # Resized by FFmpeg's scaler in the same call that converts the decoded
                    # YUV 4:2:0 frame to RGB: not the chain's resize (transforms.resize_images)
                    # and not its numbers (the test fixture's 16x24 -> 8x12: 2957 of 3456
                    # values differ, by up to 5 levels), kept so imported pixels do not change.
                    h, w = self.image_size
                    out.append(frame.to_ndarray(format="rgb24", width=w, height=h))
        except Exception as e:  # noqa: BLE001 — a damaged stream fails inside the decoder
            raise ValueError(
                f"{path}: {where}: the video cannot be decoded after {len(out)} of the episode's "
                f"{length} frames ({_av_error(e)}); the file is damaged or truncated"
            ) from None
        if self.image_size is None and out and out[0].shape[:2] != tuple(self.declared_hw):
            raise ValueError(
                f"{path}: {where}: frames are {out[0].shape[0]}x{out[0].shape[1]} but "
                f"meta/info.json declares {self.declared_hw[0]}x{self.declared_hw[1]} (fix "
                f"info.json, or resize with --image-size H,W)"
            )
        if len(out) < length:
            raise ValueError(
                f"{path}: {where}: the video has {len(out)} frames between {from_ts:.3f} s and "
                f"{to_ts:.3f} s but the table has {length} rows (expected one frame per row)"
            )
        return np.stack(out).astype(np.uint8)

    def close(self):
        for c in self._open.values():
            c.close()
        self._open.clear()


def import_lerobot(
    src,
    dst,
    rail_dims: Sequence[int] | None,
    cameras: Sequence[str] | None = None,
    ft_key: str | None = None,
    image_size: tuple[int, int] | None = None,
    episodes_per_part: int = 64,
    overwrite: bool = False,
    state_key: str = STATE_KEY,
    action_key: str = ACTION_KEY,
) -> F.Dataset:
    """Import a LeRobot v3.0 dataset directory into a native dataset at `dst`.

    `state_key` (observation.state) -> state, `action_key` (action) -> action, the first of
    FT_KEYS present (or `ft_key`) -> ft, every `observation.images.<cam>` video feature (or
    only `cameras`) -> images/<cam>. `rail_dims` names the rail components of the state. The import is built in a temporary
    directory (episodes_per_part episodes per part, so memory stays bounded) and renamed into
    place when complete.
    """
    src, dst = Path(src), Path(dst)
    info = _read_info(src)
    info_file = src / "meta" / "info.json"
    feats = info["features"]
    fps = float(info["fps"])
    for key in (state_key, action_key):
        if key not in feats:
            raise ValueError(f"{info_file}: features lack {key!r} (found {sorted(feats)})")
    dim = int(np.prod(feats[state_key]["shape"]))
    adim = int(np.prod(feats[action_key]["shape"]))
    if adim != dim:
        raise ValueError(
            f"{info_file}, key {action_key!r}: {adim}-D, expected {dim}-D like {state_key!r} "
            f"(jaxact actions are target joint positions)"
        )
    if rail_dims is None:
        if "jaxact_spec" not in info:
            raise ValueError(
                f"{info_file}: which state dims are rails? Name them (--rail-dims 0,1); only "
                f"datasets exported by jaxact record them"
            )
        rail_dims = info["jaxact_spec"]["rail_dims"]
    rails = V.check_rail_dims(rail_dims, dim, where="--rail-dims")
    if ft_key is None:
        ft_key = next((k for k in FT_KEYS if k in feats), None)
    elif ft_key not in feats:
        raise ValueError(f"{info_file}: features lack the F/T key {ft_key!r} (found {sorted(feats)})")
    if ft_key is not None and int(np.prod(feats[ft_key]["shape"])) != FT_DIM:
        raise ValueError(f"{info_file}, key {ft_key!r}: shape {feats[ft_key]['shape']}, expected [6]")
    video_keys = [k for k, f in feats.items() if f.get("dtype") == "video"]
    image_keys = [k for k, f in feats.items() if f.get("dtype") == "image"]
    if cameras is not None:
        wanted = [IMAGE_PREFIX + c if not c.startswith(IMAGE_PREFIX) else c for c in cameras]
        missing = [k for k in wanted if k not in video_keys]
        if missing:
            raise ValueError(f"{info_file}: video features {missing} not found (have {video_keys})")
        video_keys = wanted
    elif image_keys and not video_keys:
        raise ValueError(
            f"{info_file}: cameras {image_keys} are stored as 'image' (PNG in parquet); only "
            f"'video' features are supported"
        )
    cam_names = [k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k for k in video_keys]
    sizes = {tuple(_video_hw(feats[k])) for k in video_keys}
    if image_size is None and len(sizes) > 1:
        raise ValueError(
            f"{info_file}: cameras have different sizes {sorted(sizes)}; pass --image-size H,W "
            f"(a dataset shares one image size)"
        )
    exported = info.get("jaxact_spec") if isinstance(info.get("jaxact_spec"), dict) else {}
    limits = exported.get("joint_limits")
    try:
        spec = RobotSpec(
            joint_names=tuple(_feature_names(feats[state_key], dim, "joint_")),
            rail_dims=rails,
            cameras=tuple(cam_names),
            fps=fps,
            has_ft=ft_key is not None,
            # A jaxact export carries the robot's joint limits; other datasets do not know them.
            joint_limits=limits if limits is not None and len(limits) == dim else None,
        )
    except (ValueError, TypeError) as e:
        raise ValueError(f"{info_file}: {e}") from None

    ep_dir = src / "meta" / "episodes"
    ep_files = sorted(ep_dir.glob("chunk-*/file-*.parquet"))
    data_files = sorted((src / "data").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise ValueError(f"{ep_dir}: no chunk-*/file-*.parquet (empty dataset, or not v3.0)")
    episodes_tbl = []
    for f in ep_files:
        rows = _read_parquet(f).to_pylist()
        for r in rows:
            lacking = [k for k in ("episode_index", "length") if r.get(k) is None]
            if lacking:
                raise ValueError(f"{f}: an episode row lacks {lacking} (expected the v3.0 "
                                 f"episodes table: episode_index, length, ...)")
            r["_file"] = f
        episodes_tbl += rows
    episodes_tbl.sort(key=lambda r: int(r["episode_index"]))
    if not episodes_tbl:
        raise ValueError(f"{ep_dir}: no episodes (empty dataset)")
    dup = [int(a["episode_index"]) for a, b in zip(episodes_tbl, episodes_tbl[1:])
           if int(a["episode_index"]) == int(b["episode_index"])]
    if dup:
        raise ValueError(f"{ep_dir}: episode {dup[0]} is listed twice (expected one row each)")
    if not data_files:
        raise ValueError(f"{src / 'data'}: no chunk-*/file-*.parquet (expected the frame tables)")
    cols = [state_key, action_key, "episode_index", "frame_index"] + ([ft_key] if ft_key else [])
    tabular = {k for k, f in feats.items() if f.get("dtype") != "video"}
    has_ts = "timestamp" in tabular
    tables = []
    for f in data_files:
        names = _parquet_names(f)
        missing = [c for c in cols + sorted(tabular - set(cols)) if c not in names]
        if missing:
            raise ValueError(f"{f}: missing columns {missing} (meta/info.json lists them as "
                             f"features; expected {sorted(tabular | set(cols))})")
        extra = [c for c in names if c not in tabular and c not in cols
                 and c not in DEFAULT_COLUMNS]
        if extra:
            raise ValueError(f"{f}: columns {extra} are not features in meta/info.json (the table "
                             f"and info.json disagree; expected only {sorted(tabular | set(cols))})")
        tables.append(_read_parquet(f, columns=cols + (["timestamp"] if has_ts else [])))
    widths = {state_key: dim, action_key: dim, ft_key: FT_DIM}
    arrays: dict[str, list] = {k: [] for k in cols + (["timestamp"] if has_ts else [])}
    file_of_row = []
    for fi, (f, t) in enumerate(zip(data_files, tables)):
        for k in arrays:
            w = widths.get(k) if k in (state_key, action_key, ft_key) else None
            arrays[k].append(_column_2d(t, k, str(f), w))
        file_of_row.append(np.full(t.num_rows, fi, np.int32))
    arrays = {k: np.concatenate(v) for k, v in arrays.items()}
    file_of_row = np.concatenate(file_of_row)
    ep_col = arrays.pop("episode_index")[:, 0].astype(np.int64)
    fr_col = arrays.pop("frame_index")[:, 0].astype(np.int64)
    order = np.lexsort((fr_col, ep_col))
    arrays = {k: v[order] for k, v in arrays.items()}
    ep_col, fr_col, file_of_row = ep_col[order], fr_col[order], file_of_row[order]
    bounds = {int(e): (int(a), int(b)) for e, a, b in _runs(ep_col)}
    unlisted = sorted(set(bounds) - {int(r["episode_index"]) for r in episodes_tbl})
    if unlisted:
        raise ValueError(f"{src / 'data'}: rows of episodes {unlisted[:5]} that {ep_dir} does not "
                         f"list (expected every episode in the episodes table)")

    def data_where(a: int, b: int) -> str:
        return ", ".join(str(data_files[i]) for i in np.unique(file_of_row[a:b]))

    names = {"state": state_key, "action": action_key, "ft": ft_key,
             **{f"images/{c}": k for k, c in zip(video_keys, cam_names)}}
    reader = _VideoReader(image_size)

    def episodes():
        for row in episodes_tbl:
            e = int(row["episode_index"])
            length = int(row["length"])
            if length < 1:
                raise ValueError(f"{row['_file']}: episode {e} has length {length} (empty "
                                 f"episode; expected at least 1 frame)")
            if e not in bounds:
                raise ValueError(f"{src / 'data'}: episode {e} (listed in {row['_file']}) has no "
                                 f"rows")
            a, b = bounds[e]
            where_data = data_where(a, b)
            if length != b - a:
                raise ValueError(
                    f"{where_data}: episode {e} has {b - a} rows but {row['_file']} says length "
                    f"{length}"
                )
            if not np.array_equal(fr_col[a:b], np.arange(b - a)):
                raise ValueError(f"{where_data}: episode {e}, column 'frame_index' is not "
                                 f"0..{b - a - 1}")
            if has_ts:
                _check_timestamps(arrays["timestamp"][a:b, 0], fps, f"{where_data}: episode {e}")
            ep = {"state": arrays[state_key][a:b].astype(np.float32),
                  "action": arrays[action_key][a:b].astype(np.float32)}
            if ft_key:
                ep["ft"] = arrays[ft_key][a:b].astype(np.float32)
            for k, col in ((state_key, "state"), (action_key, "action"), (ft_key, "ft")):
                if k and not np.isfinite(ep[col]).all():
                    t, j = np.argwhere(~np.isfinite(ep[col]))[0]
                    raise ValueError(
                        f"{where_data}: episode {e}, frame {t}, column {k!r}: non-finite value "
                        f"{ep[col][t, j]} at component {j} (expected finite numbers; NaN/inf "
                        f"usually means a dropped sensor reading)")
            if video_keys:
                ep["images"] = {}
                for key, cam in zip(video_keys, cam_names):
                    need = [f"videos/{key}/{c}" for c in
                            ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
                    lacking = [c for c in need if row.get(c) is None]
                    if lacking:
                        raise ValueError(
                            f"{row['_file']}: episode {e} lacks {lacking} (expected the v3.0 "
                            f"video index of every camera)"
                        )
                    from_ts = float(row[f"videos/{key}/from_timestamp"])
                    to_ts = float(row[f"videos/{key}/to_timestamp"])
                    span = (to_ts - from_ts) * fps
                    if not np.isfinite(span) or from_ts < 0 or abs(span - length) > 0.5:
                        raise ValueError(
                            f"{row['_file']}: episode {e}, camera {key!r}: the video segment "
                            f"{from_ts:.3f}..{to_ts:.3f} s holds {span:.1f} frames at {fps:g} fps "
                            f"but the episode has {length} rows (expected one frame per row)")
                    vpath = src / info.get("video_path", VIDEO_PATH).format(
                        video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                        file_index=int(row[f"videos/{key}/file_index"]))
                    reader.declared_hw = _video_hw(feats[key])
                    ep["images"][cam] = reader.frames(vpath, from_ts, to_ts, length, fps,
                                                      f"episode {e}, key {key!r}")
            meta = {"source_episode_index": e}
            if row.get("tasks") is not None:
                meta["tasks"] = list(row["tasks"])
            if row.get(JAXACT_META_COLUMN):
                try:
                    meta.update(json.loads(row[JAXACT_META_COLUMN]))
                except json.JSONDecodeError as err:
                    raise ValueError(f"{row['_file']}: episode {e}, column "
                                     f"{JAXACT_META_COLUMN!r}: not valid JSON ({err})") from None
            ep["meta"] = meta
            yield ep, e, f"{where_data}: episode {e}", names

    claim_destination(dst, overwrite)
    lerobot_info = {k: info.get(k) for k in ("codebase_version", "robot_type", "fps")}
    try:
        return write_import(dst, episodes(), spec, f"lerobot:{src}", "import-lerobot",
                            episodes_per_part, extra_meta={"lerobot_info": lerobot_info})
    finally:
        reader.close()


def _check_timestamps(ts: np.ndarray, fps: float, where: str, tolerance_s: float = 1e-4) -> None:
    """Timestamps start anywhere but step by 1/fps (LeRobot's own check_timestamps_sync rule,
    with its default tolerance): a reordered, duplicated or dropped frame shows here."""
    if not np.isfinite(ts).all():
        t = int(np.flatnonzero(~np.isfinite(ts))[0])
        raise ValueError(f"{where}, frame {t}, column 'timestamp': {ts[t]} (expected finite times)")
    steps = np.diff(ts.astype(np.float64))
    bad = np.flatnonzero(steps <= 0)  # out of order first: the more telling fault
    if not bad.size:
        bad = np.flatnonzero(np.abs(steps - 1.0 / fps) > tolerance_s)
    if bad.size:
        t = int(bad[0])
        what = "goes backwards" if steps[t] < 0 else ("repeats" if steps[t] == 0 else "jumps")
        raise ValueError(
            f"{where}, column 'timestamp' {what} at frame {t + 1} ({ts[t]:.4f} -> {ts[t + 1]:.4f} "
            f"s); expected strictly increasing steps of 1/fps = {1.0 / fps:.4f} s")


def _video_hw(feat: dict) -> tuple[int, int]:
    info = feat.get("info") or {}
    if "video.height" in info and "video.width" in info:
        return int(info["video.height"]), int(info["video.width"])
    shape, names = list(feat["shape"]), feat.get("names") or []
    if len(shape) != 3:
        raise ValueError(f"meta/info.json: a video feature has shape {shape}, expected "
                         f"[height, width, channels]")
    if names and names[0] in ("channel", "channels"):
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def _runs(x: np.ndarray):
    if len(x) == 0:
        return []
    cuts = np.flatnonzero(np.diff(x)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(x)]])
    return [(x[s], s, e) for s, e in zip(starts, ends)]


# ---------------------------------------------------------------------------------------------
# export


def _encode_video(path: Path, frames_iter, fps: float, hw, codec: str, crf: int) -> int:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=int(round(fps)) if float(fps).is_integer() else fps)
        stream.height, stream.width = hw
        stream.pix_fmt = "yuv420p"
        # Short GOPs keep per-episode seeks cheap, as lerobot's encoder does (g=2).
        stream.options = {"crf": str(crf), "g": "2"} if codec in ("libx264", "h264") else {"g": "2"}
        for img in frames_iter:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = n
            for pkt in stream.encode(frame):
                out.mux(pkt)
            n += 1
        for pkt in stream.encode():
            out.mux(pkt)
    return n


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    return {
        "mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(),
        "max": x.max(0).tolist(), "q01": np.quantile(x, 0.01, 0).tolist(),
        "q99": np.quantile(x, 0.99, 0).tolist(), "count": [int(len(x))],
    }


def _image_stats(ds, cam_keys, max_frames: int = 2000) -> dict:
    """LeRobot's per-camera stats: channel-wise over [0, 1] pixels, shaped (3, 1, 1)."""
    out = {}
    rows = np.linspace(0, ds.num_frames - 1, min(max_frames, ds.num_frames)).astype(np.int64)
    for key in cam_keys:
        cam = key[len(IMAGE_PREFIX):]
        px = ds.columns[f"images/{cam}"].take(rows).reshape(-1, 3).astype(np.float64) / 255.0
        out[key] = {k: np.asarray(v).reshape(3, 1, 1).tolist() for k, v in (
            ("mean", px.mean(0)), ("std", px.std(0)), ("min", px.min(0)), ("max", px.max(0)))}
        out[key]["count"] = [int(len(rows))]
    return out


def export_lerobot(
    src,
    dst,
    task: str = "",
    frames_per_file: int = 50_000,
    codec: str = "libx264",
    crf: int = 18,
    overwrite: bool = False,
) -> Path:
    """Export a native dataset to LeRobot v3.0 at `dst` (built in a temp dir, then renamed).

    Consecutive episodes share one data parquet and one mp4 per camera until a file holds
    `frames_per_file` frames. Videos are H.264 (yuv420p, crf `crf`): lossy, so images come back
    close but not bit-exact. Per-episode meta travels in the episodes table (column
    'jaxact/meta'), the spec in info.json ('jaxact_spec').
    """
    _pa()  # fail early if pyarrow is missing
    import pyarrow as pa
    import pyarrow.parquet as pq

    ds = F.open_dataset(src)
    dst = Path(dst)
    if frames_per_file < 1:
        raise ValueError(f"--frames-per-file: {frames_per_file}, expected a positive count")
    if not 0 <= crf <= 51:
        raise ValueError(f"--crf: {crf}, expected an H.264 quality in 0..51")
    claim_destination(dst, overwrite, "export")
    spec = ds.spec
    cam_keys = [IMAGE_PREFIX + c for c in spec.cameras] if ds.stores_images else []
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = F.tmp_sibling(dst, "export")
    try:
        # Group consecutive episodes into files.
        groups, cur, n = [], [], 0
        for e in range(ds.num_episodes):
            L = int(ds.episode_lengths[e])
            if cur and n + L > frames_per_file:
                groups.append(cur)
                cur, n = [], 0
            cur.append(e)
            n += L
        groups.append(cur)
        chunks_size = 1000
        ep_rows, index0 = [], 0
        lowdim = {STATE_KEY: [], ACTION_KEY: []}
        if spec.has_ft:
            lowdim[FT_KEYS[0]] = []
        for gi, group in enumerate(groups):
            ci, fi = divmod(gi, chunks_size)
            cols: dict[str, list] = {k: [] for k in lowdim}
            cols.update({"timestamp": [], "frame_index": [], "episode_index": [], "index": [],
                         "task_index": []})
            t0 = 0  # frame offset of each episode inside this group's videos
            for e in group:
                ep = ds.episode(e)
                L = len(ep["state"])
                cols[STATE_KEY].append(np.asarray(ep["state"]))
                cols[ACTION_KEY].append(np.asarray(ep["action"]))
                if spec.has_ft:
                    cols[FT_KEYS[0]].append(np.asarray(ep["ft"]))
                cols["timestamp"].append(np.arange(L, dtype=np.float32) / np.float32(ds.fps))
                cols["frame_index"].append(np.arange(L, dtype=np.int64))
                cols["episode_index"].append(np.full(L, e, np.int64))
                cols["index"].append(np.arange(index0, index0 + L, dtype=np.int64))
                cols["task_index"].append(np.zeros(L, np.int64))
                row = {
                    "episode_index": e, "tasks": [task], "length": L,
                    "data/chunk_index": ci, "data/file_index": fi,
                    "dataset_from_index": index0, "dataset_to_index": index0 + L,
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    JAXACT_META_COLUMN: json.dumps(ep["meta"]),
                }
                for key in cam_keys:
                    row.update({
                        f"videos/{key}/chunk_index": ci, f"videos/{key}/file_index": fi,
                        f"videos/{key}/from_timestamp": t0 / ds.fps,
                        f"videos/{key}/to_timestamp": (t0 + L) / ds.fps,
                    })
                ep_rows.append(row)
                index0 += L
                t0 += L
            for k in lowdim:
                lowdim[k].append(np.concatenate(cols[k]))
            arrays = {}
            for k, v in cols.items():
                a = np.concatenate(v)
                if a.ndim == 2:
                    arrays[k] = pa.FixedSizeListArray.from_arrays(
                        pa.array(a.astype(np.float32).reshape(-1)), a.shape[1])
                else:
                    arrays[k] = pa.array(a)
            f = tmp / DATA_PATH.format(chunk_index=ci, file_index=fi)
            f.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(arrays), f)
            for cam, key in zip(spec.cameras, cam_keys):
                frames = (img for e in group for img in ds.episode(e)["images"][cam])
                _encode_video(tmp / VIDEO_PATH.format(video_key=key, chunk_index=ci, file_index=fi),
                              frames, ds.fps, ds.image_shape, codec, crf)
        ep_table = pa.Table.from_pylist(ep_rows)
        f = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        f.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(ep_table, f)
        pq.write_table(pa.table({"task": [task], "task_index": pa.array([0], pa.int64())}),
                       tmp / "meta" / "tasks.parquet")
        features: dict[str, Any] = {
            STATE_KEY: {"dtype": "float32", "shape": [spec.state_dim], "names": list(spec.joint_names)},
            ACTION_KEY: {"dtype": "float32", "shape": [spec.action_dim], "names": list(spec.joint_names)},
        }
        if spec.has_ft:
            features[FT_KEYS[0]] = {"dtype": "float32", "shape": [FT_DIM],
                                    "names": ["fx", "fy", "fz", "tx", "ty", "tz"]}
        for key in cam_keys:
            h, w = ds.image_shape
            features[key] = {
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": codec,
                         "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                         "video.fps": ds.fps, "video.channels": 3, "has_audio": False},
            }
        for k, shape in (("timestamp", "float32"), ("frame_index", "int64"),
                         ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64")):
            features[k] = {"dtype": shape, "shape": [1], "names": None}
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": "jaxact",
            "total_episodes": ds.num_episodes, "total_frames": ds.num_frames, "total_tasks": 1,
            "chunks_size": chunks_size, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500, "fps": ds.fps,
            "splits": {"train": f"0:{ds.num_episodes}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if cam_keys else None,
            "features": features, "jaxact_spec": spec.to_dict(),
        }
        stats = {k: _stats(np.concatenate(v)) for k, v in lowdim.items()}
        stats.update(_image_stats(ds, cam_keys))
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        F.replace_dir(tmp, dst)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError):
            raise F.write_failed("export-lerobot", dst, err, "nothing was written") from err
        raise
    return dst
