"""`python -m jaxact.export` and `NumpyPolicy`: a checkpoint exported to numpy (and ONNX) acts as
the JAX policy does, step by step over recorded episodes, in a process where jax, flax, optax,
orbax and mujoco cannot be imported; damaged, tampered and foreign files are refused."""

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import jaxact  # noqa: F401  (XLA flags before jax)
import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact import export as ex, numpy_policy as npp, policy as policy_lib
from jaxact.spec import GHOST

ENCODINGS = ("abs", "eps", "chunk", "statefree")
TOL = 1e-5  # absolute, on joint targets (metres / radians)
ROOT = Path(__file__).resolve().parents[1]


def _episode_obs(ds, ep, steps):
    e = ds.episode(ep)
    steps = min(steps, len(e["state"]))
    return [{"state": e["state"][t], "ft": e["ft"][t],
             "images": {c: e["images"][c][t] for c in GHOST.cameras}} for t in range(steps)]


@pytest.fixture(scope="module")
def exports(tiny_checkpoint, tmp_path_factory):
    """(encoding, exec) -> (JAX policy, path of its npz export), exported once each."""
    out_dir = tmp_path_factory.mktemp("exports")
    cache = {}

    def get(encoding="eps", exec="ensemble"):
        key = (encoding, exec)
        if key not in cache:
            run = tiny_checkpoint(encoding)
            path = out_dir / f"{encoding}_{exec.replace(':', '')}.npz"
            ex.export(run, path, exec=exec)
            cache[key] = policy_lib.load(run, exec=exec), path
        return cache[key]

    return get


def _teacher_forced(pol, observations):
    pol.reset()
    return np.asarray([pol.act(o) for o in observations])


@pytest.mark.parametrize("encoding,exec", [(e, "ensemble") for e in ENCODINGS] + [("eps", "chunk:3")])
def test_numpy_policy_acts_as_the_jax_policy_over_a_recorded_episode(exports, train_dataset,
                                                                      encoding, exec):
    jax_pol, path = exports(encoding, exec)
    pol = npp.NumpyPolicy.load(path)
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=2, steps=12)
    want = _teacher_forced(jax_pol, observations)
    got = _teacher_forced(pol, observations)
    assert got.shape == (len(observations), 10) and got.dtype == np.float32
    err = np.abs(got - want).max()
    assert err <= TOL, f"{encoding}/{exec}: max |numpy - jax| = {err:.2e}"
    np.testing.assert_array_equal(pol.clamp_counts, jax_pol.clamp_counts)
    # the targets move: a policy stuck at a constant would pass the comparison trivially
    assert np.ptp(want, axis=0).max() > 1e-3


def test_the_npz_holds_the_policy_and_loads_without_pickle(exports):
    jax_pol, path = exports("eps")
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z[npp.META_KEY][()]))
        assert all(z[k].dtype == np.float32 for k in z.files if not k.startswith("__"))
        assert "backbone/conv0/kernel" in z.files and npp.IMAGE_POSITIONS_KEY in z.files
        assert not [k for k in z.files if k.startswith("cvae_")]
    # float32 storage stays format version 1 (readers from before bfloat16 storage load it)
    assert meta["format"] == npp.FORMAT_NAME and meta["format_version"] == npp.FLOAT32_FORMAT_VERSION
    assert meta["chain"]["encoding"] == "eps" and meta["chain"]["rail_dims"] == [0, 1]
    assert meta["chain"]["spec"]["joint_names"] == list(GHOST.joint_names)
    assert meta["cameras"] == list(GHOST.cameras) and meta["fps"] == GHOST.fps
    assert meta["exec"] == {"exec": "ensemble", "m": 0.01}
    assert meta["chunk"] == jax_pol.core.chunk and meta["input_image_shape"] == [32, 32]
    assert meta["envelope"] == jax_pol.envelope.to_dict()
    assert meta["parity"]["targets_max_abs_diff"] <= TOL
    assert meta["source"]["step"] == jax_pol.step_number


def test_a_bfloat16_export_is_the_rounded_network_at_half_the_size(exports, tiny_checkpoint,
                                                                  train_dataset, tmp_path):
    jax_pol, path32 = exports("eps")
    path16 = tmp_path / "p16.npz"
    result = ex.export(tiny_checkpoint("eps"), path16, exec="ensemble", weights_dtype="bfloat16")
    assert result.bytes < 0.6 * path32.stat().st_size
    with np.load(path16, allow_pickle=False) as z:
        meta = json.loads(str(z[npp.META_KEY][()]))
        stored = {k: z[k] for k in z.files if not k.startswith("__")}
    assert meta["weights_dtype"] == "bfloat16" and meta["format_version"] == 2
    assert stored["backbone/conv0/kernel"].dtype == np.uint16
    assert stored[npp.IMAGE_POSITIONS_KEY].dtype == np.float32  # a computed table, not a weight
    # Each stored weight is the float32 export's, rounded to the nearest bfloat16 (ties to even),
    # here by integer arithmetic on the float32 bits.
    w32, _ = npp.read_npz(path32)
    for k, bits in stored.items():
        if bits.dtype == np.uint16:
            u = w32[k].view(np.uint32).astype(np.uint64)
            np.testing.assert_array_equal(bits, ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16))
    # It acts as the JAX policy on those rounded weights, and differs from the float32 policy by
    # the rounding alone.
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=2, steps=12)
    model16 = ex.round_params_to_bfloat16(jax_pol.params["model"])
    rounded = policy_lib.Policy(jax_pol.core, {**jax_pol.params, "model": model16}, jax_pol.meta,
                                jax_pol.step_number, jax_pol.source)
    got = _teacher_forced(npp.NumpyPolicy.load(path16), observations)
    assert np.abs(got - _teacher_forced(rounded, observations)).max() <= TOL
    rounding = np.abs(got - _teacher_forced(jax_pol, observations)).max()
    assert 0 < rounding < 0.05, rounding
    assert meta["parity"]["targets_max_abs_diff"] <= TOL
    assert 0 < meta["parity"]["bfloat16_rounding_targets_max_abs_diff"] < 0.05
    with pytest.raises(ValueError, match="npz exports only"):
        ex.export(tiny_checkpoint("eps"), tmp_path / "p.onnx", format="onnx",
                  weights_dtype="bfloat16")


def test_cli_prints_size_and_parity_and_rejects_mistakes(tiny_checkpoint, tmp_path, capsys):
    run = tiny_checkpoint("eps")
    out = tmp_path / "p.npz"
    done = subprocess.run([sys.executable, "-m", "jaxact.export", "--checkpoint", str(run),
                           "--out", str(out), "--exec", "chunk:4"],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"wrote {out} (npz, " in done.stdout and " MB, step " in done.stdout
    assert "parity vs the JAX policy over 8 random observations" in done.stdout
    assert npp.NumpyPolicy.load(out).mode.name == "chunk:4"
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed away
    before = out.read_bytes()
    for args, message in (  # in-process: the same main() as `python -m jaxact.export`
        (["--out", str(out)], "the following arguments are required: --checkpoint"),
        (["--checkpoint", str(tmp_path / "nope"), "--out", str(out)], "no such run"),
        (["--checkpoint", str(run), "--out", str(out), "--exec", "chunk:999"], "K must be in"),
        (["--checkpoint", str(run), "--out", str(out), "--step", "7"], "no step 7"),
        (["--checkpoint", str(run), "--out", str(tmp_path / "no" / "p.npz")], "does not exist"),
    ):
        try:
            code = ex.main(args)
        except SystemExit as e:  # argparse's own usage errors
            code = e.code
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert out.read_bytes() == before  # a failed export leaves the old file alone


NO_JAX = """
import sys
for name in ("jax", "jaxlib", "flax", "optax", "orbax", "mujoco"):
    sys.modules[name] = None  # `import jax` (and jax.numpy, ...) now raises ImportError
import numpy as np
from jaxact.numpy_policy import NumpyPolicy
try:
    import jax
except ImportError:
    pass
else:
    raise SystemExit("jax was importable")
obs = np.load(sys.argv[2])
cams = sys.argv[3].split(",")
pol = NumpyPolicy.load(sys.argv[1])
pol.reset()
out = [pol.act({"state": obs["state"][t], "ft": obs["ft"][t],
                "images": {c: obs[c][t] for c in cams}}) for t in range(len(obs["state"]))]
np.save(sys.argv[4], np.stack(out))
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "flax", "optax", "orbax", "mujoco")
                and sys.modules[m] is not None)
assert not loaded, loaded
"""


def test_export_runs_where_jax_flax_optax_orbax_mujoco_are_unimportable(exports, train_dataset,
                                                                       tmp_path):
    jax_pol, path = exports("eps")
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=1, steps=6)
    np.savez(tmp_path / "obs.npz", state=np.stack([o["state"] for o in observations]),
             ft=np.stack([o["ft"] for o in observations]),
             **{c: np.stack([o["images"][c] for o in observations]) for c in GHOST.cameras})
    done = subprocess.run([sys.executable, "-c", NO_JAX, str(path), str(tmp_path / "obs.npz"),
                           ",".join(GHOST.cameras), str(tmp_path / "out.npy")],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    got = np.load(tmp_path / "out.npy")
    np.testing.assert_allclose(got, _teacher_forced(jax_pol, observations), rtol=0, atol=TOL)


def _rewrite_npz(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(dst, **arrays)


def test_damaged_tampered_foreign_and_newer_files_are_refused(exports, tmp_path):
    _, path = exports("eps")
    data = path.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.npz: not a readable jaxact policy export"):
        npp.NumpyPolicy.load(truncated)

    def bump_weight(a):
        a["action_head/bias"] = a["action_head/bias"] + np.float32(1e-3)

    _rewrite_npz(path, tmp_path / "tampered.npz", bump_weight)
    with pytest.raises(ValueError, match="tampered.npz: content hash mismatch"):
        npp.NumpyPolicy.load(tmp_path / "tampered.npz")

    def loosen_envelope(a):
        meta = json.loads(str(a[npp.META_KEY][()]))
        meta["envelope"]["max_delta"] = [1e3] * 10
        a[npp.META_KEY] = np.array(json.dumps(meta, sort_keys=True))

    _rewrite_npz(path, tmp_path / "loosened.npz", loosen_envelope)
    with pytest.raises(ValueError, match="content hash mismatch"):
        npp.NumpyPolicy.load(tmp_path / "loosened.npz")

    def rehash(a):  # a consistent file again: what a careless writer, not a tamperer, leaves
        weights = {k: v for k, v in a.items() if k not in (npp.META_KEY, npp.HASH_KEY)}
        a[npp.HASH_KEY] = np.array(npp.content_hash(weights, str(a[npp.META_KEY][()])))

    def newer(a):
        meta = json.loads(str(a[npp.META_KEY][()]))
        meta["format_version"] = npp.FORMAT_VERSION + 1
        a[npp.META_KEY] = np.array(json.dumps(meta, sort_keys=True))
        rehash(a)

    _rewrite_npz(path, tmp_path / "newer.npz", newer)
    with pytest.raises(ValueError, match=f"format version {npp.FORMAT_VERSION + 1} is newer "
                                         "than this jaxact reads"):
        npp.NumpyPolicy.load(tmp_path / "newer.npz")

    def half_width_weights(a):  # bfloat16-like arrays in a file that declares float32 storage
        a["backbone/conv0/kernel"] = a["backbone/conv0/kernel"].view(np.uint16)[..., ::2].copy()
        rehash(a)

    _rewrite_npz(path, tmp_path / "mixed.npz", half_width_weights)
    with pytest.raises(ValueError, match=r"mixed.npz: weights \['backbone/conv0/kernel'\] are "
                                         "uint16, expected float32 for float32 storage"):
        npp.NumpyPolicy.load(tmp_path / "mixed.npz")

    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz: not a jaxact policy export"):
        npp.NumpyPolicy.load(tmp_path / "other.npz")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="notes.txt: not a jaxact policy export"):
        npp.NumpyPolicy.load(tmp_path / "notes.txt")
    with zipfile.ZipFile(tmp_path / "pickled.npz", "w") as z:  # an object array needs pickle
        z.writestr(f"{npp.META_KEY}.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', "
                   b"'fortran_order': False, 'shape': (), }" + b" " * 60 + b"\n")
        z.writestr(f"{npp.HASH_KEY}.npy", b"")
    with pytest.raises(ValueError, match="pickled.npz: not a readable jaxact policy export"):
        npp.NumpyPolicy.load(tmp_path / "pickled.npz")
    with pytest.raises(ValueError, match="no such file"):
        npp.NumpyPolicy.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="cannot read a policy export from it"):
        npp.NumpyPolicy.load(tmp_path)


def test_bad_observations_get_clear_errors(exports, train_dataset):
    _, path = exports("eps")
    pol = npp.NumpyPolicy.load(path)
    good = _episode_obs(jd.open_dataset(train_dataset), ep=0, steps=1)[0]
    cases = {
        "lacks cameras \\['wrist'\\]": {**good, "images": {c: good["images"][c]
                                                          for c in ("head_left", "head_right")}},
        "obs\\['state'\\] must be a \\(10,\\)": {**good, "state": good["state"][:9]},
        "must be \\(32, 32, 3\\) \\(the training data's image size\\), got \\(24, 32, 3\\)": {
            **good, "images": {**good["images"], "wrist": np.zeros((24, 32, 3), np.uint8)}},
        "must be uint8": {**good, "images": {**good["images"],
                                             "wrist": good["images"]["wrist"].astype(np.float32)}},
        "non-finite": {**good, "ft": np.full(6, np.nan, np.float32)},
        "lacks \\['ft'\\]": {k: v for k, v in good.items() if k != "ft"},
    }
    for message, obs in cases.items():
        with pytest.raises(ValueError, match=message):
            pol.act(obs)


# ----------------------------------------------------------------------------------- ONNX

def test_onnx_export_acts_as_the_jax_policy(tiny_checkpoint, train_dataset, tmp_path):
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    run = tiny_checkpoint("eps")
    out = tmp_path / "policy.onnx"
    result = ex.export(run, out, format="onnx")
    assert result.parity["targets_max_abs_diff"] <= 1e-4
    pol = npp.NumpyPolicy.load(out)
    assert pol.meta["backend"] == "onnx"
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=3, steps=8)
    want = _teacher_forced(policy_lib.load(run), observations)
    np.testing.assert_allclose(_teacher_forced(pol, observations), want, rtol=0, atol=1e-4)
    # one flipped byte inside the weights: refused
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0x01
    (tmp_path / "tampered.onnx").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="tampered.onnx: (content hash mismatch|not a readable)"):
        npp.NumpyPolicy.load(tmp_path / "tampered.onnx")


def test_resizing_policy_matches_jax_up_to_the_resize_rounding(tiny_checkpoint, train_dataset):
    """A model trained at another size than the cameras': the numpy policy resizes where the
    JAX policy does. The resize alone differs between numpy and XLA by at most one uint8 level
    on a few pixels (float32 sums round differently near .5); given the same resized images,
    the targets agree within TOL."""
    from jaxact import transforms

    base = policy_lib.load(tiny_checkpoint("eps"))
    size = [16, 16]  # small_cnn params do not depend on the image size
    resizing = policy_lib.from_checkpoint(base.params["model"], {**base.meta, "image_shape": size})
    weights = ex.inference_weights(resizing.params["model"], resizing.core.act_cfg, size)
    pol = npp.NumpyPolicy.from_weights(weights, ex.policy_metadata(resizing, "npz"))
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=2, steps=8)
    flips = []
    for o in observations:
        checked = pol.check_obs(o)
        ours = pol.model_inputs({"s0": checked["state"], "ft0": checked["ft"]}, checked)["images"]
        theirs = np.asarray(resizing.core.model_inputs(resizing.params, resizing.init(o), o)["images"])
        assert ours.shape == (3, 16, 16, 3) and np.abs(ours.astype(int) - theirs).max() <= 1
        flips.append(np.mean(ours != theirs))
    assert np.mean(flips) < 2e-3
    # the JAX policy at the model's size, fed the numpy-resized images: the same targets
    same_size = policy_lib.from_checkpoint(
        base.params["model"], {**base.meta, "image_shape": size,
                               "data": {**base.meta["data"], "image_shape": size}})
    resized = [{**o, "images": {c: transforms.resize_images(im, size, np)
                                for c, im in o["images"].items()}} for o in observations]
    np.testing.assert_allclose(_teacher_forced(pol, observations),
                               _teacher_forced(same_size, resized), rtol=0, atol=TOL)
