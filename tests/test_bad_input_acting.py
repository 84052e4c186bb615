"""Bad input at every acting surface: each case is refused with one error that names the file,
key or flag and what was expected, and nothing is written or lost.

Surfaces: checkpoints (`jaxact.policy.load`), exports (`NumpyPolicy.load` and its first act),
the command lines `python -m jaxact.train`, `jaxact.evaluate`, `jaxact.export` and
`jaxact.feedback` (in-process `main(argv)`: exit 2, one stderr line, no traceback) and policy
observations (the JAX and the numpy policy: both check with `transforms.check_observation`).
After every refusal the files involved are byte-for-byte unchanged (sha256 of every file of the
run, the dataset, the export) and no output appears (no run, evaluation, feedback or export
directory or file, no hidden temporary beside it); a refused observation leaves the policy's
episode as it was.

Everything runs on one tiny checkpoint (tests/conftest.py's `tiny_checkpoint`: 2 training
steps) and one npz export of it, made once. A CLI case that got past its checks would start
simulating: `sims.make` is replaced by a guard that fails the test at once instead of compiling
an MJX rollout for minutes (the guard is no stand-in for the simulator: no case may reach it).
"""

from __future__ import annotations

import json
import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact import export as ex, numpy_policy as npp, policy as policy_lib
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST

from conftest import TINY_TRAIN, digest, refused_by  # noqa: E402  (the tiny run's flags)


# ------------------------------------------------------------------------------------ helpers

def meta_file(run: Path) -> Path:
    """The JSON item Orbax wrote for the run's (only) step: checkpoints/<step>/meta/metadata."""
    (step,) = [p for p in (run / "checkpoints").iterdir() if p.name.isdigit()]
    return step / "meta" / "metadata"


def edit_meta(run: Path, change) -> None:
    path = meta_file(run)
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


@pytest.fixture
def no_simulation(monkeypatch):
    import sims

    def guard(*args, **kwargs):
        raise AssertionError("a refused case got past the checks and started the simulator")

    monkeypatch.setattr(sims, "make", guard)


@pytest.fixture(scope="module")
def run(tiny_checkpoint):
    return tiny_checkpoint("eps")


@pytest.fixture(scope="module")
def run_copy(run, tmp_path_factory):
    """A private copy of the run (cases whose default output lies inside the run directory)."""
    dst = tmp_path_factory.mktemp("acting_run") / "run"
    shutil.copytree(run, dst)
    return dst


@pytest.fixture(scope="module")
def old_statefree_run(run, tmp_path_factory):
    """The run as a schema-2 statefree checkpoint would be (its F/T meaning changed since)."""
    dst = tmp_path_factory.mktemp("old_statefree") / "run"
    shutil.copytree(run, dst)
    edit_meta(dst, _old_statefree_meta)
    return dst


@pytest.fixture(scope="module")
def export_npz(run, tmp_path_factory):
    path = tmp_path_factory.mktemp("acting_export") / "policy.npz"
    ex.export(run, path)
    return path


def first_obs(train_dataset):
    e = jd.open_dataset(train_dataset).episode(0)
    return {"state": e["state"][0], "ft": e["ft"][0],
            "images": {c: e["images"][c][0] for c in GHOST.cameras}}


# -------------------------------------------------------------------------------- checkpoints

def _truncate_largest_state_file(run):
    files = sorted((p for p in (run / "checkpoints").rglob("state/**/*") if p.is_file()),
                   key=lambda p: p.stat().st_size)
    data = files[-1].read_bytes()
    files[-1].write_bytes(data[: len(data) // 2])


def _flip_byte_of_largest_state_file(run):
    files = sorted((p for p in (run / "checkpoints").rglob("state/**/*") if p.is_file()),
                   key=lambda p: p.stat().st_size)
    data = bytearray(files[-1].read_bytes())
    data[len(data) // 2] ^= 0x40
    files[-1].write_bytes(bytes(data))


def _empty_checkpoints(run):
    shutil.rmtree(run / "checkpoints")
    (run / "checkpoints").mkdir()


def _meta(change):
    """A breaker that edits the metadata JSON of the run's step."""
    def breaks(run):
        edit_meta(run, change)
    return breaks


def _old_statefree_meta(meta):
    meta["schema_version"] = 2
    meta["data"]["encoding"] = meta["config"]["encoding"] = "statefree"


def _stats_nan(meta):
    stats = json.loads(meta["data"]["stats"])
    stats["state"]["mean"][3] = float("nan")
    meta["data"]["stats"] = json.dumps(stats)


def _set(path, value):
    def change(meta):
        *keys, last = path
        d = meta
        for k in keys:
            d = d[k]
        d[last] = value
    return _meta(change)


def _drop(path):
    def change(meta):
        *keys, last = path
        d = meta
        for k in keys:
            d = d[k]
        del d[last]
    return _meta(change)


# (id, how the run copy is broken (a function of its directory, or None), what is loaded, the
# load's arguments, what the error must say)
CHECKPOINT_CASES = [
    ("no such directory", None, "missing", {}, r"nope: no such run or checkpoint directory"),
    ("a directory that is no run", None, "plain dir", {},
     r"plain: not a jaxact run \(no checkpoints/ directory"),
    ("no steps in checkpoints/", _empty_checkpoints, "run", {},
     r"run/checkpoints: no intact checkpoint \(it holds no steps\)"),
    ("state file truncated (newest step)", _truncate_largest_state_file, "run", {},
     r"run/checkpoints: no intact checkpoint \(step 2 is truncated or corrupt \("),
    ("a flipped byte in the state", _flip_byte_of_largest_state_file, "run", {},
     r"run/checkpoints: no intact checkpoint \(step 2 is truncated or corrupt \("),
    ("truncated step asked for by number", _truncate_largest_state_file, "run", {"step": 2},
     r"run/checkpoints/2: truncated or corrupt checkpoint \("),
    ("a step that does not exist", None, "run", {"step": 7},
     r"run/checkpoints: no step 7 \(have \[2\]\)"),
    ("a step directory and another step", None, "step dir", {"step": 3},
     r"checkpoints/2 is step 2, but step=3 was asked for"),
    ("schema newer than this jaxact", _set(["schema_version"], 99), "run", {},
     r"run: checkpoint metadata schema 99, this jaxact reads schemas \[2, 3\] \(newer"),
    ("unversioned schema (1)", _drop(["schema_version"]), "run", {},
     r"run: checkpoint metadata schema 1, .*written before the schema was versioned"),
    ("schema_version not an integer", _set(["schema_version"], "3"), "run", {},
     r"run: checkpoint metadata schema_version '3' is not an integer"),
    ("statefree of schema 2 (F/T meaning changed)", _meta(_old_statefree_meta), "run", {},
     r"run: a policy of encoding 'statefree' from checkpoint schema 2: its policy was trained "
     r"on the F/T"),
    ("weights of another model config", _set(["act_config", "hidden"], 64), "run", {},
     r"run: the checkpoint's weights are not those of its act_config \(another model config\?\): "
     r"shapes \['action_head/kernel \(32, 10\) \(expected \(64, 10\)\)"),
    ("fewer decoder layers than the weights", _set(["act_config", "dec_layers"], 2), "run", {},
     r"run: the checkpoint's weights are not those of its act_config .*missing \['dec_layer_1/"),
    ("act_config of another jaxact", _set(["act_config", "wings"], 2), "run", {},
     r"run: act_config does not match this jaxact's ACTConfig .*wings"),
    ("metadata lacks data['envelope']", _drop(["data", "envelope"]), "run", {},
     r"run: checkpoint metadata lacks data\['envelope'\]"),
    ("metadata lacks act_config", _drop(["act_config"]), "run", {},
     r"run: checkpoint metadata lacks 'act_config'"),
    ("NaN in the normalization statistics", _meta(_stats_nan), "run", {},
     r"run: stats\['state'\]: field 'mean' has non-finite values"),
    ("an unknown encoding", _set(["data", "encoding"], "relative"), "run", {},
     r"run: unknown encoding 'relative': expected one of \['abs', 'eps', 'chunk', 'statefree'\]"),
    ("an envelope of a 9-joint robot", _set(["data", "envelope", "lower"], [0.0] * 9), "run", {},
     r"run: Envelope: lower/upper/max_delta shapes differ"),
    ("an envelope with max_delta 0", _set(["data", "envelope", "max_delta"], [0.0] * 10), "run",
     {}, r"run: Envelope: max_delta must be finite and > 0"),
    ("model image size [0, 32]", _set(["image_shape"], [0, 32]), "run", {},
     r"run: checkpoint metadata image_shape must be \[H, W\] with positive integers, got \[0, 32\]"),
    ("exec chunk:K longer than the chunk", None, "run", {"exec": "chunk:99"},
     r"exec mode chunk:99: K must be in \[1, 8\] \(the chunk length\)"),
]


@pytest.mark.parametrize("case", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_a_bad_checkpoint_is_refused_and_left_as_it_was(case, run, tmp_path, capsys):
    _, breaks, target, kwargs, match = case
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    if breaks is not None:
        breaks(copy)
    (tmp_path / "plain").mkdir()
    path = {"run": copy, "step dir": copy / "checkpoints" / "2", "missing": tmp_path / "nope",
            "plain dir": tmp_path / "plain"}[target]
    before = digest(copy)
    with pytest.raises(ValueError, match=match):
        policy_lib.load(path, **kwargs)
    assert digest(copy) == before  # read-only: nothing moved aside, rewritten or added
    assert not (copy / "corrupt_checkpoints").exists() and not (tmp_path / "nope").exists()
    assert capsys.readouterr().err == ""  # the one error says it all: no stray log line


def test_checkpoints_of_other_encodings_from_schema_2_still_load(run, tmp_path, train_dataset):
    """Only statefree's meaning changed at schema 3: a schema-2 eps checkpoint acts as before."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    _set(["schema_version"], 2)(copy)
    obs = first_obs(train_dataset)
    old, new = policy_lib.load(copy), policy_lib.load(run)
    assert old.meta["schema_version"] == 2 and new.meta["schema_version"] == 3
    np.testing.assert_array_equal(old.act(obs), new.act(obs))


# ------------------------------------------------------------------------------------ exports

def rewrite_npz(src: Path, dst: Path, change, rehash: bool = True) -> Path:
    """dst = src with `change(meta dict, weights dict)` applied; re-hashed as an export would be
    (a file made to look consistent), or with the old hash (tampered after export)."""
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop(npp.META_KEY)[()]))
    digest_ = str(arrays.pop(npp.HASH_KEY)[()])
    text = change(meta, arrays)
    text = json.dumps(meta, sort_keys=True) if text is None else text
    out = {**arrays, npp.META_KEY: np.array(text),
           npp.HASH_KEY: np.array(npp.content_hash(arrays, text) if rehash else digest_)}
    np.savez(dst, **out)
    return dst


def _m(path, value=None, drop=False):
    def change(meta, weights):
        *keys, last = path
        d = meta
        for k in keys:
            d = d[k]
        if drop:
            del d[last]
        else:
            d[last] = value
    return change


def _old_statefree(meta, weights):
    meta["chain"]["encoding"] = "statefree"
    del meta["checkpoint_schema"]  # what exports of schema-2 checkpoints look like


def _bump_weight(meta, weights):
    weights["action_head/bias"] = weights["action_head/bias"] + np.float32(1e-3)


def _drop_weight(meta, weights):
    del weights["action_head/bias"]


def _not_json(meta, weights):
    return "{not json"


def _truncate(n):
    def make(src, dst):
        data = src.read_bytes()
        dst.write_bytes(data[: n(len(data))])
        return dst
    return make


def _foreign_npz(src, dst):
    np.savez(dst, x=np.zeros(3))
    return dst


def _pickled(src, dst):
    with zipfile.ZipFile(dst, "w") as z:  # an object array: loading it would need pickle
        z.writestr(f"{npp.META_KEY}.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', "
                   b"'fortran_order': False, 'shape': (), }" + b" " * 60 + b"\n")
        z.writestr(f"{npp.HASH_KEY}.npy", b"")
    return dst


def _text(src, dst):
    dst.write_text("hello")
    return dst


# (id, make(src npz, dst path) -> path to load, match, at: "load" | "act")
EXPORT_CASES = [
    ("npz cut to half", _truncate(lambda n: n // 2), r"x.npz: not a readable jaxact policy "
     r"export \(truncated or damaged npz", "load"),
    ("npz cut to 100 bytes", _truncate(lambda n: 100), r"x.npz: not a readable jaxact policy "
     r"export", "load"),
    ("a weight changed after export", lambda s, d: rewrite_npz(s, d, _bump_weight, rehash=False),
     r"x.npz: content hash mismatch: the file was modified or damaged after export", "load"),
    ("the envelope loosened after export",
     lambda s, d: rewrite_npz(s, d, _m(["envelope", "max_delta"], [1e3] * 10), rehash=False),
     r"x.npz: content hash mismatch", "load"),
    ("a newer format version", lambda s, d: rewrite_npz(s, d, _m(["format_version"],
                                                                 npp.FORMAT_VERSION + 1)),
     rf"x.npz: export format version {npp.FORMAT_VERSION + 1} is newer than this jaxact reads",
     "load"),
    ("format version 0", lambda s, d: rewrite_npz(s, d, _m(["format_version"], 0)),
     r"x.npz: export format version 0 is not one jaxact wrote", "load"),
    ("another format's metadata", lambda s, d: rewrite_npz(s, d, _m(["format"], "other")),
     r"x.npz: not a jaxact policy export \(metadata 'format' is not 'jaxact-policy'\)", "load"),
    ("metadata that is not JSON", lambda s, d: rewrite_npz(s, d, _not_json),
     r"x.npz: not a jaxact policy export \(metadata is not JSON", "load"),
    ("metadata without the envelope", lambda s, d: rewrite_npz(s, d, _m(["envelope"], drop=True)),
     r"x.npz: export metadata lacks 'envelope'", "load"),
    ("statefree exported from a schema-2 checkpoint", lambda s, d: rewrite_npz(s, d, _old_statefree),
     r"x.npz: a policy of encoding 'statefree' from checkpoint schema 2: its policy was trained "
     r"on the F/T", "load"),
    ("checkpoint_schema not an integer", lambda s, d: rewrite_npz(s, d, _m(["checkpoint_schema"],
                                                                          "3")),
     r"x.npz: export metadata 'checkpoint_schema' must be an integer, got '3'", "load"),
    ("weights that do not fit its act_config", lambda s, d: rewrite_npz(s, d, _drop_weight),
     r"x.npz: the network does not run on its weights and act_config .*action_head/bias", "act"),
    ("an npz of something else", _foreign_npz,
     r"x.npz: not a jaxact policy export \(no __meta__/__sha256__ entries", "load"),
    ("an object array (would need pickle)", _pickled,
     r"x.npz: not a readable jaxact policy export", "load"),
    ("a text file", _text, r"x.npz: not a jaxact policy export \(neither an npz archive nor "
     r"a .onnx file\)", "load"),
    ("no such file", lambda s, d: d, r"x.npz: no such file", "load"),
]


@pytest.mark.parametrize("case", EXPORT_CASES, ids=[c[0] for c in EXPORT_CASES])
def test_a_bad_export_is_refused(case, export_npz, tmp_path, train_dataset):
    _, make, match, at = case
    source_before = digest(export_npz)
    path = make(export_npz, tmp_path / "x.npz")
    before = digest(tmp_path)
    with pytest.raises(ValueError, match=match):
        pol = npp.NumpyPolicy.load(path)
        assert at == "act", "loaded a file that should have been refused"
        pol.act(first_obs(train_dataset))
    assert digest(tmp_path) == before and digest(export_npz) == source_before


def test_exports_of_other_encodings_from_schema_2_still_load(export_npz, tmp_path,
                                                             train_dataset):
    """An eps export written before exports recorded their checkpoint's schema acts as the new
    one does (only statefree's meaning changed)."""
    def old(meta, weights):
        del meta["checkpoint_schema"]

    path = rewrite_npz(export_npz, tmp_path / "old.npz", old)
    obs = first_obs(train_dataset)
    np.testing.assert_array_equal(npp.NumpyPolicy.load(path).act(obs),
                                  npp.NumpyPolicy.load(export_npz).act(obs))


def test_a_directory_is_no_export(tmp_path):
    with pytest.raises(ValueError, match=rf"{re.escape(str(tmp_path))}: cannot read a policy "
                                         r"export from it"):
        npp.NumpyPolicy.load(tmp_path)


def _tiny_onnx(meta=None):
    """A one-node ONNX model (Identity on "state"), with jaxact's metadata when `meta` is given."""
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["state"], ["actions"])], "tiny",
        [helper.make_tensor_value_info("state", TensorProto.FLOAT, [1, 10])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, 10])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString() if meta is None else ex.onnx_bytes(model, meta)


def _onnx_meta(export_npz):
    with np.load(export_npz, allow_pickle=False) as z:
        meta = json.loads(str(z[npp.META_KEY][()]))
    return {**meta, "backend": "onnx"}


def test_bad_onnx_exports_are_refused(export_npz, tmp_path, train_dataset):
    """A foreign ONNX model, a truncated one, tampered metadata, and one whose graph does not
    fit its metadata (a valid jaxact file around the wrong network): refused, named."""
    foreign = tmp_path / "foreign.onnx"
    foreign.write_bytes(_tiny_onnx())
    with pytest.raises(ValueError, match=r"foreign.onnx: not a jaxact policy export \(the ONNX "
                                         r"model has no jaxact_meta/jaxact_sha256 metadata\)"):
        npp.NumpyPolicy.load(foreign)
    data = _tiny_onnx(_onnx_meta(export_npz))
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"cut.onnx: not a readable ONNX model"):
        npp.NumpyPolicy.load(cut)
    tampered = tmp_path / "tampered.onnx"
    tampered.write_bytes(data.replace(b'"fps": 50.0', b'"fps": 51.0'))
    assert tampered.read_bytes() != data
    with pytest.raises(ValueError, match=r"tampered.onnx: content hash mismatch"):
        npp.NumpyPolicy.load(tampered)
    wrong = tmp_path / "wrong.onnx"
    wrong.write_bytes(data)
    pol = npp.NumpyPolicy.load(wrong)  # a consistent file: its network is the wrong one
    with pytest.raises(ValueError, match=r"wrong.onnx: the network returned a \(10,\) chunk, "
                                         r"expected \(8, 10\)"):
        pol.act(first_obs(train_dataset))


# ----------------------------------------------------------------------------------- the CLIs

TINY_FLAGS = []
for _k, _v in TINY_TRAIN.items():
    if isinstance(_v, bool):
        TINY_FLAGS.append(("--" if _v else "--no-") + _k.replace("_", "-"))
    else:
        TINY_FLAGS += ["--" + _k.replace("_", "-"), str(_v)]

TRAIN_CASES = [  # (id, flags after the tiny run's, match)
    ("unknown flag", ["--frobnicate"], r"unrecognized arguments: --frobnicate"),
    ("unknown encoding", ["--encoding", "relative"],
     r"--encoding: invalid choice: 'relative' \(choose from 'abs', 'eps', 'chunk', 'statefree'\)"),
    ("unknown preset", ["--preset", "huge"], r"--preset: invalid choice: 'huge'"),
    ("non-integer steps", ["--steps", "ten"], r"--steps: invalid int value: 'ten'"),
    ("negative steps", ["--steps", "-5"], r"steps must be >= 1"),
    ("negative s0 noise", ["--s0-noise", "-0.1"], r"--s0-noise -0.1: expected a number >= 0"),
    ("s0 noise without s0", ["--s0-noise", "0.05", "--encoding", "chunk"],
     r"--s0-noise 0.05 with --encoding chunk: only eps encodes against s0"),
    ("negative batch size", ["--batch-size", "-4"], r"batch_size must be >= 1"),
    ("width not divisible by heads", ["--heads", "3"], r"hidden 32 not divisible by heads 3"),
    ("zero heads", ["--heads", "0"], r"--heads 0: expected an integer >= 1"),
    ("zero decoder layers", ["--dec-layers", "0"], r"--dec-layers 0: expected an integer >= 1"),
    ("negative image size", ["--image-size", "-3"], r"--image-size -3: expected an integer >= 0"),
    ("negative learning rate", ["--lr", "-1"], r"--lr -1.0: expected a number > 0"),
    ("NaN learning rate", ["--lr", "nan"], r"--lr nan: expected a number > 0"),
    ("dropout 1.5", ["--dropout", "1.5"], r"--dropout 1.5: expected a fraction in \[0, 1\)"),
    ("validation fraction 1", ["--val-fraction", "1"],
     r"--val-fraction 1.0: expected a fraction in \[0, 1\)"),
    ("validation without held-out episodes", ["--val-every", "5", "--val-fraction", "0"],
     r"--val-every 5 needs held-out episodes: --val-fraction is 0"),
    ("feature cache of a trained backbone", ["--cache-backbone-features"],
     r"--cache-backbone-features needs --freeze-backbone"),
    ("frozen ViT without weights", ["--backbone", "vit_s14", "--freeze-backbone"],
     r"--freeze-backbone with --backbone vit_s14 needs --vit-weights"),
    ("ViT weights for the small CNN", ["--vit-weights", "{tmp}/w.safetensors"],
     r"--vit-weights .*w.safetensors is for --backbone vit_s14, not small_cnn"),
    ("ViT weights that do not exist", ["--backbone", "vit_s14", "--vit-weights", "{tmp}/none"],
     r"--vit-weights .*none: no such file \(expected DINOv2-small's model.safetensors\)"),
    ("a dataset that does not exist", ["--dataset", "{tmp}/typo"], r"typo: no such directory"),
    ("--out is a file", ["--out", "{tmp}/file"],
     r"--out .*file: exists and is not a directory"),
    ("--resume of no run", ["--resume"], r"--resume: .*out holds no checkpoints to continue"),
    ("--init-from a directory that is no run", ["--init-from", "{tmp}"],
     r"--init-from .*: not a jaxact run or checkpoint \(no checkpoints/"),
]


@pytest.mark.parametrize("case", TRAIN_CASES, ids=[c[0] for c in TRAIN_CASES])
def test_train_cli_refuses(case, capsys, tmp_path, train_dataset):
    from jaxact.train.__main__ import main

    _, flags, match = case
    (tmp_path / "file").write_text("not a run")
    (tmp_path / "w.safetensors").write_bytes(b"")
    argv = (["--dataset", str(train_dataset), "--out", str(tmp_path / "out")] + TINY_FLAGS
            + [f.replace("{tmp}", str(tmp_path)) for f in flags])
    data_before, tmp_before = digest(train_dataset), digest(tmp_path)
    refused_by(capsys, main, argv, match)
    assert not (tmp_path / "out").exists() and not (tmp_path / "typo").exists()
    assert digest(tmp_path) == tmp_before and digest(train_dataset) == data_before


def test_train_cli_refuses_to_mix_runs_and_datasets(capsys, run, tmp_path, train_dataset):
    """An existing run without --resume; --resume with another dataset or another config."""
    from jaxact.train.__main__ import main

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    other = tmp_path / "other"
    jd.write_dataset(other, make_episodes(3, length=(20, 22), image_shape=(32, 32), seed=9),
                     GHOST, source="another dataset")
    base = ["--out", str(copy)] + TINY_FLAGS
    before = digest(copy)
    for flags, match in (
            (["--dataset", str(train_dataset)], r"run/checkpoints already holds checkpoints \[2\]: "
                                                r"pass --resume to continue, or another --out"),
            (["--dataset", str(other), "--resume"], r"other \(version 1\) is not the dataset the "
                                                    r"checkpoint was trained on"),
            (["--dataset", str(train_dataset), "--resume", "--hidden", "64"],
             r"--resume with a config that differs from the checkpoint's in hidden: saved 32, "
             r"given 64"),
    ):
        refused_by(capsys, main, base + flags, match)
        assert digest(copy) == before


EVAL_CASES = [  # (id, flags after --checkpoint RUN --out OUT, match)
    ("unknown flag", ["--bogus"], r"unrecognized arguments: --bogus"),
    ("unknown execution mode", ["--exec", "sometimes"],
     r"exec mode 'sometimes': expected 'ensemble' or 'chunk:K'"),
    ("chunk:K longer than the chunk", ["--exec", "chunk:99"],
     r"exec mode chunk:99: K must be in \[1, 8\] \(the chunk length\)"),
    ("zero episodes", ["--episodes", "0"], r"--episodes must be >= 1"),
    ("non-integer episodes", ["--episodes", "x"], r"--episodes: invalid int value: 'x'"),
    ("negative batch", ["--batch", "-1"], r"--batch must be >= 1"),
    ("unknown split", ["--split", "both"], r"--split: invalid choice: 'both'"),
    ("unknown environment", ["--environment", "C"], r"--environment: invalid choice: 'C'"),
    ("negative steps", ["--steps", "-3"], r"--steps must be >= 0"),
    ("negative latency", ["--latency-steps", "-1"], r"--latency-steps must be >= 0"),
    ("latency as long as the chunk", ["--latency-steps", "8"],
     r"--latency-steps 8 must be < the chunk length 8 of .*run"),
    ("tiny video frames", ["--videos", "1", "--video-size", "4"], r"--video-size >= 16"),
    ("--split train with an environment", ["--split", "train", "--environment", "A"],
     r"--split train: the layouts are the training demonstrations' own"),
    ("--split train on a dataset without layouts", ["--split", "train"],
     r"--split train: .* records no simulator layouts \(sim_episode keys \[\], expected"),
    ("episodes with the paper grid", ["--grid", "paper", "--episodes", "5"],
     r"--episodes 5 applies to --grid random only"),
    ("a step that does not exist", ["--step", "7"], r"run/checkpoints: no step 7 \(have \[2\]\)"),
    ("--compare of a missing run", ["--compare", "{tmp}/nope"],
     r"nope: no such run or checkpoint directory"),
    ("--compare of the run itself", ["--compare", "{run}/checkpoints"],
     r"--compare: \[.*run'\] given more than once"),
    ("--out is a file", ["--out", "{tmp}/file"], r"--out .*file: exists and is not a directory"),
]


@pytest.mark.parametrize("case", EVAL_CASES, ids=[c[0] for c in EVAL_CASES])
def test_evaluate_cli_refuses(case, capsys, run_copy, tmp_path, no_simulation):
    from jaxact import evaluate

    _, flags, match = case
    (tmp_path / "file").write_text("not a directory")
    argv = (["--checkpoint", str(run_copy), "--out", str(tmp_path / "eval")]
            + [f.replace("{tmp}", str(tmp_path)).replace("{run}", str(run_copy)) for f in flags])
    before, tmp_before = digest(run_copy), digest(tmp_path)
    refused_by(capsys, evaluate.main, argv, match)
    assert not (tmp_path / "eval").exists() and not (run_copy / "eval").exists()
    assert digest(run_copy) == before and digest(tmp_path) == tmp_before


def test_evaluate_cli_refuses_missing_and_outdated_checkpoints(capsys, tmp_path,
                                                              old_statefree_run, no_simulation):
    from jaxact import evaluate

    (tmp_path / "plain").mkdir()
    for checkpoint, match in (
            (tmp_path / "nope", r"nope: no such run or checkpoint directory"),
            (tmp_path / "plain", r"plain: not a jaxact run \(no checkpoints/ directory"),
            (old_statefree_run, r"run: a policy of encoding 'statefree' from checkpoint schema 2"),
    ):
        before = digest(tmp_path)
        refused_by(capsys, evaluate.main, ["--checkpoint", str(checkpoint)], match)
        assert digest(tmp_path) == before and not (Path(checkpoint) / "eval").exists()


EXPORT_CLI_CASES = [  # (id, argv with {run} {tmp}, match)
    ("unknown flag", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--bogus"],
     r"unrecognized arguments: --bogus"),
    ("no --checkpoint", ["--out", "{tmp}/p.npz"],
     r"the following arguments are required: --checkpoint"),
    ("no --out", ["--checkpoint", "{run}"], r"the following arguments are required: --out"),
    ("unknown format", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--format", "tar"],
     r"--format: invalid choice: 'tar'"),
    ("no such checkpoint", ["--checkpoint", "{tmp}/nope", "--out", "{tmp}/p.npz"],
     r"nope: no such run or checkpoint directory"),
    ("a directory that is no run", ["--checkpoint", "{tmp}", "--out", "{tmp}/p.npz"],
     r"not a jaxact run \(no checkpoints/ directory"),
    ("unknown execution mode", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--exec", "x"],
     r"exec mode 'x': expected 'ensemble' or 'chunk:K'"),
    ("chunk:K longer than the chunk",
     ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--exec", "chunk:99"],
     r"K must be in \[1, 8\]"),
    ("a step that does not exist", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--step", "7"],
     r"no step 7 \(have \[2\]\)"),
    ("a negative step", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--step", "-1"],
     r"no step -1 \(have \[2\]\)"),
    ("output in a missing directory", ["--checkpoint", "{run}", "--out", "{tmp}/no/p.npz"],
     r"no: the output's directory does not exist"),
    ("output is a directory", ["--checkpoint", "{run}", "--out", "{tmp}"],
     r": is a directory \(expected the export's file name, e.g. .*policy.npz\)"),
    ("negative parity bound", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz",
                               "--max-parity", "-1"],
     r"--max-parity: -1.0: expected a number > 0"),
    ("NaN parity bound", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--max-parity", "nan"],
     r"--max-parity: nan: expected a number > 0"),
    ("ONNX into an .npz name", ["--checkpoint", "{run}", "--out", "{tmp}/p.npz", "--format", "onnx"],
     r"--format onnx with --out .*p.npz: ONNX exports end in .onnx"),
    ("npz into an .onnx name", ["--checkpoint", "{run}", "--out", "{tmp}/p.onnx", "--format", "npz"],
     r"--format npz with --out .*p.onnx: ONNX exports end in .onnx"),
    ("a schema-2 statefree checkpoint", ["--checkpoint", "{old}", "--out", "{tmp}/p.npz"],
     r"a policy of encoding 'statefree' from checkpoint schema 2"),
]


@pytest.mark.parametrize("case", EXPORT_CLI_CASES, ids=[c[0] for c in EXPORT_CLI_CASES])
def test_export_cli_refuses(case, capsys, run, old_statefree_run, tmp_path):
    _, argv, match = case
    argv = [a.replace("{run}", str(run)).replace("{tmp}", str(tmp_path))
            .replace("{old}", str(old_statefree_run)) for a in argv]
    before = digest(run)
    refused_by(capsys, ex.main, argv, match)
    assert list(tmp_path.iterdir()) == []  # no export, no hidden temporary
    assert digest(run) == before


FEEDBACK_CASES = [  # (id, flags after --run RUN, match)
    ("unknown flag", ["--bogus"], r"unrecognized arguments: --bogus"),
    ("no dagger points", ["--strategy", "dagger", "--dagger-points", "0"],
     r"--dagger-points must be >= 1"),
    ("negative rounds", ["--rounds", "-1"], r"--rounds must be >= 0"),
    ("non-integer episodes", ["--episodes", "x"], r"--episodes: invalid int value: 'x'"),
    ("cell cap 0", ["--cell-cap", "0"], r"--cell-cap must be in \(0, 1\]"),
    ("cell cap 1.5", ["--cell-cap", "1.5"], r"--cell-cap must be in \(0, 1\]"),
    ("zero probe episodes", ["--probe-episodes", "0"], r"--probe-episodes must be >= 1"),
    ("negative probe widening", ["--probe-dx", "-1"], r"--probe-dx and --probe-dz must be >= 0"),
    ("warm-up -2", ["--round-warmup", "-2"], r"--round-warmup >= -1"),
    ("zero batch", ["--batch", "0"], r"--batch and --expert-batch must be >= 1"),
    ("unknown probe split", ["--probe-split", "x"], r"--probe-split: invalid choice: 'x'"),
    ("unknown execution mode", ["--exec", "x"], r"exec mode 'x': expected 'ensemble' or 'chunk:K'"),
    ("chunk:K longer than the run's chunk", ["--exec", "chunk:99"],
     r"--exec chunk:99 for .*run: exec mode chunk:99: K must be in \[1, 8\]"),
    ("a dataset that does not exist", ["--dataset", "{tmp}/nods"],
     r"--dataset .*nods: no such dataset directory"),
    ("--out is a file", ["--out", "{tmp}/file"], r"--out .*file: exists and is not a directory"),
    ("a dataset sims.collect did not make", ["--exec", "chunk:4"],
     r"feedback adds simulator demonstrations, so the dataset must be one python -m sims.collect "
     r"made"),
]


@pytest.mark.parametrize("case", FEEDBACK_CASES, ids=[c[0] for c in FEEDBACK_CASES])
def test_feedback_cli_refuses(case, capsys, run_copy, tmp_path, train_dataset, no_simulation):
    from jaxact import feedback

    _, flags, match = case
    (tmp_path / "file").write_text("not a directory")
    argv = ["--run", str(run_copy)] + [f.replace("{tmp}", str(tmp_path)) for f in flags]
    before, tmp_before, data_before = digest(run_copy), digest(tmp_path), digest(train_dataset)
    refused_by(capsys, feedback.main, argv, match)
    assert not (run_copy / "feedback").exists()
    assert digest(run_copy) == before and digest(tmp_path) == tmp_before
    assert digest(train_dataset) == data_before


def test_feedback_cli_refuses_missing_runs(capsys, tmp_path, no_simulation):
    from jaxact import feedback

    (tmp_path / "plain").mkdir()
    refused_by(capsys, feedback.main, ["--run", str(tmp_path / "nope")],
               r"--run .*nope: no such run directory")
    refused_by(capsys, feedback.main, ["--run", str(tmp_path / "plain")],
               r"--run .*plain: no checkpoints \(train it first")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain"]
    assert list((tmp_path / "plain").iterdir()) == []


# ------------------------------------------------------------------------ policy observations

def _obs_cases(good):
    imgs = good["images"]
    nan_state = good["state"].copy()
    nan_state[3] = np.nan
    inf_ft = good["ft"].copy()
    inf_ft[0] = np.inf
    return [
        ("not a dict", [good["state"]], r"an observation is a dict with 'state', 'ft', 'images'"),
        ("no state", {k: v for k, v in good.items() if k != "state"},
         r"observation lacks \['state'\]"),
        ("no F/T", {k: v for k, v in good.items() if k != "ft"}, r"observation lacks \['ft'\]"),
        ("a missing camera", {**good, "images": {c: imgs[c] for c in ("head_left", "head_right")}},
         r"obs\['images'\] lacks cameras \['wrist'\] \(the policy was trained on \['head_left', "
         r"'head_right', 'wrist'\]"),
        ("images not a mapping", {**good, "images": [imgs[c] for c in GHOST.cameras]},
         r"obs\['images'\] must map camera names to images, got list"),
        ("another image size", {**good, "images": {**imgs, "wrist": np.zeros((24, 32, 3), np.uint8)}},
         r"obs\['images'\]\['wrist'\] must be \(32, 32, 3\) \(the training data's image size\), "
         r"got \(24, 32, 3\)"),
        ("a grey image", {**good, "images": {**imgs, "wrist": np.zeros((32, 32), np.uint8)}},
         r"obs\['images'\]\['wrist'\] must be \(32, 32, 3\) .*got \(32, 32\)"),
        ("an RGBA image", {**good, "images": {**imgs, "head_left": np.zeros((32, 32, 4), np.uint8)}},
         r"obs\['images'\]\['head_left'\] must be \(32, 32, 3\) .*got \(32, 32, 4\)"),
        ("float images", {**good, "images": {**imgs, "wrist": imgs["wrist"].astype(np.float32)}},
         r"obs\['images'\]\['wrist'\] must be uint8 RGB, got float32"),
        ("a camera without an image", {**good, "images": {**imgs, "wrist": None}},
         r"obs\['images'\]\['wrist'\] must be uint8 RGB, got object"),
        ("a 9-joint state", {**good, "state": good["state"][:9]},
         r"obs\['state'\] must be a \(10,\) array of real numbers \(joints rail_x, .*\), got "
         r"float32 \(9,\)"),
        ("a batched state", {**good, "state": good["state"][None]},
         r"obs\['state'\] must be a \(10,\) .*got float32 \(1, 10\)"),
        ("a NaN state", {**good, "state": nan_state}, r"obs\['state'\] has non-finite values"),
        ("an infinite F/T", {**good, "ft": inf_ft}, r"obs\['ft'\] has non-finite values"),
        ("a 3-D F/T", {**good, "ft": good["ft"][:3]},
         r"obs\['ft'\] must be a \(6,\) array of real numbers \(force \+ torque\), got float32 \(3,\)"),
        ("a state of strings", {**good, "state": np.array(["0.1"] * 10)},
         r"obs\['state'\] must be a \(10,\) array of real numbers .*got <U3 \(10,\)"),
        ("a complex state", {**good, "state": good["state"].astype(np.complex64)},
         r"obs\['state'\] must be a \(10,\) array of real numbers .*got complex64"),
        ("a boolean state", {**good, "state": np.ones(10, bool)},
         r"obs\['state'\] must be a \(10,\) array of real numbers .*got bool"),
        ("a ragged state", {**good, "state": [[0.0] * 4, [0.0] * 6]},
         r"obs\['state'\] must be a \(10,\) array of real numbers .*got list"),
    ]


def test_bad_observations_are_refused_by_both_policies_and_end_no_episode(
        run, export_npz, train_dataset):
    """The JAX and the numpy policy refuse the same observations with the same message; a
    refusal neither starts nor advances the episode (the next good observation acts exactly
    as the first one of a fresh episode)."""
    good = first_obs(train_dataset)
    numpy_policy = npp.NumpyPolicy.load(export_npz)
    jax_policy = policy_lib.load(run)
    cases = _obs_cases(good)
    assert len(cases) >= 10
    for pol in (numpy_policy, jax_policy):
        pol.reset()
        for name, obs, match in cases:
            with pytest.raises(ValueError, match=match):
                pol.act(obs)
            assert pol._carry is None, name  # nothing started
    fresh = numpy_policy.act(good)
    numpy_policy.reset()
    listed = numpy_policy.act({**good, "state": [float(v) for v in good["state"]]})
    np.testing.assert_array_equal(listed, fresh)  # a plain list of floats is a fine state
    numpy_policy.reset()
    numpy_policy.act(good)
    for _, obs, match in cases:  # mid-episode: refused, and the episode goes on unchanged
        carry = {k: np.copy(v) for k, v in numpy_policy._carry.items()}
        with pytest.raises(ValueError, match=match):
            numpy_policy.act(obs)
        for k, v in carry.items():
            np.testing.assert_array_equal(numpy_policy._carry[k], v)


def test_resume_of_a_run_whose_encoding_changed_meaning_is_refused(old_statefree_run, tmp_path):
    """--resume of a schema-2 statefree run (trained with the F/T, which statefree no longer
    feeds) is refused before anything is written, naming the run and the reason."""
    from jaxact.config import TrainConfig
    from jaxact.train import run as train_run

    dst = tmp_path / "old"
    shutil.copytree(old_statefree_run, dst)
    saved = json.loads(meta_file(dst).read_text())["config"]
    before = digest(dst)
    cfg = TrainConfig.from_dict({**saved, "out": str(dst), "resume": True,
                                 "steps": saved["steps"] + 2, "progress": False})
    with pytest.raises(ValueError, match=r"--resume: .*checkpoints: a policy of encoding "
                                         r"'statefree' from checkpoint schema 2"):
        train_run(cfg, log=lambda *_: None)
    assert digest(dst) == before
