"""Export a trained checkpoint for the robot's computer: `python -m jaxact.export`.

    python -m jaxact.export --checkpoint runs/quickstart [--step N] [--exec ensemble|chunk:K] \
        --out policy.npz [--format npz|onnx]

npz: the float32 weights `jaxact.numpy_policy.forward` reads (the Flax params flattened to
"module/sub/param" keys, the CVAE encoder's left out, plus the constant tables the JAX model
builds at trace time, computed here by the JAX model's own functions) and the metadata that
defines the policy as a JSON string, loadable with `np.load(..., allow_pickle=False)`.
onnx: the network traced by jax2onnx (XLA attention path, weights baked in), the same metadata
in the model's metadata_props. Both carry a content hash, and both run through
`jaxact.numpy_policy.NumpyPolicy`, which keeps the pre/post-processing outside the network.

Before writing, the export measures its parity: the exported policy and the JAX policy act on
the same random observations and their targets (and raw network chunks) are compared.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from jaxact._files import atomic_write
from jaxact.checkpoint import bfloat16_bits, flatten_params
from jaxact.models import ACT, ACTConfig, backbone_features
from jaxact.models.backbones import interpolate_positions
from jaxact.models.layers import sinusoidal_2d
from jaxact.numpy_policy import (FLOAT32_FORMAT_VERSION, FORMAT_NAME, FORMAT_VERSION, HASH_KEY,
                                 IMAGE_POSITIONS_KEY, META_KEY, ONNX_HASH_KEY,
                                 ONNX_HASH_PLACEHOLDER, ONNX_META_KEY, VIT_POSITIONS_KEY,
                                 WEIGHT_DTYPES, NumpyPolicy, content_hash)

# Params that only the CVAE encoder (training) reads.
TRAINING_ONLY_PREFIXES = ("cvae_", "latent_head")
FORMATS = ("npz", "onnx")
DEFAULT_MAX_PARITY = 1e-4  # refuse to write an export whose targets differ more than this
PARITY_STEPS = 8


# ------------------------------------------------------------------------------------ weights

def feature_shape(cfg: ACTConfig, params, image_size: tuple[int, int]) -> tuple[int, int, int]:
    """(h, w, C) of the backbone's feature map for images of `image_size` (H, W)."""
    h, w = (int(v) for v in image_size)
    images = jax.ShapeDtypeStruct((1, cfg.n_cameras, h, w, 3), jnp.uint8)
    out = jax.eval_shape(lambda p, im: backbone_features(cfg, p, im), params, images)
    return tuple(int(v) for v in out.shape[2:])


def inference_weights(params, cfg: ACTConfig, image_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The weights `numpy_policy.forward` reads for images of `image_size` (H, W)."""
    flat = {k: v for k, v in flatten_params(params).items()
            if not k.startswith(TRAINING_ONLY_PREFIXES)}
    fh, fw, _ = feature_shape(cfg, params, image_size)
    flat[IMAGE_POSITIONS_KEY] = np.asarray(sinusoidal_2d(fh, fw, cfg.hidden), np.float32)
    if cfg.backbone == "vit_s14":
        pos = params["backbone"]["embeddings"]["position_embeddings"]
        with jax.default_matmul_precision("highest"):
            table = interpolate_positions(jnp.asarray(pos, jnp.float32), fh, fw)
        flat[VIT_POSITIONS_KEY] = np.asarray(table, np.float32)
    return flat


def export_config(cfg: ACTConfig) -> ACTConfig:
    """The config the exports compute in: float32 (a bf16-trained model runs in fp32 on the
    robot; its float32 master weights are what was saved)."""
    return dataclasses.replace(cfg, dtype="float32")


# -------------------------------------------------------------------------------------- ONNX

@contextlib.contextmanager
def _onnx_tracing():
    """What tracing for jax2onnx needs:
    - XLA's attention (no cuDNN kernel: ONNX has no such op) and flax's max-pool (ONNX's
      MaxPool, not the slices path's custom gradient), through the model's speed-path switch
      where this jaxact has one;
    - jax2onnx 0.17's flax.linen max_pool patch takes window_shape/strides as keywords only,
      while flax's own signature (and backbones.ResNet18) passes them positionally: the
      ResNet18 trace failed with "patched_max_pool() takes 1 positional argument but 3
      positional arguments ... were given". Wrapped here so positional calls reach it as
      keywords. (Calling nn.max_pool with keywords in backbones.py would make this moot.)
    """
    from jaxact.models import layers

    with contextlib.ExitStack() as stack:
        speed_paths = getattr(layers, "speed_paths", None)
        if speed_paths is not None:
            stack.enter_context(speed_paths(attention="xla", max_pool="reduce_window"))
        try:
            from jax2onnx.plugins.flax.linen.max_pool import MaxPoolPlugin
        except ImportError:
            MaxPoolPlugin = None
        saved = MaxPoolPlugin.__dict__.get("_make_patch") if MaxPoolPlugin is not None else None
        if saved is not None:
            make = saved.__func__

            def _make_patch(cls, orig):
                inner = make(cls, orig)

                def max_pool(x, window_shape, strides=None, padding="VALID"):
                    return inner(x, window_shape=window_shape, strides=strides, padding=padding)

                return max_pool

            MaxPoolPlugin._make_patch = classmethod(_make_patch)
            stack.callback(setattr, MaxPoolPlugin, "_make_patch", saved)
        yield


def to_onnx(params, cfg: ACTConfig, image_size: tuple[int, int], batch: int = 1):
    """The network as an onnx.ModelProto, weights baked in: inputs "state" (B, state_dim)
    and "ft" (B, ft_dim) normalized float32, "images" (B, n_cam, H, W, 3) uint8 at the model
    size; output "actions" (B, chunk, action_dim), the normalized chunk."""
    import jax2onnx  # the `export` extra

    cfg = export_config(cfg)
    h, w = (int(v) for v in image_size)
    params = jax.tree_util.tree_map(jnp.asarray, params)

    def network(state, ft, images):
        batch_ = {"state": state, "ft": ft, "images": images}
        return ACT(cfg).apply({"params": params}, batch_, train=False)[0]

    specs = [jax.ShapeDtypeStruct((batch, cfg.state_dim), jnp.float32),
             jax.ShapeDtypeStruct((batch, cfg.ft_dim), jnp.float32),
             jax.ShapeDtypeStruct((batch, cfg.n_cameras, h, w, 3), jnp.uint8)]
    with _onnx_tracing():
        return jax2onnx.to_onnx(network, specs, model_name="jaxact_act",
                                input_names=["state", "ft", "images"], output_names=["actions"])


def onnx_bytes(model, meta: Mapping[str, Any]) -> bytes:
    """The serialized model with the metadata and its content hash in metadata_props."""
    import onnx

    meta_text = json.dumps(meta, sort_keys=True)
    model = onnx.ModelProto.FromString(model.SerializeToString())  # leave the caller's alone
    onnx.helper.set_model_props(model, {ONNX_META_KEY: meta_text,
                                        ONNX_HASH_KEY: ONNX_HASH_PLACEHOLDER})
    raw = model.SerializeToString()
    if raw.count(ONNX_HASH_PLACEHOLDER.encode()) != 1:
        raise RuntimeError("ONNX export: the hash placeholder is not unique in the model bytes")
    digest = hashlib.sha256(raw).hexdigest()
    out = raw.replace(ONNX_HASH_PLACEHOLDER.encode(), digest.encode())
    if out.count(digest.encode()) != 1:
        raise RuntimeError("ONNX export: the content hash is not unique in the model bytes")
    return out


# --------------------------------------------------------------------------------- metadata

def policy_metadata(policy, backend: str) -> dict[str, Any]:
    """Everything that defines an exported policy besides its weights (JSON-able)."""
    core = policy.core
    cfg = export_config(core.act_cfg)
    return {
        "format": FORMAT_NAME,
        "format_version": FLOAT32_FORMAT_VERSION,
        "backend": backend,
        "act_config": dataclasses.asdict(cfg),
        "trained_dtype": core.act_cfg.dtype,
        # spec (joint names + limits, rail dims, cameras, fps), encoding, rail dims, norm mode,
        # statistics, the model's image size
        "chain": policy.chain.to_meta(),
        "input_image_shape": list(core.input_image_shape),
        "cameras": list(core.spec.cameras),
        "envelope": policy.envelope.to_dict(),
        "exec": core.mode.to_dict(),
        "chunk": cfg.chunk,
        "fps": core.spec.fps,
        # the checkpoint's schema: what its encoding meant (encodings.MEANING_SINCE)
        "checkpoint_schema": int(policy.meta.get("schema_version", 1)),
        "source": {"checkpoint": str(policy.source), "step": policy.step_number,
                   "jaxact_version": jaxact.__version__},
    }


# ----------------------------------------------------------------------------------- parity

def random_observations(policy, steps: int = PARITY_STEPS, seed: int = 0) -> list[dict]:
    """One random episode's observations: a start inside the joint limits, small moves
    (a fraction of the envelope's max distance per step), random F/T and images."""
    rng = np.random.default_rng(seed)
    env = policy.envelope
    lo = np.where(np.isfinite(env.lower), env.lower, -1.0).astype(np.float64)
    hi = np.where(np.isfinite(env.upper), env.upper, 1.0).astype(np.float64)
    state = rng.uniform(lo, hi)
    h, w = policy.core.input_image_shape
    out = []
    for _ in range(steps):
        out.append({
            "state": state.astype(np.float32),
            "ft": (rng.standard_normal(policy.core.spec.ft_dim) * 2.0).astype(np.float32),
            "images": {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
                       for c in policy.cameras},
        })
        state = np.clip(state + rng.standard_normal(state.shape) * 0.3 * env.max_delta, lo, hi)
    return out


def measure_parity(jax_policy, exported: NumpyPolicy, observations) -> dict[str, Any]:
    """Max |exported - JAX| over an episode of targets, and over the first query's network
    chunk (normalized)."""
    jax_policy.reset()
    exported.reset()
    diffs = [float(np.max(np.abs(exported.act(o) - jax_policy.act(o)))) for o in observations]
    obs = exported.check_obs(observations[0])
    carry = {"s0": obs["state"], "ft0": obs["ft"]}
    inputs = exported.model_inputs(carry, obs)
    want = jax.jit(jax_policy.core.forward)(jax_policy.params["model"], inputs)
    chunk = float(np.max(np.abs(np.asarray(exported.network(inputs)) - np.asarray(want))))
    jax_policy.reset()
    exported.reset()
    return {"observations": len(observations), "targets_max_abs_diff": max(diffs),
            "chunk_max_abs_diff": chunk, "exec": exported.mode.name,
            "reference": "jaxact.policy on " + jax.default_backend()}


def _parity_reference(policy):
    """The JAX policy computing in float32 (what the export computes in)."""
    from jaxact.policy import Policy

    cfg = export_config(policy.core.act_cfg)
    if cfg == policy.core.act_cfg:
        return policy
    core = dataclasses.replace(policy.core, act_cfg=cfg)
    return Policy(core, policy.params, policy.meta, policy.step_number, policy.source)


# ------------------------------------------------------------------------------------ writing

# Computed tables, not trained weights: kept float32 in a bfloat16 export (they are not
# bfloat16 values, and the JAX policy computes them in float32).
_FLOAT32_TABLES = (IMAGE_POSITIONS_KEY, VIT_POSITIONS_KEY)


def round_params_to_bfloat16(params):
    """The float leaves of a network's param tree rounded to the nearest bfloat16, kept as
    float32: the network a bfloat16 export computes (its JAX reference for the parity check)."""
    def rnd(x):
        x = jnp.asarray(x)
        return x.astype(jnp.bfloat16).astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(rnd, params)


def write_npz(path: Path, weights: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    meta_text = json.dumps(meta, sort_keys=True)
    bad = [k for k in weights if k in (META_KEY, HASH_KEY)]
    if bad:
        raise ValueError(f"weights use reserved names {bad}")
    arrays = {k: np.ascontiguousarray(v, np.float32) for k, v in weights.items()}
    if meta.get("weights_dtype") == "bfloat16":  # the bit patterns (exact: already rounded)
        arrays = {k: v if k in _FLOAT32_TABLES
                  else bfloat16_bits(v)
                  for k, v in arrays.items()}
    digest = content_hash(arrays, meta_text)
    atomic_write(path, lambda f: np.savez(f, **arrays, **{META_KEY: np.array(meta_text),
                                                           HASH_KEY: np.array(digest)}))


@dataclasses.dataclass
class ExportResult:
    path: Path
    format: str
    bytes: int
    parity: dict
    step: int | None


def export(checkpoint: str | Path, out: str | Path, step: int | None = None,
           exec: str = "ensemble", format: str = "npz",
           max_parity: float = DEFAULT_MAX_PARITY, weights_dtype: str = "float32") -> ExportResult:
    """Export a checkpoint's policy to `out`; refuses (ValueError, nothing written) when the
    measured parity is worse than `max_parity`. `weights_dtype` "bfloat16" (npz only) stores
    the network's weights rounded to bfloat16, half the size; the parity is then measured
    against the JAX policy on the same rounded weights, and the rounding's own effect on the
    targets is recorded beside it (`parity["bfloat16_rounding_targets_max_abs_diff"]`)."""
    from jaxact import policy as policy_lib

    if format not in FORMATS:
        raise ValueError(f"export format {format!r}: expected one of {list(FORMATS)}")
    if weights_dtype not in WEIGHT_DTYPES:
        raise ValueError(f"weights dtype {weights_dtype!r}: expected one of {list(WEIGHT_DTYPES)}")
    if weights_dtype != "float32" and format != "npz":
        raise ValueError(f"{weights_dtype} weights are written for npz exports only, not {format}")
    out = Path(out)
    if not out.parent.is_dir():
        raise ValueError(f"{out.parent}: the output's directory does not exist")
    if out.is_dir():
        raise ValueError(f"{out}: is a directory (expected the export's file name, e.g. "
                         f"{out / ('policy.' + format)})")
    if (format == "onnx") != (out.suffix == ".onnx"):
        raise ValueError(f"{out}: an {format} export " + (
            "must end in .onnx (NumpyPolicy.load tells ONNX files by that suffix)"
            if format == "onnx" else "must not end in .onnx (that suffix means ONNX)"))
    if not max_parity > 0:  # NaN included
        raise ValueError(f"max_parity {max_parity}: expected a number > 0")
    pol = policy_lib.load(checkpoint, step=step, exec=exec)
    ref = _parity_reference(pol)
    cfg = export_config(pol.core.act_cfg)
    meta = policy_metadata(pol, format)
    observations = random_observations(pol)
    unrounded = None
    if weights_dtype == "bfloat16":
        unrounded = ref
        params = {**pol.params, "model": round_params_to_bfloat16(pol.params["model"])}
        pol = policy_lib.Policy(pol.core, params, pol.meta, pol.step_number, pol.source)
        ref = _parity_reference(pol)
        meta.update(format_version=FORMAT_VERSION, weights_dtype="bfloat16")
    with jax.default_matmul_precision("highest"):
        if format == "npz":
            weights = inference_weights(pol.params["model"], cfg, pol.core.image_shape)
            exported = NumpyPolicy.from_weights(weights, meta, str(out))
        else:
            model = to_onnx(pol.params["model"], cfg, pol.core.image_shape)
            exported = NumpyPolicy.from_onnx(onnx_bytes(model, meta), str(out))
        parity = measure_parity(ref, exported, observations)
        if unrounded is not None:
            parity["bfloat16_rounding_targets_max_abs_diff"] = measure_parity(
                unrounded, exported, observations)["targets_max_abs_diff"]
    if not parity["targets_max_abs_diff"] <= max_parity:
        raise ValueError(f"{out}: not written: the {format} policy's targets differ from the JAX "
                         f"policy's by {parity['targets_max_abs_diff']:.3g} (> {max_parity:g})")
    meta["parity"] = parity
    if format == "npz":
        write_npz(out, weights, meta)
    else:
        data = onnx_bytes(model, meta)
        atomic_write(out, lambda f: f.write(data))
    return ExportResult(out, format, out.stat().st_size, parity, pol.step_number)


# ---------------------------------------------------------------------------------------- CLI

class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxact.export",
                description="Export a trained checkpoint as a numpy-only (npz) or ONNX policy.")
    p.add_argument("--checkpoint", required=True,
                   help="run directory (or its checkpoints/ or checkpoints/<step>), or a "
                        "weights file (python -m jaxact.checkpoint weights)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    p.add_argument("--exec", default="ensemble", help="ensemble | chunk:K (default: ensemble)")
    p.add_argument("--out", required=True, help="output file, e.g. policy.npz or policy.onnx")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="npz (numpy alone) or onnx (onnxruntime); default: from --out's suffix, "
                        "else npz")
    p.add_argument("--weights-dtype", choices=WEIGHT_DTYPES, default="float32",
                   help="npz storage of the weights: float32, or bfloat16 (half the size; the "
                        "policy computes in float32 on the rounded weights)")
    p.add_argument("--max-parity", type=float, default=DEFAULT_MAX_PARITY,
                   help="refuse to write when the targets differ from the JAX policy's by more "
                        f"(default {DEFAULT_MAX_PARITY:g})")
    return p


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not args.max_parity > 0:  # NaN included
        parser.error(f"argument --max-parity: {args.max_parity}: expected a number > 0")
    if args.format and (args.format == "onnx") != str(args.out).endswith(".onnx"):
        parser.error(f"--format {args.format} with --out {args.out}: ONNX exports end in .onnx "
                     "and only they do (NumpyPolicy.load tells them by that suffix)")
    fmt = args.format or ("onnx" if str(args.out).endswith(".onnx") else "npz")
    try:
        result = export(args.checkpoint, args.out, args.step, args.exec, fmt, args.max_parity,
                        args.weights_dtype)
    except ValueError as e:  # a wrong path, step, exec mode, checkpoint, or parity refusal
        print(f"python -m jaxact.export: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"python -m jaxact.export: error: {e} (pip install 'jaxact[export]')",
              file=sys.stderr)
        return 2
    par = result.parity
    print(f"wrote {result.path} ({result.format}, {result.bytes / 1e6:.2f} MB, step "
          f"{result.step}, exec {par['exec']})")
    print(f"parity vs the JAX policy over {par['observations']} random observations: targets "
          f"max |diff| {par['targets_max_abs_diff']:.2e}, network chunk max |diff| "
          f"{par['chunk_max_abs_diff']:.2e}")
    if "bfloat16_rounding_targets_max_abs_diff" in par:
        print(f"bfloat16 weights: targets max |diff| "
              f"{par['bfloat16_rounding_targets_max_abs_diff']:.2e} from the float32 policy's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
