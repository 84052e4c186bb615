"""Validation: each kind of bad input gets a ValueError naming where, which key and what was
expected, and nothing is written half-way."""

import json
import warnings

import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact.datasets import validate as V
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST


def _eps(n=2, T=6, img=(4, 4)):
    return make_episodes(n, length=T, image_shape=img, seed=7)


def _write_fails(tmp_path, eps, match):
    with pytest.raises(ValueError, match=match):
        jd.write_dataset(tmp_path / "d", eps, GHOST)
    assert list(tmp_path.iterdir()) == []  # nothing written half-way


def test_missing_key(tmp_path):
    eps = _eps()
    del eps[1]["action"]
    _write_fails(tmp_path, eps, r"episode 1: missing keys \['action'\] \(a 10-D robot with "
                                r"has_ft=True needs \['state', 'action', 'ft'\]\)")


def test_unknown_key(tmp_path):
    eps = _eps()
    eps[0]["qpos"] = eps[0]["state"]
    _write_fails(tmp_path, eps, r"episode 0: unknown keys \['qpos'\]")


def test_wrong_dims(tmp_path):
    eps = _eps()
    eps[0]["state"] = eps[0]["state"][:, :9]
    _write_fails(tmp_path, eps, r"episode 0, key 'state': shape \(6, 9\), expected \(T, 10\)")


def test_wrong_ft_dims(tmp_path):
    eps = _eps()
    eps[1]["ft"] = eps[1]["ft"][:, :3]
    _write_fails(tmp_path, eps, r"episode 1, key 'ft': shape \(6, 3\), expected \(6, 6\)")


def test_wrong_image_dtype(tmp_path):
    eps = _eps()
    eps[0]["images"]["wrist"] = eps[0]["images"]["wrist"].astype(np.float32)
    _write_fails(tmp_path, eps, r"episode 0, key 'images/wrist': dtype float32, expected uint8")


def test_wrong_image_layout(tmp_path):
    eps = _eps()
    eps[0]["images"]["wrist"] = eps[0]["images"]["wrist"][..., 0]
    _write_fails(tmp_path, eps, r"key 'images/wrist': shape \(6, 4, 4\), expected \(T, H, W, 3\)")


def test_wrong_cameras(tmp_path):
    eps = _eps()
    del eps[1]["images"]["wrist"]
    _write_fails(tmp_path, eps, r"episode 1, key 'images': cameras \['head_left', 'head_right'\], "
                                r"expected exactly the spec's cameras")


def test_non_numeric_dtype(tmp_path):
    eps = _eps()
    eps[0]["action"] = eps[0]["action"].astype(str)
    _write_fails(tmp_path, eps, r"episode 0, key 'action': dtype <U\d+ is not numeric")


@pytest.mark.parametrize("key,value", [("state", np.nan), ("action", np.inf), ("ft", -np.inf)])
def test_non_finite_values(tmp_path, key, value):
    eps = _eps()
    eps[1][key][2, 3] = value
    _write_fails(tmp_path, eps, rf"episode 1, key '{key}': non-finite value {value} at index \(2, 3\)")


def test_non_finite_value_on_disk_found_by_validate_dataset(tmp_path):
    jd.write_dataset(tmp_path / "d", _eps(3), GHOST)
    f = tmp_path / "d" / "parts" / "p000001" / "action.npy"
    a = np.load(f, mmap_mode="r+")
    a[13, 4] = np.nan  # episode 2 (rows 12..17), frame 1
    a.flush()
    del a
    with pytest.raises(ValueError, match=r"action.npy: sha256 .* does not match .* recorded in "
                                         r"meta.json"):
        jd.validate_dataset(tmp_path / "d")
    # A dataset written before checksums existed is still value-checked.
    f = tmp_path / "d" / "v000001" / "meta.json"
    meta = json.loads(f.read_text())
    del meta["parts"][0]["sha256"]
    f.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"action.npy: episode 2, key 'action': non-finite value "
                                         r"at frame 1"):
        jd.validate_dataset(tmp_path / "d")


def test_episode_with_no_frames(tmp_path):
    eps = _eps()
    eps[1] = {k: (v[:0] if k in ("state", "action", "ft") else v) for k, v in eps[1].items()}
    eps[1]["images"] = {c: im[:0] for c, im in eps[1]["images"].items()}
    _write_fails(tmp_path, eps, r"episode 1, key 'state': episode has 0 frames \(expected at least 1")


def test_episode_shorter_than_chunk_is_padded_with_a_warning(tmp_path):
    ds = jd.write_dataset(tmp_path / "d", _eps(2, T=6), GHOST)
    with pytest.warns(UserWarning, match=r"2 episode\(s\) shorter than the action chunk \(10 steps\)"
                                         r", e.g. episode 0 with 6 frames; their chunks are padded"):
        pipe = jd.BatchPipeline(ds, chunk=10, batch_size=2)
    assert not np.asarray(pipe.batch(0)["action_mask"])[:, 6:].any()


@pytest.mark.parametrize("key", ["action", "ft", "images", "sim"])
def test_mismatched_lengths(tmp_path, key):
    eps = _eps()
    if key == "images":
        eps[1]["images"]["head_right"] = eps[1]["images"]["head_right"][:5]
        match = r"episode 1, key 'images/head_right': 5 frames but 'state' has 6"
    elif key == "sim":
        for e in eps:
            e["sim"] = {"qpos": np.zeros((6, 3), np.float32)}
        eps[1]["sim"]["qpos"] = eps[1]["sim"]["qpos"][:4]
        match = r"episode 1, key 'sim/qpos': shape \(4, 3\), expected \(6, \.\.\.\)"
    else:
        eps[1][key] = eps[1][key][:5]
        match = rf"episode 1, key '{key}': shape \(5, \d+\), expected \(6, \d+\)"
    _write_fails(tmp_path, eps, match)


def test_image_sizes_must_agree(tmp_path):
    eps = _eps()
    eps[1]["images"] = {c: np.zeros((6, 5, 4, 3), np.uint8) for c in GHOST.cameras}
    _write_fails(tmp_path, eps, r"episode 1, key 'images/head_left': image size 5x4, expected 4x4")


def test_unknown_format_version(tmp_path):
    jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    f = tmp_path / "d" / "v000001" / "meta.json"
    meta = json.loads(f.read_text())
    meta["format_version"] = 99
    f.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"v000001/meta.json: unknown format version 99 \(this "
                                         r"jaxact reads versions \[1, 2\]"):
        jd.open_dataset(tmp_path / "d")


def test_missing_meta_key_and_missing_array_file(tmp_path):
    jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    f = tmp_path / "d" / "v000001" / "meta.json"
    meta = json.loads(f.read_text())
    f.write_text(json.dumps({k: v for k, v in meta.items() if k != "parts"}))
    with pytest.raises(ValueError, match=r"meta.json: missing keys \['parts'\]"):
        jd.open_dataset(tmp_path / "d")
    f.write_text(json.dumps(meta))
    (tmp_path / "d" / "parts" / "p000001" / "ft.npy").unlink()
    with pytest.raises(ValueError, match=r"p000001/ft.npy: missing array file \(meta.json lists "
                                         r"it; expected 12 rows\)"):
        jd.open_dataset(tmp_path / "d")


def test_array_file_with_wrong_shape(tmp_path):
    jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    np.save(tmp_path / "d" / "parts" / "p000001" / "state.npy", np.zeros((11, 10), np.float32))
    with pytest.raises(ValueError, match=r"state.npy: shape \(11, 10\) dtype float32, expected "
                                         r"\(12, 10\) float32 as meta.json says"):
        jd.open_dataset(tmp_path / "d")


def test_empty_dataset(tmp_path):
    _write_fails(tmp_path, [], r"write_dataset: empty dataset \(expected at least one episode\)")
    ds = jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    with pytest.raises(ValueError, match=r"append_episodes: no episodes given"):
        jd.append_episodes(tmp_path / "d", [])
    f = tmp_path / "d" / "v000001" / "meta.json"
    meta = json.loads(f.read_text())
    meta["episodes"] = []
    f.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta.json: empty dataset \(key 'episodes' lists no"):
        jd.open_dataset(tmp_path / "d")
    with pytest.raises(ValueError, match=r"empty episode list"):
        jd.BatchPipeline(ds, episodes=[], chunk=2, batch_size=2)



def test_not_a_dataset(tmp_path):
    with pytest.raises(ValueError, match=r"nothere: not a dataset directory"):
        jd.open_dataset(tmp_path / "nothere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty/CURRENT: missing"):
        jd.open_dataset(tmp_path / "empty")


def test_image_size_the_model_was_not_built_for(tmp_path):
    ds = jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    with pytest.raises(ValueError, match=r"images are 4x4 but the model was built for 224x224 "
                                         r"\(re-import with --image-size 224,224"):
        jd.BatchPipeline(ds, chunk=2, batch_size=2, image_size=(224, 224))
    nodata = jd.write_dataset(tmp_path / "e", _eps(img=None), GHOST)
    with pytest.raises(ValueError, match=r"built for 64x64 images but the dataset stores none"):
        jd.BatchPipeline(nodata, chunk=2, batch_size=2, image_size=(64, 64))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        jd.BatchPipeline(ds, chunk=2, batch_size=2, image_size=(4, 4))  # the right size is fine


def test_rail_dims_out_of_range():
    with pytest.raises(ValueError, match=r"--rail-dims: \[10\] out of range for a 10-D state"):
        V.check_rail_dims([0, 10], 10, where="--rail-dims")
    with pytest.raises(ValueError, match=r"duplicates"):
        V.check_rail_dims([1, 1], 10)
    assert V.check_rail_dims(["0", "1"], 10) == (0, 1)


def test_stats_with_wrong_dims_are_refused(tmp_path):
    ds = jd.write_dataset(tmp_path / "d", _eps(), GHOST)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pipe = jd.BatchPipeline(ds, chunk=2, batch_size=2)
    bad = dict(pipe.stats)
    bad["state"] = bad["ft"]
    with pytest.raises(ValueError, match=r"stats\['state'\] is 6-D, expected 10"):
        jd.BatchPipeline(ds, chunk=2, batch_size=2, stats=bad)
