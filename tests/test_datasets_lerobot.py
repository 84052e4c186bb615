"""LeRobot v3.0 import/export with the real libraries (pyarrow tables, PyAV H.264 videos).

A LeRobot dataset is built here by hand in the v3.0 layout (episodes sharing parquet files and
mp4s, list<float> columns as HF datasets writes them), imported, and compared with the source;
and native -> LeRobot -> native round-trips exactly on the tables and within a bound on the
(lossy) videos, frame-aligned.
"""

import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

import jaxact.datasets as jd
from jaxact.datasets import lerobot as L
from jaxact.datasets.__main__ import main as cli
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST

H, W = 16, 24


def smooth_frames(T, cam):
    """Frames a codec keeps well, each distinguishable from its neighbours (+6 grey per step)."""
    yy, xx = np.mgrid[:H, :W]
    base = np.stack([xx * 4 + 20 * cam, yy * 5 + 10, np.full_like(xx, 60 + 20 * cam)], -1)
    return np.stack([base + 6 * t for t in range(T)]).clip(0, 255).astype(np.uint8)


def encode_mp4(path, frames, fps):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.height, s.width, s.pix_fmt = H, W, "yuv420p"
        s.options = {"crf": "15"}
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def build_lerobot(root, lengths, fps=10, cams=("front", "wrist"), with_ft=True, short_video=False):
    """A LeRobot v3.0 dataset: episodes 0-1 in data file 0 / mp4 file 0, the rest in file 1."""
    rng = np.random.default_rng(0)
    D = 10
    groups = [list(range(min(2, len(lengths)))), list(range(2, len(lengths)))]
    eps, ep_rows, index = [], [], 0
    for fi, group in enumerate(g for g in groups if g):
        table = {k: [] for k in ("observation.state", "action", "observation.force_torque",
                                 "timestamp", "frame_index", "episode_index", "index", "task_index")}
        videos = {c: [] for c in cams}
        t0 = 0
        for e in group:
            T = lengths[e]
            ep = {"state": rng.normal(size=(T, D)).astype(np.float32),
                  "action": rng.normal(size=(T, D)).astype(np.float32),
                  "ft": rng.normal(size=(T, 6)).astype(np.float32),
                  "images": {c: smooth_frames(T, i) + np.uint8(e) for i, c in enumerate(cams)}}
            eps.append(ep)
            table["observation.state"] += ep["state"].tolist()
            table["action"] += ep["action"].tolist()
            table["observation.force_torque"] += ep["ft"].tolist()
            table["timestamp"] += (np.arange(T) / fps).tolist()
            table["frame_index"] += list(range(T))
            table["episode_index"] += [e] * T
            table["index"] += list(range(index, index + T))
            table["task_index"] += [0] * T
            row = {"episode_index": e, "tasks": ["recover the bottle"], "length": T,
                   "data/chunk_index": 0, "data/file_index": fi,
                   "dataset_from_index": index, "dataset_to_index": index + T}
            for c in cams:
                key = f"observation.images.{c}"
                row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": fi,
                        f"videos/{key}/from_timestamp": t0 / fps,
                        f"videos/{key}/to_timestamp": (t0 + T) / fps}
                videos[c].append(ep["images"][c])
            ep_rows.append(row)
            index += T
            t0 += T
        if not with_ft:
            del table["observation.force_torque"]
        schema = {k: pa.list_(pa.float32()) for k in ("observation.state", "action",
                                                       "observation.force_torque")}
        arrays = {k: pa.array(v, type=schema.get(k)) for k, v in table.items()}
        f = root / f"data/chunk-000/file-{fi:03d}.parquet"
        f.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(arrays), f)
        for c in cams:
            frames = np.concatenate(videos[c])
            if short_video and fi == len([g for g in groups if g]) - 1:
                frames = frames[:-3]
            encode_mp4(root / f"videos/observation.images.{c}/chunk-000/file-{fi:03d}.mp4",
                       frames, fps)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    features = {
        "observation.state": {"dtype": "float32", "shape": [10], "names": [f"m{i}" for i in range(10)]},
        "action": {"dtype": "float32", "shape": [10], "names": [f"m{i}" for i in range(10)]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }
    if with_ft:
        features["observation.force_torque"] = {"dtype": "float32", "shape": [6], "names": None}
    for c in cams:
        features[f"observation.images.{c}"] = {
            "dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": H, "video.width": W, "video.codec": "h264", "video.fps": fps}}
    info = {"codebase_version": "v3.0", "robot_type": "test", "fps": fps,
            "total_episodes": len(lengths), "total_frames": sum(lengths), "features": features,
            "data_path": L.DATA_PATH, "video_path": L.VIDEO_PATH, "chunks_size": 1000}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/stats.json").write_text("{}")
    return eps


def assert_frames_close(got, want, where):
    """Video is lossy: bounded error, and every frame is nearest to its own source frame."""
    err = np.abs(got.astype(int) - want.astype(int))
    # H.264 at crf 15-18 plus the RGB->YUV 4:2:0->RGB conversion: ~2 grey levels on average.
    assert err.mean() < 3.0 and np.percentile(err, 99) <= 12, (where, err.mean(), err.max())
    d = ((got[:, None].astype(float) - want[None].astype(float)) ** 2).mean((2, 3, 4))
    np.testing.assert_array_equal(d.argmin(1), np.arange(len(want)), err_msg=where)


def test_import_handmade_lerobot_v3(tmp_path):
    lengths = [5, 7, 4, 6]
    eps = build_lerobot(tmp_path / "lr", lengths)
    ds = L.import_lerobot(tmp_path / "lr", tmp_path / "n", rail_dims=(0, 1))
    assert ds.num_episodes == 4 and list(ds.episode_lengths) == lengths
    assert ds.spec.cameras == ("front", "wrist") and ds.spec.rail_dims == (0, 1)
    assert ds.spec.joint_names == tuple(f"m{i}" for i in range(10)) and ds.spec.has_ft
    assert ds.fps == 10 and ds.image_shape == (H, W)
    for e, want in enumerate(eps):
        got = ds.episode(e)
        for k in ("state", "action", "ft"):
            np.testing.assert_array_equal(got[k], want[k])
        for c in ("front", "wrist"):
            assert_frames_close(got["images"][c], want["images"][c], f"episode {e} {c}")
        assert got["meta"]["source_episode_index"] == e
        assert got["meta"]["tasks"] == ["recover the bottle"]
    jd.validate_dataset(tmp_path / "n")


def test_native_to_lerobot_to_native_round_trip(tmp_path):
    eps = make_episodes(5, length=(4, 9), seed=3)
    for e in eps:
        e["images"] = {c: smooth_frames(len(e["state"]), i) for i, c in enumerate(GHOST.cameras)}
    src = jd.write_dataset(tmp_path / "n", eps, GHOST, source="sims.collect")
    # Small files so that episodes share files and several files exist.
    assert cli(["export-lerobot", str(tmp_path / "n"), str(tmp_path / "lr"), "--task", "pick",
                "--frames-per-file", "15"]) == 0
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == src.num_frames
    assert len(list((tmp_path / "lr/data").glob("chunk-*/file-*.parquet"))) >= 2
    stats = json.loads((tmp_path / "lr/meta/stats.json").read_text())
    np.testing.assert_allclose(stats["observation.state"]["mean"],
                               np.concatenate([e["state"] for e in eps]).mean(0), rtol=1e-5)
    cam = stats["observation.images.wrist"]
    assert np.shape(cam["mean"]) == (3, 1, 1) and 0 <= np.min(cam["min"]) <= np.max(cam["max"]) <= 1
    assert cli(["import-lerobot", str(tmp_path / "lr"), str(tmp_path / "n2")]) == 0
    back = jd.open_dataset(tmp_path / "n2")
    assert back.spec == GHOST  # names from the features, rails from the jaxact export
    for e in range(src.num_episodes):
        a, b = src.episode(e), back.episode(e)
        for k in ("state", "action", "ft"):
            np.testing.assert_array_equal(a[k], b[k])
        assert {k: v for k, v in b["meta"].items() if k in a["meta"]} == a["meta"]
        for c in GHOST.cameras:
            assert_frames_close(b["images"][c], a["images"][c], f"episode {e} {c}")


def test_video_with_fewer_frames_than_the_table(tmp_path):
    build_lerobot(tmp_path / "lr", [5, 6, 4, 6], short_video=True)
    with pytest.raises(ValueError, match=r"file-001.mp4: episode 3, key 'observation.images.front':"
                                         r" the video has 3 frames between 0.400 s and 1.000 s but "
                                         r"the table has 6 rows"):
        L.import_lerobot(tmp_path / "lr", tmp_path / "n", rail_dims=(0, 1))
    assert not (tmp_path / "n").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["lr"]


def test_import_errors_name_the_file_and_key(tmp_path, capsys):
    build_lerobot(tmp_path / "lr", [3, 4], cams=("front",), with_ft=False)
    # Rail dims out of range, through the command line.
    assert cli(["import-lerobot", str(tmp_path / "lr"), str(tmp_path / "n"), "--rail-dims", "0,12"]) == 2
    assert "--rail-dims: [12] out of range for a 10-D state" in capsys.readouterr().err
    # A dataset not exported by jaxact must name its rails.
    with pytest.raises(ValueError, match=r"info.json: which state dims are rails"):
        L.import_lerobot(tmp_path / "lr", tmp_path / "n", rail_dims=None)
    with pytest.raises(ValueError, match=r"info.json: features lack 'observation.joints'"):
        L.import_lerobot(tmp_path / "lr", tmp_path / "n", rail_dims=[0],
                         state_key="observation.joints")
    ds = L.import_lerobot(tmp_path / "lr", tmp_path / "n", rail_dims=[0])
    assert not ds.spec.has_ft and ds.spec.cameras == ("front",)
    # Unknown codebase version and a missing feature.
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match=r"info.json: codebase_version 'v2.1', expected v3.x"):
        L.import_lerobot(tmp_path / "lr", tmp_path / "m", rail_dims=[0])
    del info["features"]["action"]
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"info.json: features lack 'action'"):
        L.import_lerobot(tmp_path / "lr", tmp_path / "m", rail_dims=[0])
    assert not (tmp_path / "m").exists()
