"""Bad input at every dataset surface: each case is refused with one error that names the file,
episode, key or flag and what was expected, and nothing is written half-way.

Surfaces: LeRobot v3 import, ALOHA HDF5 import, the native format (open / validate / append),
and the `python -m jaxact.datasets` command line. Import cases run through the command line
(in-process), so they also check that the user sees one line on stderr, exit status 2 and no
traceback. After every refusal the destination does not exist, nothing hidden is left beside it,
and the source (or the native dataset) is byte-for-byte unchanged.

Not detectable, by design of the formats: a bit flip inside an mp4's compressed pixels that
still decodes (LeRobot v3 records no checksums for videos) imports as slightly wrong pixels.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxact.datasets as jd
from jaxact.datasets import format as F
from jaxact.datasets.__main__ import main as cli
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST

from conftest import digest, refused_by  # noqa: E402


def refused_by_cli(capsys, argv, match):
    """`python -m jaxact.datasets` exits 2 with one stderr line matching `match`, no traceback."""
    return refused_by(capsys, cli, argv, match)


# =============================================================================== LeRobot v3
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")
h5py = pytest.importorskip("h5py")

from test_datasets_hdf5 import write_aloha  # noqa: E402  (the tests' own ALOHA writer)
from test_datasets_lerobot import build_lerobot  # noqa: E402  (the tests' own v3.0 writer)

LENGTHS = [5, 7, 4, 6]  # episodes 0-1 in data/video file 000, 2-3 in file 001
DATA0 = "data/chunk-000/file-000.parquet"
DATA1 = "data/chunk-000/file-001.parquet"
EPS = "meta/episodes/chunk-000/file-000.parquet"
INFO = "meta/info.json"
FRONT0 = "videos/observation.images.front/chunk-000/file-000.mp4"
FRONT1 = "videos/observation.images.front/chunk-000/file-001.mp4"


@pytest.fixture(scope="module")
def lerobot_template(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot_template") / "lr"
    build_lerobot(root, LENGTHS)
    return root


def _rows(file: Path) -> list[dict]:
    return pq.read_table(file).to_pylist()


def _write_rows(file: Path, rows: list[dict]) -> None:
    pq.write_table(pa.Table.from_pylist(rows), file)


def _edit_rows(file: Path, fn) -> None:
    rows = _rows(file)
    fn(rows)
    _write_rows(file, rows)


def _info(src: Path, **changes):
    info = json.loads((src / INFO).read_text())
    info.update(changes)
    (src / INFO).write_text(json.dumps(info))


def _cut(file: Path, size: int):
    file.write_bytes(file.read_bytes()[:size])


def _scramble_mdat(file: Path):
    """Random bytes over the whole compressed payload (mdat box) of an mp4: the container still
    opens, the decoder fails."""
    b = bytearray(file.read_bytes())
    at = b.find(b"mdat")
    size = int.from_bytes(b[at - 4 : at], "big")
    b[at + 4 : at - 4 + size] = np.random.default_rng(0).integers(0, 256, size - 8, np.uint8).tobytes()
    file.write_bytes(bytes(b))


def _set(rows, e, t, key, j, value):
    """rows of a data file: component j of column `key` at frame t of episode e."""
    r = next(r for r in rows if r["episode_index"] == e and r["frame_index"] == t)
    r[key] = list(r[key])
    r[key][j] = value


def _drop_column(name):
    return lambda rows: [r.pop(name) for r in rows]


def _add_column(name):
    return lambda rows: [r.__setitem__(name, [0.0, 1.0]) for r in rows]


def _swap_timestamps(rows):
    ep1 = [r for r in rows if r["episode_index"] == 1]
    ep1[2]["timestamp"], ep1[3]["timestamp"] = ep1[3]["timestamp"], ep1[2]["timestamp"]


def _ep_row(e, **changes):
    def fn(rows):
        rows[e].update(changes)
    return fn


LEROBOT_CASES = {
    # -- the two cases of the issue: a truncated mp4 names the file, episode and camera
    "mp4 cut to 300 bytes": (
        lambda s: _cut(s / FRONT0, 300),
        r"file-000\.mp4: episode 0, key 'observation\.images\.front': (not a readable video|"
        r"the file has no video stream)"),
    "mp4 cut to half": (
        lambda s: _cut(s / FRONT1, (s / FRONT1).stat().st_size // 2),
        r"file-001\.mp4: episode 2, key 'observation\.images\.front': (not a readable video|the "
        r"video cannot be decoded|the video has \d+ frames)"),
    "corrupt video bytes": (
        lambda s: _scramble_mdat(s / FRONT1),
        r"file-001\.mp4: episode 2, key 'observation\.images\.front': the video cannot be "
        r"decoded after 0 of the episode's 4 frames \(InvalidDataError"),
    "missing video file": (
        lambda s: (s / FRONT1).unlink(),
        r"file-001\.mp4: missing video file \(episode 2, key 'observation\.images\.front'\)"),
    "video shorter than its table": (
        lambda s: (shutil.rmtree(s), build_lerobot(s, LENGTHS, short_video=True)),
        r"file-001\.mp4: episode 3, key 'observation\.images\.front': the video has 3 frames "
        r"between 0\.400 s and 1\.000 s but the table has 6 rows"),
    "video segment longer than the episode": (
        lambda s: _edit_rows(s / EPS, _ep_row(1, **{
            "videos/observation.images.front/to_timestamp": 1.5})),
        r"file-000\.parquet: episode 1, camera 'observation\.images\.front': the video segment "
        r"0\.500\.\.1\.500 s holds 10\.0 frames at 10 fps but the episode has 7 rows"),
    "frames of another size than info.json says": (
        lambda s: _info(s, features={**json.loads((s / INFO).read_text())["features"], **{
            f"observation.images.{c}": {"dtype": "video", "shape": [32, 24, 3],
                                        "names": ["height", "width", "channels"]}
            for c in ("front", "wrist")}}),
        r"file-000\.mp4: episode 0, key 'observation\.images\.front': frames are 16x24 but "
        r"meta/info\.json declares 32x24"),
    "missing parquet column": (
        lambda s: _edit_rows(s / DATA1, _drop_column("action")),
        r"file-001\.parquet: missing columns \['action'\] \(meta/info\.json lists them"),
    "extra parquet column": (
        lambda s: _edit_rows(s / DATA0, _add_column("observation.velocity")),
        r"file-000\.parquet: columns \['observation\.velocity'\] are not features in "
        r"meta/info\.json"),
    "NaN in state": (
        lambda s: _edit_rows(s / DATA0, lambda r: _set(r, 1, 2, "observation.state", 4,
                                                       float("nan"))),
        r"file-000\.parquet: episode 1, frame 2, column 'observation\.state': non-finite value "
        r"nan at component 4"),
    "inf in action": (
        lambda s: _edit_rows(s / DATA1, lambda r: _set(r, 3, 0, "action", 9, float("inf"))),
        r"file-001\.parquet: episode 3, frame 0, column 'action': non-finite value inf at "
        r"component 9"),
    "wrong state dims": (
        lambda s: _edit_rows(s / DATA1, lambda rows: [r.__setitem__(
            "observation.state", r["observation.state"][:9]) for r in rows]),
        r"file-001\.parquet, column 'observation\.state': row 0 has 9 values, expected 10 as "
        r"meta/info\.json's shape says"),
    "wrong F/T dims in info.json": (
        lambda s: _info(s, features={**json.loads((s / INFO).read_text())["features"],
                                     "observation.force_torque": {"dtype": "float32",
                                                                  "shape": [3]}}),
        r"info\.json, key 'observation\.force_torque': shape \[3\], expected \[6\]"),
    "non-monotonic timestamps": (
        lambda s: _edit_rows(s / DATA0, _swap_timestamps),
        r"file-000\.parquet: episode 1, column 'timestamp' goes backwards at frame 3 "
        r"\(0\.3000 -> 0\.2000 s\); expected strictly increasing steps of 1/fps = 0\.1000 s"),
    "frame_index not 0..T-1": (
        lambda s: _edit_rows(s / DATA0, lambda rows: [r.__setitem__("frame_index", 9)
                                                      for r in rows if r["episode_index"] == 0
                                                      and r["frame_index"] == 4]),
        r"file-000\.parquet: episode 0, column 'frame_index' is not 0\.\.4"),
    "table length disagrees with meta/episodes": (
        lambda s: _edit_rows(s / EPS, _ep_row(2, length=5)),
        r"file-001\.parquet: episode 2 has 4 rows but .*file-000\.parquet says length 5"),
    "unknown codebase version": (
        lambda s: _info(s, codebase_version="v2.1"),
        r"info\.json: codebase_version 'v2\.1', expected v3\.x \(convert older datasets"),
    "fps not a positive number": (
        lambda s: _info(s, fps=0),
        r"info\.json: key 'fps' is 0, expected a positive number"),
    "empty episode": (
        lambda s: _edit_rows(s / EPS, _ep_row(0, length=0)),
        r"file-000\.parquet: episode 0 has length 0 \(empty episode; expected at least 1 frame\)"),
    "no episodes": (
        lambda s: pq.write_table(pq.read_table(s / EPS).slice(0, 0), s / EPS),
        r"meta/episodes: no episodes \(empty dataset\)"),
    "episode listed twice": (
        lambda s: _edit_rows(s / EPS, lambda rows: rows.append(dict(rows[1]))),
        r"meta/episodes: episode 1 is listed twice"),
    "rows of an unlisted episode": (
        lambda s: _edit_rows(s / EPS, lambda rows: rows.pop()),
        r"data: rows of episodes \[3\] that .*meta/episodes does not list"),
    "missing info.json": (
        lambda s: (s / INFO).unlink(),
        r"meta/info\.json: missing \(not a LeRobot dataset"),
    "info.json not JSON": (
        lambda s: (s / INFO).write_text('{"codebase_version": "v3.0", '),
        r"meta/info\.json: not valid JSON"),
    "missing episodes table": (
        lambda s: shutil.rmtree(s / "meta/episodes"),
        r"meta/episodes: no chunk-\*/file-\*\.parquet"),
    "missing data tables": (
        lambda s: shutil.rmtree(s / "data"),
        r"/data: no chunk-\*/file-\*\.parquet \(expected the frame tables\)"),
    "truncated parquet": (
        lambda s: _cut(s / DATA1, 200),
        r"file-001\.parquet: not a readable parquet file"),
}


@pytest.mark.parametrize("case", list(LEROBOT_CASES))
def test_lerobot_import_refuses(tmp_path, capsys, lerobot_template, case):
    breaks, match = LEROBOT_CASES[case]
    src = tmp_path / "lr"
    shutil.copytree(lerobot_template, src)
    breaks(src)
    before = digest(src)
    refused_by_cli(capsys, ["import-lerobot", str(src), str(tmp_path / "n"), "--rail-dims", "0,1"],
                   match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]  # no dataset, no temp dir
    assert digest(src) == before  # the source is only read


def test_lerobot_import_over_an_existing_dataset_keeps_it(tmp_path, capsys, lerobot_template):
    src = tmp_path / "lr"
    shutil.copytree(lerobot_template, src)
    jd.write_dataset(tmp_path / "n", make_episodes(2, length=4), GHOST)
    kept = digest(tmp_path / "n")
    refused_by_cli(capsys, ["import-lerobot", str(src), str(tmp_path / "n"), "--rail-dims", "0,1"],
                   r"import: .*/n already exists \(pass --overwrite\)")
    _cut(src / FRONT1, 300)  # with --overwrite, a failure half-way keeps the old dataset
    refused_by_cli(capsys, ["import-lerobot", str(src), str(tmp_path / "n"), "--rail-dims", "0,1",
                            "--overwrite"], r"file-001\.mp4: episode 2")
    assert digest(tmp_path / "n") == kept and sorted(p.name for p in tmp_path.iterdir()) == ["lr", "n"]
    jd.validate_dataset(tmp_path / "n")


# =============================================================================== ALOHA HDF5
H5_LENGTHS = [3, 4, 5]


@pytest.fixture(scope="module")
def hdf5_template(tmp_path_factory):
    root = tmp_path_factory.mktemp("hdf5_template") / "h5"
    write_aloha(root, H5_LENGTHS, ft=True)
    return root


def _h5(src: Path, i: int, fn):
    with h5py.File(src / f"episode_{i}.hdf5", "a") as f:
        fn(f)


def _replace(key, fn):
    def edit(f):
        data = fn(f[key][()])
        del f[key]
        f.create_dataset(key, data=data)
    return edit


HDF5_CASES = {
    "missing qpos": (
        lambda s: _h5(s, 1, lambda f: f.__delitem__("/observations/qpos")),
        r"episode_1\.hdf5: missing key '/observations/qpos' \(expected ALOHA layout"),
    "missing action": (
        lambda s: _h5(s, 2, lambda f: f.__delitem__("/action")),
        r"episode_2\.hdf5: missing key '/action'"),
    "missing camera in a later episode": (
        lambda s: _h5(s, 2, lambda f: f.__delitem__("/observations/images/cam_high")),
        r"episode_2\.hdf5: missing key '/observations/images/cam_high'"),
    "qpos of another width": (
        lambda s: _h5(s, 1, _replace("/observations/qpos", lambda a: a[:, :13])),
        r"episode_1\.hdf5: episode 1, key '/observations/qpos': shape \(4, 13\), expected "
        r"\(T, 14\)"),
    "first qpos not 2-D": (
        lambda s: _h5(s, 0, _replace("/observations/qpos", lambda a: a[:, 0])),
        r"episode_0\.hdf5, key '/observations/qpos': shape \(3,\), expected \(T, D\)"),
    "action shorter than qpos": (
        lambda s: _h5(s, 2, _replace("/action", lambda a: a[:4])),
        r"episode_2\.hdf5: episode 2, key '/action': shape \(4, 14\), expected \(5, 14\)"),
    "NaN in qpos": (
        lambda s: _h5(s, 1, _replace("/observations/qpos",
                                     lambda a: np.where(np.arange(a.size).reshape(a.shape) == 30,
                                                        np.nan, a).astype(a.dtype))),
        r"episode_1\.hdf5: episode 1, key '/observations/qpos': non-finite value nan at index "
        r"\(2, 2\)"),
    "inf in F/T": (
        lambda s: _h5(s, 2, _replace("/observations/ft", lambda a: np.full_like(a, np.inf))),
        r"episode_2\.hdf5: episode 2, key '/observations/ft': non-finite value inf"),
    "F/T of the wrong width": (
        lambda s: _h5(s, 0, _replace("/observations/ft", lambda a: a[:, :3])),
        r"episode_0\.hdf5: episode 0, key '/observations/ft': shape \(3, 3\), expected \(3, 6\)"),
    "float images": (
        lambda s: _h5(s, 1, _replace("/observations/images/cam_high",
                                     lambda a: a.astype(np.float32) / 255)),
        r"episode_1\.hdf5: episode 1, key '/observations/images/cam_high': dtype float32, "
        r"expected uint8 RGB"),
    "grey images": (
        lambda s: _h5(s, 1, _replace("/observations/images/cam_left_wrist", lambda a: a[..., 0])),
        r"episode_1\.hdf5: .*key '/observations/images/cam_left_wrist': (JPEG-compressed|shape "
        r"\(4, 12, 16\), expected \(T, H, W, 3\))"),
    "image sizes differ between episodes": (
        lambda s: _h5(s, 2, _replace("/observations/images/cam_high", lambda a: a[:, :8])),
        r"episode_2\.hdf5: episode 2, key '/observations/images/cam_high': image size 8x16, "
        r"expected 12x16"),
    "images with fewer frames than qpos": (
        lambda s: _h5(s, 2, _replace("/observations/images/cam_left_wrist", lambda a: a[:2])),
        r"episode_2\.hdf5: episode 2, key '/observations/images/cam_left_wrist': 2 frames but "
        r"'state' has 5"),
    "empty episode": (
        lambda s: _h5(s, 1, lambda f: [_replace(k, lambda a: a[:0])(f) for k in (
            "/observations/qpos", "/action", "/observations/ft", "/observations/images/cam_high",
            "/observations/images/cam_left_wrist")]),
        r"episode_1\.hdf5: episode 1, key '/observations/qpos': episode has 0 frames"),
    "JPEG-compressed frames": (
        lambda s: _h5(s, 0, lambda f: f.attrs.__setitem__("compress", True)),
        r"episode_0\.hdf5, key '/observations/images/cam_high': JPEG-compressed frames"),
    "a group where an array belongs": (
        lambda s: _h5(s, 1, lambda f: (f.__delitem__("/action"), f.create_group("action"))),
        r"episode_1\.hdf5, key '/action': a Group, expected an array"),
    "text where numbers belong": (
        lambda s: _h5(s, 2, _replace("/action", lambda a: np.array([["x"] * 14] * 5, "S1"))),
        r"episode_2\.hdf5: episode 2, key '/action': dtype \|S1 is not numeric"),
    "truncated file": (
        lambda s: _cut(s / "episode_2.hdf5", (s / "episode_2.hdf5").stat().st_size // 2),
        r"episode_2\.hdf5: not a readable HDF5 file \(.*truncated"),
    "not an HDF5 file": (
        lambda s: (s / "episode_1.hdf5").write_bytes(b"PK\x03\x04 a zip, not hdf5" * 20),
        r"episode_1\.hdf5: not a readable HDF5 file"),
    "no episode files": (
        lambda s: [p.unlink() for p in s.glob("*.hdf5")],
        r"h5: no episode_N\.hdf5 files \(empty dataset\)"),
}


@pytest.mark.parametrize("case", list(HDF5_CASES))
def test_hdf5_import_refuses(tmp_path, capsys, hdf5_template, case):
    breaks, match = HDF5_CASES[case]
    src = tmp_path / "h5"
    shutil.copytree(hdf5_template, src)
    breaks(src)
    before = digest(src)
    refused_by_cli(capsys, ["import-hdf5", str(src), str(tmp_path / "n"), "--rail-dims", "0,1"],
                   match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h5"]
    assert digest(src) == before


def test_hdf5_import_flags_refused(tmp_path, capsys, hdf5_template):
    n = str(tmp_path / "n")
    refused_by_cli(capsys, ["import-hdf5", str(hdf5_template), n, "--rail-dims", "0,14"],
                   r"--rail-dims: \[14\] out of range for a 14-D state")
    refused_by_cli(capsys, ["import-hdf5", str(hdf5_template), n, "--rail-dims", "1,1"],
                   r"--rail-dims: \(1, 1\) has duplicates")
    refused_by_cli(capsys, ["import-hdf5", str(hdf5_template), n, "--rail-dims", "0",
                            "--joint-names", "a,b"], r"--joint-names: 2 names for a 14-D qpos")
    refused_by_cli(capsys, ["import-hdf5", str(hdf5_template), n, "--rail-dims", "0",
                            "--cameras", "cam_low"],
                   r"episode_0\.hdf5: cameras \['cam_low'\] not under /observations/images")
    refused_by_cli(capsys, ["import-hdf5", str(tmp_path / "nowhere"), n, "--rail-dims", "0"],
                   r"nowhere: not a directory of episode_N\.hdf5 files")
    with pytest.raises(ValueError, match=r"--fps: 0, expected a positive rate"):
        from jaxact.datasets.hdf5 import import_hdf5

        import_hdf5(hdf5_template, n, rail_dims=(0,), fps=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# =========================================================================== native format


@pytest.fixture(scope="module")
def native_template(tmp_path_factory):
    """Two versions (an append), images and sim groups: every kind of file the format has."""
    root = tmp_path_factory.mktemp("native_template") / "d"
    eps = make_episodes(5, length=(3, 6), image_shape=(4, 4), seed=4)
    for i, e in enumerate(eps):
        e["sim"] = {"qpos": np.full((len(e["state"]), 3), i, np.float32)}
        e["sim_episode"] = {"layout": np.array([i, 2 * i], np.int32)}
    jd.write_dataset(root, eps[:3], GHOST)
    jd.append_episodes(root, eps[3:])
    return root


def _meta(d: Path, v="v000002"):
    return json.loads((d / v / "meta.json").read_text())


def _put_meta(d: Path, meta, v="v000002"):
    (d / v / "meta.json").write_text(json.dumps(meta))


def _edit_meta(fn, v="v000002"):
    def edit(d):
        m = _meta(d, v)
        fn(m)
        _put_meta(d, m, v)
    return edit


def _tamper(rel: str, offset: int = -1):
    def edit(d):
        b = bytearray((d / rel).read_bytes())
        b[offset] ^= 0x01
        (d / rel).write_bytes(bytes(b))
    return edit


P2 = "parts/p000002"
NATIVE_CASES = {
    "missing part": (lambda d: shutil.rmtree(d / P2),
                     r"p000002/state\.npy: missing array file \(meta\.json lists it; expected "
                     r"\d+ rows\)"),
    "missing array file": (lambda d: (d / "parts/p000001/images/wrist.npy").unlink(),
                           r"p000001/images/wrist\.npy: missing array file"),
    "missing sim_episode file": (lambda d: (d / P2 / "sim_episode/layout.npy").unlink(),
                                 r"p000002/sim_episode/layout\.npy: missing array file"),
    "CURRENT pointing nowhere": (lambda d: (d / "CURRENT").write_text("v000007\n"),
                                 r"v000007/meta\.json: missing \(version 'v000007' not found"),
    "CURRENT not a version name": (lambda d: (d / "CURRENT").write_text("../../etc\n"),
                                   r"CURRENT: holds '\.\./\.\./etc', expected the name of a "
                                   r"version directory"),
    "CURRENT missing": (lambda d: (d / "CURRENT").unlink(),
                        r"CURRENT: missing \(expected the name of the live version\)"),
    "tampered array (checksum)": (_tamper(f"{P2}/action.npy"),
                                  r"p000002/action\.npy: sha256 \w+\.\.\. does not match \w+\.\.\. "
                                  r"recorded in meta\.json"),
    "tampered index array": (_tamper("parts/p000001/episode_lengths.npy"),
                             r"p000001/episode_lengths\.npy: sha256 .* does not match"),
    "shape disagrees with meta.json": (
        _edit_meta(lambda m: m["arrays"]["sim/qpos"].__setitem__("shape", [4])),
        r"p000001/sim/qpos\.npy: shape \(\d+, 3\) dtype float32, expected \(\d+, 4\) float32 as "
        r"meta\.json says"),
    "dtype disagrees with meta.json": (
        _edit_meta(lambda m: m["arrays"]["ft"].__setitem__("dtype", "float64")),
        r"p000001/ft\.npy: shape \(\d+, 6\) dtype float32, expected \(\d+, 6\) float64"),
    "truncated .npy (data)": (lambda d: _cut(d / P2 / "state.npy",
                                             (d / P2 / "state.npy").stat().st_size - 8),
                              r"p000002/state\.npy: unreadable \.npy"),
    "truncated .npy (header)": (lambda d: _cut(d / P2 / "images/head_left.npy", 20),
                                r"p000002/images/head_left\.npy: unreadable \.npy"),
    "meta.json not JSON": (lambda d: (d / "v000002/meta.json").write_text('{"format": "jaxact'),
                           r"v000002/meta\.json: not valid JSON"),
    "meta.json not an object": (lambda d: (d / "v000002/meta.json").write_text("[1, 2]"),
                                r"v000002/meta\.json: holds a JSON list, expected an object"),
    "unknown format version": (_edit_meta(lambda m: m.__setitem__("format_version", 3)),
                               r"meta\.json: unknown format version 3 \(this jaxact reads "
                               r"versions \[1, 2\]; upgrade jaxact\)"),
    "another format": (_edit_meta(lambda m: m.__setitem__("format", "lerobot")),
                       r"meta\.json: key 'format' is 'lerobot', expected 'jaxact-dataset'"),
    "missing meta key": (_edit_meta(lambda m: m.pop("arrays")),
                         r"meta\.json: missing keys \['arrays'\]"),
    "episode outside its part": (
        _edit_meta(lambda m: m["episodes"][4].__setitem__("start", 40)),
        r"meta\.json, key 'episodes\[4\]': rows 40\.\.\d+ of part 'p000002', which has \d+ frames"),
    "part frame count disagrees with its episodes": (
        _edit_meta(lambda m: m["parts"][0].__setitem__("num_frames", 99)),
        r"meta\.json, key 'parts': part 'p000001' says 3 episodes / 99 frames but 'episodes' "
        r"lists 3 / \d+"),
    "bad spec": (_edit_meta(lambda m: m["spec"].__setitem__("rail_dims", [0, 12])),
                 r"meta\.json, key 'spec': .*12"),
    "cameras disagree with the spec": (
        _edit_meta(lambda m: m["cameras"].pop()),
        r"meta\.json, key 'cameras': .*expected one \{name, height, width, stored\} per spec "
        r"camera"),
    "part name escaping the dataset": (
        _edit_meta(lambda m: m["parts"][1].__setitem__("name", "../p000002")),
        r"meta\.json, key 'parts\[1\]': name '\.\./p000002' is not a part directory name"),
    "a sha256 record missing": (
        _edit_meta(lambda m: m["parts"][1]["sha256"].pop("ft")),
        r"meta\.json: part 'p000002' records no checksum for \['ft'\]"),
}


def _validate(d):
    jd.validate_dataset(d)


def _append(d):
    jd.append_episodes(d, make_episodes(1, length=4, image_shape=(4, 4), seed=9))


@pytest.mark.parametrize("case", list(NATIVE_CASES))
def test_native_format_refuses(tmp_path, capsys, native_template, case):
    breaks, match = NATIVE_CASES[case]
    d = tmp_path / "d"
    shutil.copytree(native_template, d)
    breaks(d)
    before = digest(d)
    refused_by_cli(capsys, ["validate", str(d)], match)
    # An append to a broken dataset is refused before anything is written.
    with pytest.raises(ValueError):
        _append(d)
    assert digest(d) == before and sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_native_template_is_valid(native_template):
    """The cases above start from a dataset that validates: each refusal is the break's doing."""
    ds = jd.validate_dataset(native_template)
    assert ds.version == 2 and ds.num_episodes == 5 and len(ds.meta["parts"]) == 2


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_changed_byte_of_any_part_file_is_detected(native_template, data):
    """Flip any bits of any byte of any file of any part (header, data, index arrays): the
    dataset no longer validates, and the error names that file."""
    files = sorted(p for p in native_template.rglob("*.npy"))
    file = data.draw(st.sampled_from(files), label="file")
    raw = file.read_bytes()
    at = data.draw(st.integers(0, len(raw) - 1), label="offset")
    flip = data.draw(st.integers(1, 255), label="xor")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "d"
        shutil.copytree(native_template, d)
        target = d / file.relative_to(native_template)
        b = bytearray(raw)
        b[at] ^= flip
        target.write_bytes(bytes(b))
        with pytest.raises(ValueError) as err:
            jd.validate_dataset(d)
        assert str(target) in str(err.value), str(err.value)


@settings(max_examples=40, deadline=None)
@given(episode=st.integers(0, 3), frame=st.integers(0, 5), key=st.sampled_from(["state", "action", "ft"]),
       comp=st.integers(0, 5), value=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_any_non_finite_value_is_refused_before_writing(episode, frame, key, comp, value):
    eps = make_episodes(4, length=6, seed=1)
    eps[episode][key][frame, comp] = value
    with tempfile.TemporaryDirectory() as tmp:
        with pytest.raises(ValueError, match=rf"episode {episode}, key '{key}': non-finite value "
                                             rf"{value} at index \({frame}, {comp}\)"):
            jd.write_dataset(Path(tmp) / "d", eps, GHOST)
        assert list(Path(tmp).iterdir()) == []


# ================================================================================ the CLI

CLI_CASES = {
    "no command": ([], r"the following arguments are required: cmd"),
    "unknown command": (["import-rosbag", "a", "b"], r"invalid choice: 'import-rosbag'"),
    "unknown flag": (["validate", "{d}", "--deep"], r"unrecognized arguments: --deep"),
    "missing path argument": (["validate"], r"validate: error: the following arguments are "
                                            r"required: dir"),
    "missing required flag": (["import-hdf5", "a", "b"], r"required: --rail-dims"),
    "rail dims not integers": (["import-hdf5", "a", "b", "--rail-dims", "x,z"],
                               r"argument --rail-dims: expected comma-separated integers, got "
                               r"'x,z'"),
    "negative rail dim": (["import-lerobot", "{lr}", "{tmp}/n", "--rail-dims", "-1"],
                          r"--rail-dims: \[-1\] out of range for a 10-D state"),
    "negative image size": (["import-lerobot", "a", "b", "--image-size=-4,4"],
                            r"argument --image-size: expected H,W \(two positive integers\)"),
    "image size of one number": (["import-hdf5", "a", "b", "--rail-dims", "0", "--image-size",
                                  "64"], r"argument --image-size: expected H,W"),
    "negative fps": (["import-hdf5", "a", "b", "--rail-dims", "0", "--fps", "-50"],
                     r"argument --fps: expected a positive number, got '-50'"),
    "fps not a number": (["import-hdf5", "a", "b", "--rail-dims", "0", "--fps", "fast"],
                         r"argument --fps: expected a positive number, got 'fast'"),
    "negative frames per file": (["export-lerobot", "{d}", "{tmp}/x", "--frames-per-file", "-5"],
                                 r"argument --frames-per-file: expected a positive integer"),
    "crf out of range": (["export-lerobot", "{d}", "{tmp}/x", "--crf", "80"],
                         r"argument --crf: expected an H\.264 quality 0\.\.51, got '80'"),
    "missing dataset": (["validate", "{tmp}/nope"], r"nope: not a dataset directory"),
    "info on a folder that is no dataset": (["info", "{tmp}"], r"CURRENT: missing"),
    "export of a missing dataset": (["export-lerobot", "{tmp}/nope", "{tmp}/x"],
                                    r"nope: not a dataset directory"),
    "export over an existing path": (["export-lerobot", "{d}", "{lr}"],
                                     r"export: .*lr already exists \(pass --overwrite\)"),
    "import of a missing source": (["import-lerobot", "{tmp}/nope", "{tmp}/x", "--rail-dims", "0"],
                                   r"nope: not a directory \(expected a LeRobot v3\.0 dataset\)"),
    "unknown camera": (["import-lerobot", "{lr}", "{tmp}/x", "--rail-dims", "0", "--cameras",
                        "top"], r"video features \['observation\.images\.top'\] not found"),
    "unknown state key": (["import-lerobot", "{lr}", "{tmp}/x", "--rail-dims", "0",
                           "--state-key", "observation.joints"],
                          r"features lack 'observation\.joints'"),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_refuses(tmp_path, capsys, native_template, lerobot_template, case):
    argv, match = CLI_CASES[case]
    (tmp_path / "lr").symlink_to(lerobot_template)
    argv = [a.format(d=native_template, lr=tmp_path / "lr", tmp=tmp_path) for a in argv]
    before = digest(native_template), digest(lerobot_template)
    refused_by_cli(capsys, argv, match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]
    assert (digest(native_template), digest(lerobot_template)) == before


def test_cli_usage_error_is_one_line_in_a_subprocess(tmp_path):
    """The real entry point: one line on stderr, exit 2, no traceback."""
    r = subprocess.run([sys.executable, "-m", "jaxact.datasets", "export-lerobot", "a", "b",
                        "--crf", "-1"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [
        "python -m jaxact.datasets export-lerobot: error: argument --crf: expected an H.264 "
        "quality 0..51, got '-1' (see --help)"]
