"""ALOHA-style HDF5 import, with files written here by h5py in the ALOHA layout."""

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

import jaxact.datasets as jd
from jaxact.datasets.__main__ import main as cli
from jaxact.datasets.hdf5 import import_hdf5


def write_aloha(folder, lengths, cams=("cam_high", "cam_left_wrist"), hw=(12, 16), ft=False,
                sizes=None):
    rng = np.random.default_rng(1)
    folder.mkdir(parents=True, exist_ok=True)
    eps = []
    for i, T in enumerate(lengths):
        ep = {"qpos": rng.normal(size=(T, 14)).astype(np.float32),
              "action": rng.normal(size=(T, 14)).astype(np.float32),
              "ft": rng.normal(size=(T, 6)).astype(np.float32),
              "images": {c: rng.integers(0, 256, (T, *(sizes or {}).get(c, hw), 3), dtype=np.uint8)
                         for c in cams}}
        with h5py.File(folder / f"episode_{i}.hdf5", "w") as f:
            f.attrs["sim"] = True
            obs = f.create_group("observations")
            obs.create_dataset("qpos", data=ep["qpos"])
            obs.create_dataset("qvel", data=np.zeros_like(ep["qpos"]))
            if ft:
                obs.create_dataset("ft", data=ep["ft"])
            img = obs.create_group("images")
            for c in cams:
                img.create_dataset(c, data=ep["images"][c], chunks=(1, *ep["images"][c].shape[1:]))
            f.create_dataset("action", data=ep["action"])
        eps.append(ep)
    return eps


def test_import_aloha_folder(tmp_path):
    # episode_10 sorts after episode_9 (numeric, not lexicographic order).
    eps = write_aloha(tmp_path / "h5", [4, 6, 3, 5, 4, 4, 4, 4, 4, 4, 7], ft=True)
    ds = import_hdf5(tmp_path / "h5", tmp_path / "n", rail_dims=(0, 7), fps=50,
                     episodes_per_part=4)
    assert ds.num_episodes == 11 and len(ds.meta["parts"]) == 3  # imported in bounded parts
    assert ds.spec.rail_dims == (0, 7) and ds.spec.cameras == ("cam_high", "cam_left_wrist")
    assert ds.spec.has_ft and ds.fps == 50
    for i, want in enumerate(eps):
        got = ds.episode(i)
        np.testing.assert_array_equal(got["state"], want["qpos"])
        np.testing.assert_array_equal(got["action"], want["action"])
        np.testing.assert_array_equal(got["ft"], want["ft"])
        for c in want["images"]:
            np.testing.assert_array_equal(got["images"][c], want["images"][c])
        assert got["meta"]["source_file"] == f"episode_{i}.hdf5" and got["meta"]["sim"]
    jd.validate_dataset(tmp_path / "n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h5", "n"]


def test_import_hdf5_command_resizes_images(tmp_path):
    write_aloha(tmp_path / "h5", [3, 2], cams=("top",), sizes={"top": (12, 16)})
    yy, xx = np.mgrid[:12, :16]
    ramp = np.stack([10 * xx + 5 * yy, 8 * yy + 20, np.full_like(xx, 90)], -1).astype(np.uint8)
    with h5py.File(tmp_path / "h5" / "episode_0.hdf5", "a") as f:
        f["/observations/images/top"][...] = np.stack([ramp] * 3)
    assert cli(["import-hdf5", str(tmp_path / "h5"), str(tmp_path / "n"), "--rail-dims", "0,1",
                "--image-size", "6,8"]) == 0
    ds = jd.open_dataset(tmp_path / "n")
    assert ds.image_shape == (6, 8) and not ds.spec.has_ft
    got = ds.episode(0)["images"]["top"].astype(float)
    # A symmetric, normalised filter keeps a linear ramp linear: output pixel (i, j) covers input
    # pixels 2i..2i+1 x 2j..2j+1, so it takes the ramp's value at input (2i + 0.5, 2j + 0.5).
    i, j = np.mgrid[:6, :8]
    want = np.stack([10 * (2 * j + 0.5) + 5 * (2 * i + 0.5), 8 * (2 * i + 0.5) + 20,
                     np.full(i.shape, 90.0)], -1)
    interior = (slice(None), slice(1, -1), slice(1, -1))
    assert np.abs(got[interior] - want[1:-1, 1:-1]).max() <= 0.5 + 1e-6
    np.testing.assert_array_equal(got[..., 2], 90)


def test_hdf5_errors_name_file_and_key(tmp_path, capsys):
    write_aloha(tmp_path / "h5", [3, 4])
    assert cli(["import-hdf5", str(tmp_path / "h5"), str(tmp_path / "n"), "--rail-dims", "14"]) == 2
    assert "--rail-dims: [14] out of range for a 14-D state" in capsys.readouterr().err
    with h5py.File(tmp_path / "h5" / "episode_1.hdf5", "a") as f:
        del f["action"]
    with pytest.raises(ValueError, match=r"episode_1.hdf5: missing key '/action'"):
        import_hdf5(tmp_path / "h5", tmp_path / "n", rail_dims=(0,))
    with h5py.File(tmp_path / "h5" / "episode_1.hdf5", "a") as f:
        f.create_dataset("action", data=np.full((4, 14), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"episode_1.hdf5: episode 1, key '/action': non-finite "
                                         r"value nan at index \(0, 0\)"):
        import_hdf5(tmp_path / "h5", tmp_path / "n", rail_dims=(0,))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h5"]  # nothing written half-way
    with pytest.raises(ValueError, match=r"no episode_N.hdf5 files \(empty dataset\)"):
        (tmp_path / "empty").mkdir()
        import_hdf5(tmp_path / "empty", tmp_path / "n", rail_dims=(0,))


def test_hdf5_cameras_of_different_sizes_need_image_size(tmp_path):
    write_aloha(tmp_path / "h5", [3], sizes={"cam_high": (12, 16), "cam_left_wrist": (8, 8)})
    with pytest.raises(ValueError, match=r"key '/observations/images/cam_left_wrist': image size "
                                         r"8x8, expected "
                                         r"12x16 .*--image-size"):
        import_hdf5(tmp_path / "h5", tmp_path / "n", rail_dims=(0,))
    ds = import_hdf5(tmp_path / "h5", tmp_path / "n", rail_dims=(0,), image_size=(8, 8))
    assert ds.image_shape == (8, 8)
