"""Training throughput of jaxact's ACT: samples/s and model FLOP utilisation (MFU).

    python benchmarks/train_throughput.py                 # GPU: paper + sim configs
    python benchmarks/train_throughput.py --quick         # CPU-sized smoke figures

What is timed: the jitted train step of `jaxact.train` (forward + backward + AdamW, the same
function `python -m jaxact.train` runs), on device-resident random batches of the configured
shape (the data pipeline is not in the loop), sharded over every local device. Each variant is
compiled, warmed up, then timed over --steps steps (block_until_ready on the last one).

FLOPs (model FLOPs, `gflops_per_step`): every dot_general and convolution in the jaxpr of the
step (forward, backward and optimizer as traced, so a frozen backbone's missing backward is not
counted), at 2 FLOPs per multiply-add, attention counted on its XLA path (the two einsums
forward, four backward) whichever kernel runs. A count over the traced program: the same on
every backend and jax version (the lowered module's `cost_analysis()`, used before, came back
NaN on the GPU image with jax 0.11.2), so `--flops-only` counts the GPU configs on a CPU. XLA's
own count of the lowered module is kept beside it where the backend gives one
(`hlo_gflops_per_step`: it also counts elementwise ops, one FLOP per element).
MFU = model FLOPs per step / step time / peak. Peaks default to the H100 SXM dense figures:
989 TFLOP/s bf16 (tensor cores), 494 TF32 (tensor cores: XLA's default precision for float32
dots and convolutions on the GPU, `--precision tf32`), 67 FP32 (no tensor cores: `--precision
fp32`, matmul precision "highest") — override with --peak-bf16/--peak-tf32/--peak-fp32.
On CPU no peak is assumed (MFU is printed only when --peak-* is given).

Memory: `peak_gib` is the device's `memory_stats()["peak_bytes_in_use"]` after the timed steps
(the process's peak: the step's temporaries plus the state, batch and XLA's scratch);
`compiled_temp_gib` the compiled step's own temporary buffers (memory_analysis).

Speed paths (issue 15): `--baseline` traces the step on the paths the model had before issue 15
(XLA attention with boolean masks, flax's per-element threefry dropout; JAXACT_ATTENTION=xla
JAXACT_DROPOUT=flax), so before and after run in one device call; the rows say which paths ran.

Feature cache (--cache-backbone-features in train.py): for the frozen ViT variants the step is
also timed with precomputed backbone features as input, plus the one-off cost of computing
the features of one batch of frames; the speedup is images-step time / features-step time.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from jaxact._cli import OneLineParser
from jaxact._files import atomic_write_json
from jaxact.config import TrainConfig, preset
from jaxact.models import layers
from jaxact.models.act import backbone_features, init_params
from jaxact.train import Feeder, make_loss_fn, make_train_step, resize_images, step_key

# The pre-issue-15 step (JAXACT_MAX_POOL=slices is a candidate fast path, off by default).
BASELINE_ENV = {"JAXACT_ATTENTION": "xla", "JAXACT_DROPOUT": "flax",
                "JAXACT_MAX_POOL": "reduce_window"}


def variants(quick: bool, which: str):
    """(name, TrainConfig, n_cameras, image (H, W))."""
    out = []
    if quick:
        base = dict(hidden=64, ff=128, heads=4, enc_layers=1, dec_layers=2, cvae_layers=1,
                    chunk=16, latent=16, dropout=0.0, batch_size=8)
        if which in ("all", "paper"):
            out += [
                ("quick-paper-vit_s14-frozen", preset("paper", **base), 3, (56, 56)),
                ("quick-paper-resnet18", preset("paper", **base, backbone="resnet18",
                                                freeze_backbone=False, image_size=0), 3, (64, 64)),
            ]
        if which in ("all", "sim"):
            out.append(("quick-sim-small_cnn", preset("quickstart", **base), 3, (32, 32)))
        return out
    if which in ("all", "paper"):
        paper = dict(batch_size=128)
        out += [
            ("paper-vit_s14-frozen", preset("paper", **paper), 3, (224, 224)),
            ("paper-resnet18", preset("paper", **paper, backbone="resnet18",
                                      freeze_backbone=False, image_size=0), 3, (224, 224)),
        ]
    if which in ("all", "sim"):
        out.append(("sim-resnet18", preset("sim", batch_size=128), 3, (96, 96)))
        # the max-pool-free ResNet18 (output stride 16): what its finer grid costs per step
        out.append(("sim-s16-resnet18", preset("sim", batch_size=128, backbone="resnet18_s16"),
                    3, (96, 96)))
    return out


# Variants timed only when --variant asks for them (a plain `--config sim` run, e.g.
# device_run.sh's t15_*_sim entries, keeps timing the preset itself).
OPT_IN = ("sim-s16-resnet18",)


def select_variants(rows: list, wanted: str | None) -> list:
    """The variant named `wanted` exactly, else those whose name contains it, OPT_IN's only
    where nothing else does (`resnet18` picks paper-resnet18 and sim-resnet18, not
    sim-s16-resnet18; `s16` picks that one); none named: every variant but OPT_IN's. A `wanted`
    that matches nothing is a ValueError listing the names."""
    if not wanted:
        return [r for r in rows if r[0] not in OPT_IN]
    exact = [r for r in rows if r[0] == wanted]
    sub = [r for r in rows if wanted in r[0]]
    picked = exact or [r for r in sub if r[0] not in OPT_IN] or sub
    if not picked:
        raise ValueError(f"--variant {wanted!r} matches none of {[r[0] for r in rows]}")
    return picked


def random_batch(cfg: TrainConfig, n_cam: int, hw, seed=0):
    r = np.random.default_rng(seed)
    b = cfg.batch_size
    return {
        "images": r.integers(0, 256, (b, n_cam, *hw, 3), dtype=np.uint8),
        "state": r.standard_normal((b, 10)).astype(np.float32),
        "ft": r.standard_normal((b, 6)).astype(np.float32),
        "actions": r.standard_normal((b, cfg.chunk, 10)).astype(np.float32),
        "action_mask": np.ones((b, cfg.chunk), bool),
    }


def time_step(step_fn, state, batch, rng, steps: int, warmup: int):
    """Compile, warm up, time `steps` steps. Returns (seconds per step, XLA's FLOP counts, compile
    seconds, state, compiled, the loss of every timed step)."""
    lr = np.float32(1e-4)
    t0 = time.perf_counter()
    lowered = step_fn.lower(state, batch, rng, lr)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    flops = {"hlo": _xla_flops(lowered), "xla_compiled": _xla_flops(compiled)}
    for _ in range(warmup):
        state, m = step_fn(state, batch, rng, lr)
    jax.block_until_ready(m)
    losses = []
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step_fn(state, batch, rng, lr)
        losses.append(m["loss"])  # a device scalar: no sync inside the timed loop
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / steps
    return dt, flops, compile_s, state, compiled, [float(x) for x in jax.device_get(losses)]


def _xla_flops(stage) -> float | None:
    """XLA's FLOP count of a lowered/compiled stage, None where the backend gives none (jax
    0.11.2's GPU image: NaN or no cost analysis)."""
    try:
        cost = stage.cost_analysis()
    except Exception:  # noqa: BLE001  (backends without a cost model raise various errors)
        return None
    cost = cost[0] if isinstance(cost, (list, tuple)) and cost else cost
    value = float(cost.get("flops", float("nan"))) if cost else float("nan")
    return value if math.isfinite(value) and value > 0 else None


def _sub_jaxprs(value):
    if hasattr(value, "jaxpr") and hasattr(value, "consts"):  # ClosedJaxpr
        yield value.jaxpr
    elif hasattr(value, "eqns") and hasattr(value, "outvars"):  # Jaxpr
        yield value
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _sub_jaxprs(v)


def _valid_taps(n_in: int, n_out: int, window: int, stride: int, pad_lo: int, lhs_dil: int,
                rhs_dil: int) -> int:
    """(output position, window tap) pairs of one spatial dim that read a real input element
    (not padding, not a zero inserted by lhs dilation) -- what XLA's cost analysis counts."""
    span = (n_in - 1) * lhs_dil + 1
    count = 0
    for k in range(window):
        # i = o * stride + k * rhs_dil - pad_lo must be in [0, span) and a multiple of lhs_dil
        for o in range(n_out):
            i = o * stride + k * rhs_dil - pad_lo
            count += 0 <= i < span and i % lhs_dil == 0
    return count


def _conv_flops(eqn) -> float:
    p = eqn.params
    lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    out = eqn.outvars[0].aval.shape
    dn = p["dimension_numbers"]
    n_sp = len(dn.lhs_spec) - 2
    taps = 1
    for d in range(n_sp):
        taps *= _valid_taps(lhs[dn.lhs_spec[2 + d]], out[dn.out_spec[2 + d]],
                            rhs[dn.rhs_spec[2 + d]], p["window_strides"][d],
                            p["padding"][d][0], (p["lhs_dilation"] or (1,) * n_sp)[d],
                            (p["rhs_dilation"] or (1,) * n_sp)[d])
    return 2.0 * out[dn.out_spec[0]] * out[dn.out_spec[1]] * rhs[dn.rhs_spec[1]] * taps


def jaxpr_flops(jaxpr) -> float:
    """FLOPs of the dots and convolutions of a jaxpr, 2 per multiply-add, sub-jaxprs included
    (pjit, custom_jvp/vjp calls, remat; a scan's body times its length; the costlier branch of
    a cond; a while body once). A convolution counts the multiply-adds on real inputs only:
    taps on padding, or on the zeros an input-gradient convolution's lhs dilation inserts, are
    not work (XLA's cost analysis counts them the same way)."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            out = eqn.outvars[0].aval.shape
            total += 2.0 * math.prod(out) * math.prod(lhs[d] for d in lc)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        subs = [j for v in eqn.params.values() for j in _sub_jaxprs(v)]
        if not subs:
            continue
        counts = [jaxpr_flops(j) for j in subs]
        if name == "cond":
            total += max(counts)
        elif name == "scan":
            total += eqn.params["length"] * sum(counts)
        else:
            total += sum(counts)
    return total


def step_flops(step_fn, state, batch, rng) -> float:
    """Model FLOPs of one train step (`jaxpr_flops` of its jaxpr), traced afresh with attention
    on the XLA path so the fused cuDNN kernel's work is counted too (its custom call is opaque
    to the jaxpr). Abstract values only: nothing runs."""
    fn = getattr(step_fn, "__wrapped__", step_fn)  # the jitted function's Python body
    avals = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype),
                                   (state, batch, rng, np.float32(1e-4)))
    with layers.speed_paths(attention="xla"):
        return jaxpr_flops(_dce(jax.make_jaxpr(fn)(*avals)))


def _dce(closed):
    """The jaxpr without the equations no output needs (what jit's lowering drops too)."""
    try:
        from jax._src.interpreters import partial_eval as pe  # no public DCE

        return pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))[0]
    except Exception:  # noqa: BLE001  (a jax without it: count the jaxpr as traced)
        return closed


def _mean_ms(fn, *a, steps: int):
    jax.block_until_ready(fn(*a))  # compile + warm
    t0 = time.perf_counter()
    for _ in range(steps):
        out = fn(*a)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / steps * 1e3


def _features_fn(cfg: TrainConfig, act_cfg):
    """Jitted (params, images) -> backbone features, as the feature cache computes them."""
    return jax.jit(lambda p, im: backbone_features(act_cfg, p, resize_images(im, cfg.image_size)))


def breakdown(cfg: TrainConfig, act_cfg, params, batch, rng, steps: int) -> dict:
    """Where a step's time goes, without a profiler: the same pieces jitted on their own.

    backbone_fwd: image features of the batch; backbone_fwd_bwd: plus their gradient w.r.t. the
    backbone's params (skipped for a frozen backbone); loss_and_grad: the training loss
    (`jaxact.train.make_loss_fn`) forward + backward, no optimizer. The full step minus
    loss_and_grad is the optimizer update, the clipping and the finite-guard; loss_and_grad
    minus backbone_fwd_bwd is the transformer and the loss.
    """
    images = batch["images"]
    feats = _features_fn(cfg, act_cfg)
    out = {"backbone_fwd_ms": _mean_ms(feats, params, images, steps=steps)}
    if not cfg.freeze_backbone:
        def feat_loss(p):
            return jnp.sum(feats(p, images).astype(jnp.float32))
        out["backbone_fwd_bwd_ms"] = _mean_ms(jax.jit(jax.grad(feat_loss)), params, steps=steps)
    loss_fn = make_loss_fn(act_cfg, cfg.kl_weight, cfg.image_size)
    grad_fn = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    out["loss_and_grad_ms"] = _mean_ms(grad_fn, params, batch, rng, steps=steps)
    return out


def _memory() -> dict:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return {"peak_gib": peak / 2**30 if peak else None}


def _compiled_temp_gib(compiled) -> float | None:
    try:
        return compiled.memory_analysis().temp_size_in_bytes / 2**30
    except Exception:  # noqa: BLE001  (not every backend reports it)
        return None


def paths_of(act_cfg) -> dict:
    """The attention/dropout/max-pool paths a step of this config traces on now (attention per
    width; the max-pool where the backbone has one)."""
    dt = act_cfg.compute_dtype
    out = {"transformer_attention": layers.attention_path(dt, act_cfg.hidden // act_cfg.heads),
           "dropout": layers.dropout_path()}
    if act_cfg.backbone == "resnet18":
        out["max_pool"] = layers.max_pool_path()
    if act_cfg.backbone == "vit_s14":
        out["vit_attention"] = layers.attention_path(dt, 384 // 6)
    return out


def bench_one(name, cfg: TrainConfig, n_cam, hw, precision, args):
    cfg = dataclasses.replace(cfg, precision=precision,
                              image_size=cfg.image_size if cfg.image_size else 0)
    if cfg.image_size and tuple(hw) != (cfg.image_size, cfg.image_size):
        cfg = dataclasses.replace(cfg, image_size=hw[0])
    act_cfg = cfg.act_config(n_cam)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
    feed = Feeder(mesh, cfg.batch_size)
    step_fn, optimizer = make_train_step(*step_key(cfg, act_cfg))
    params = init_params(act_cfg, cfg.seed, hw)  # random weights: timing only
    state = {"step": jnp.zeros((), jnp.int32), "params": params,
             "opt_state": optimizer(params).init(params)}
    state = jax.device_put(state, feed.replicated)
    rng = jax.device_put(jax.random.PRNGKey(0), feed.replicated)
    host = random_batch(cfg, n_cam, hw)
    batch = feed(host)
    peak = {"fp32": args.peak_fp32, "tf32": args.peak_tf32, "bf16": args.peak_bf16}[precision]
    head = {"variant": name, "precision": precision, "baseline": bool(args.baseline),
            "paths": paths_of(act_cfg), "matmul_precision": act_cfg.matmul_precision,
            "global_batch": cfg.batch_size, "image": list(hw)}
    if args.flops_only:
        return {**head, **_flops_row(cfg, step_fn, state, batch, rng, feed, act_cfg)}
    if args.compile_only:  # the warm phase: fill the persistent compilation cache, run nothing
        t0 = time.perf_counter()
        step_fn.lower(state, batch, rng, np.float32(1e-4)).compile()
        out = {**head, "compile_s": time.perf_counter() - t0}
        if cfg.freeze_backbone and not args.no_cache:
            fbatch = _feature_batch(cfg, act_cfg, state, batch, feed)
            step_fn.lower(state, fbatch, rng, np.float32(1e-4)).compile()
            _features_fn(cfg, act_cfg).lower(state["params"], batch["images"]).compile()
        return out
    flops = step_flops(step_fn, state, batch, rng)
    dt, fl, compile_s, state, compiled, losses = time_step(step_fn, state, batch, rng,
                                                           args.steps, args.warmup)
    row = {
        **head, "backbone": cfg.backbone,
        "frozen_backbone": cfg.freeze_backbone,
        "cameras": n_cam, "hidden": cfg.hidden, "ff": cfg.ff,
        "heads": cfg.heads, "enc_layers": cfg.enc_layers, "dec_layers": cfg.dec_layers,
        "cvae_layers": cfg.cvae_layers, "chunk": cfg.chunk, "latent": cfg.latent,
        "dropout": cfg.dropout, "devices": len(jax.devices()),
        "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
        "steps": args.steps, "step_ms": dt * 1e3, "samples_per_s": cfg.batch_size / dt,
        "gflops_per_step": flops / 1e9,
        "hlo_gflops_per_step": fl["hlo"] / 1e9 if fl["hlo"] else None,
        "xla_compiled_gflops_per_step": fl["xla_compiled"] / 1e9 if fl["xla_compiled"] else None,
        "achieved_tflops": flops / dt / 1e12,
        "mfu": (flops / dt / (peak * 1e12 * len(jax.devices()))) if peak else None,
        "peak_tflops_per_device": peak, "compile_s": compile_s,
        **_memory(), "compiled_temp_gib": _compiled_temp_gib(compiled),
        "cudnn_fallbacks": layers.cudnn_fallbacks(), "losses": losses,
    }
    if args.profile:
        from profile_summary import profile
        holder = {"state": state}  # the step donates its state: thread it through the calls
        lr = np.float32(1e-4)

        def one_step():
            holder["state"], m = step_fn(holder["state"], batch, rng, lr)
            return m

        tag = "base" if args.baseline else "fast"
        row["profile"] = profile(one_step, f"{args.profile}/{name}_{precision}_{tag}", title=
                                 f"{name} {precision} {tag}", hlo_text=compiled.as_text(),
                                 top=args.profile_top)
        row["profile"] = {k: row["profile"][k] for k in ("by_primitive", "by_scope", "rows",
                                                         "total_us", "repeats")}
        state = holder["state"]
    if args.breakdown:
        row.update(breakdown(cfg, act_cfg, state["params"], batch, rng, args.steps))
        row["optimizer_and_rest_ms"] = row["step_ms"] - row["loss_and_grad_ms"]
    if cfg.freeze_backbone and not args.no_cache:
        feat_fn = _features_fn(cfg, act_cfg)
        t0 = time.perf_counter()
        feats = jax.block_until_ready(feat_fn(state["params"], batch["images"]))
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.steps):
            feats = feat_fn(state["params"], batch["images"])
        jax.block_until_ready(feats)
        feat_dt = (time.perf_counter() - t0) / args.steps
        fbatch = {k: v for k, v in batch.items() if k != "images"}
        fbatch["features"] = jax.device_put(feats, feed.sharding)
        cached_flops = step_flops(step_fn, state, fbatch, rng)
        dt_c, _, _, _, _, _ = time_step(step_fn, state, fbatch, rng, args.steps, args.warmup)
        row.update({
            "cached_step_ms": dt_c * 1e3, "cached_samples_per_s": cfg.batch_size / dt_c,
            "cached_gflops_per_step": cached_flops / 1e9, "cache_speedup": dt / dt_c,
            "cached_mfu": (cached_flops / dt_c / (peak * 1e12 * len(jax.devices())))
            if peak else None,
            "feature_compute_ms_per_batch": feat_dt * 1e3,
            "feature_first_call_s": t_first,
            "feature_bytes_per_frame": int(np.prod(feats.shape[1:])) * feats.dtype.itemsize,
            "cached_peak_gib": _memory()["peak_gib"],
        })
    return row


def _feature_batch(cfg, act_cfg, state, batch, feed) -> dict:
    """The batch with zero backbone features of the right shape in place of the images."""
    feats = jax.eval_shape(_features_fn(cfg, act_cfg), state["params"], batch["images"])
    fbatch = {k: v for k, v in batch.items() if k != "images"}
    fbatch["features"] = jax.device_put(jnp.zeros(feats.shape, feats.dtype), feed.sharding)
    return fbatch


def _flops_row(cfg, step_fn, state, batch, rng, feed, act_cfg) -> dict:
    """--flops-only: the model FLOPs of the step (and of the cached-features step), no run;
    XLA's count of the lowered step beside it where the backend has one."""
    lowered = step_fn.lower(state, batch, rng, np.float32(1e-4))
    hlo = _xla_flops(lowered)
    row = {"gflops_per_step": step_flops(step_fn, state, batch, rng) / 1e9,
           "hlo_gflops_per_step": hlo / 1e9 if hlo else None}
    if cfg.freeze_backbone:
        fbatch = _feature_batch(cfg, act_cfg, state, batch, feed)
        row["cached_gflops_per_step"] = step_flops(step_fn, state, fbatch, rng) / 1e9
        with layers.speed_paths(attention="xla"):
            fwd = jax.make_jaxpr(lambda p, im: backbone_features(
                act_cfg, p, resize_images(im, cfg.image_size)))(state["params"], batch["images"])
        row["backbone_fwd_gflops"] = jaxpr_flops(_dce(fwd)) / 1e9
    return row


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized models and images")
    p.add_argument("--config", default="all", choices=("all", "paper", "sim"))
    p.add_argument("--precision", default="all", choices=("all", "fp32", "tf32", "bf16"),
                   help="all = tf32 and bf16 (fp32 = true FP32, slow on the GPU: ask for it)")
    p.add_argument("--baseline", action="store_true",
                   help="the pre-issue-15 paths: " + " ".join(f"{k}={v}" for k, v in
                                                              BASELINE_ENV.items()))
    p.add_argument("--steps", type=int, default=None, help="timed steps (20; quick: 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps after compile (3; quick: 1)")
    p.add_argument("--peak-fp32", type=float, default=None, help="TFLOP/s per device (H100: 67)")
    p.add_argument("--peak-tf32", type=float, default=None, help="TFLOP/s per device (H100: 494)")
    p.add_argument("--peak-bf16", type=float, default=None, help="TFLOP/s per device (H100: 989)")
    p.add_argument("--no-cache", action="store_true", help="skip the feature-cache timing")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    p.add_argument("--flops-only", action="store_true",
                   help="only count each variant's model FLOPs per step (tracing, no compile: "
                        "a CPU can count the GPU configs)")
    p.add_argument("--compile-only", action="store_true",
                   help="only compile each step (fills JAX's persistent cache; runs nothing)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace 3 train steps per variant and print the kernels' time shares")
    p.add_argument("--profile-top", type=int, default=25, help="kernels kept in the profile")
    p.add_argument("--breakdown", action="store_true",
                   help="also time backbone fwd, backbone fwd+bwd and model fwd+bwd on their own")
    p.add_argument("--variant", default=None,
                   help="only the variant of this name, else those whose name contains it "
                        "(e.g. resnet18; the opt-in sim-s16-resnet18 only when named, e.g. s16)")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=None,
                   help="one row per global batch size instead of each variant's own (how "
                        "samples/s grows with the batch: a latency-bound step is nearly flat)")
    p.add_argument("--image", type=int, default=None,
                   help="camera images of this size (square) for every variant, e.g. 64 for "
                        "the study's sim runs (the sim variant's own is 96)")
    args = p.parse_args(argv)
    try:  # a --variant that names nothing is refused before anything compiles
        chosen = select_variants(variants(args.quick, args.config), args.variant)
    except ValueError as e:
        p.error(str(e))
    if args.baseline:
        os.environ.update(BASELINE_ENV)  # read when the step is traced, i.e. below
    on_cpu = jax.devices()[0].platform == "cpu"
    if args.steps is None:
        args.steps = 3 if args.quick else 20
    if args.warmup is None:
        args.warmup = 1 if args.quick else 3
    if not on_cpu:
        args.peak_fp32 = args.peak_fp32 or 67.0
        args.peak_tf32 = args.peak_tf32 or 494.0
        args.peak_bf16 = args.peak_bf16 or 989.0
    precisions = ("tf32", "bf16") if args.precision == "all" else (args.precision,)
    rows = []
    for name, cfg, n_cam, hw in chosen:
        if args.image:
            hw = (args.image, args.image)
        for batch in args.batch_sizes or (cfg.batch_size,):
            for prec in precisions:
                row = bench_one(name, dataclasses.replace(cfg, batch_size=batch), n_cam, hw,
                                prec, args)
                rows.append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "losses"}), flush=True)
    if args.json:
        atomic_write_json(args.json, rows)
    if args.flops_only or args.compile_only:
        return 0
    print("\nvariant | prec | paths | batch | step ms | samples/s | GFLOP/step | TFLOP/s | MFU | "
          "peak GiB | cached step ms | cache speedup")
    for r in rows:
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "n/a"
        cached = (f"{r['cached_step_ms']:.1f} | {r['cache_speedup']:.2f}x"
                  if "cached_step_ms" in r else "- | -")
        peak_gib = f"{r['peak_gib']:.1f}" if r["peak_gib"] else "n/a"
        print(f"{r['variant']} | {r['precision']} | {'base' if r['baseline'] else 'fast'} "
              f"{r['paths']} | {r['global_batch']} | {r['step_ms']:.1f} | "
              f"{r['samples_per_s']:.1f} | {r['gflops_per_step']:.1f} | "
              f"{r['achieved_tflops']:.3f} | {mfu} | {peak_gib} | {cached}")
        if "loss_and_grad_ms" in r:
            print("    breakdown ms: " + ", ".join(
                f"{k[:-3]} {r[k]:.1f}" for k in ("backbone_fwd_ms", "backbone_fwd_bwd_ms",
                                                "loss_and_grad_ms", "optimizer_and_rest_ms")
                if k in r))
        ls = r["losses"]
        print(f"    loss: first {ls[0]:.5f}, last {ls[-1]:.5f} over {len(ls)} timed steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
