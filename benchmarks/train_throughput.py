"""Training throughput of jaxact's ACT: samples/s and model FLOP utilisation (MFU).

    python benchmarks/train_throughput.py                 # GPU: paper + sim configs
    python benchmarks/train_throughput.py --quick         # CPU-sized smoke figures

What is timed: the jitted train step of `jaxact.train` (forward + backward + AdamW, the same
function `python -m jaxact.train` runs), on device-resident random batches of the configured
shape (the data pipeline is not in the loop), sharded over every local device. Each variant is
compiled, warmed up, then timed over --steps steps (block_until_ready on the last one).

FLOPs (model FLOPs): XLA's count over the step as written — the lowered, unoptimised HLO, every
dot and convolution at 2 FLOPs per multiply-add (a frozen backbone has no backward pass, so none
is counted). It does not depend on the backend, so `--flops-only` counts the GPU configs on a CPU.
The compiled module's own count is reported apart (`xla_compiled_gflops_per_step`) and is no
model count: on the GPU it leaves out the GEMMs and convolutions XLA hands to cuBLAS/cuDNN.
MFU = model FLOPs per step / step time / peak. Peaks default to the H100 SXM dense figures:
989 TFLOP/s bf16, 67 TFLOP/s fp32 (non-tensor-core FP32; XLA's default precision runs fp32 dots
and convolutions as TF32 on tensor cores, peak 494) — override with --peak-bf16/--peak-fp32.
On CPU no peak is assumed (MFU is printed only when --peak-* is given).

Feature cache (--cache-backbone-features in train.py): for the frozen ViT variants the step is
also timed with precomputed backbone features as input, plus the one-off cost of computing
the features of one batch of frames; the speedup is images-step time / features-step time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from jaxact.config import TrainConfig, preset
from jaxact.models.act import backbone_features, init_params
from jaxact.train import Feeder, make_loss_fn, make_train_step, resize_images, step_key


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
    return out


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
    lr = np.float32(1e-4)
    t0 = time.perf_counter()
    lowered = step_fn.lower(state, batch, rng, lr)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    flops = {"model": _flops(lowered), "xla_compiled": _flops(compiled)}
    for _ in range(warmup):
        state, m = step_fn(state, batch, rng, lr)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step_fn(state, batch, rng, lr)
    jax.block_until_ready(m)
    return (time.perf_counter() - t0) / steps, flops, compile_s, state, compiled


def _flops(stage) -> float:
    cost = stage.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def step_flops(step_fn, state, batch, rng) -> float:
    """Model FLOPs of one train step: XLA's count over the step as written (the lowered,
    unoptimised HLO: every dot and convolution at 2 FLOPs per multiply-add, elementwise ops at
    one per element). Backend-independent, so a CPU can count what a GPU runs. (The compiled
    module's count is not a model count: on the GPU it omits the GEMMs and convolutions that XLA
    hands to cuBLAS/cuDNN as library calls.)"""
    return _flops(step_fn.lower(state, batch, rng, np.float32(1e-4)))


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
    peak = {"fp32": args.peak_fp32, "bf16": args.peak_bf16}[precision]
    if args.flops_only:
        return _flops_row(name, cfg, precision, step_fn, state, batch, rng, feed, act_cfg)
    dt, fl, compile_s, state, compiled = time_step(step_fn, state, batch, rng, args.steps,
                                                   args.warmup)
    flops = fl["model"]
    row = {
        "variant": name, "precision": precision, "backbone": cfg.backbone,
        "frozen_backbone": cfg.freeze_backbone, "global_batch": cfg.batch_size,
        "cameras": n_cam, "image": list(hw), "hidden": cfg.hidden, "ff": cfg.ff,
        "heads": cfg.heads, "enc_layers": cfg.enc_layers, "dec_layers": cfg.dec_layers,
        "cvae_layers": cfg.cvae_layers, "chunk": cfg.chunk, "latent": cfg.latent,
        "devices": len(jax.devices()), "device_kind": jax.devices()[0].device_kind,
        "step_ms": dt * 1e3, "samples_per_s": cfg.batch_size / dt,
        "gflops_per_step": flops / 1e9, "xla_compiled_gflops_per_step": fl["xla_compiled"] / 1e9,
        "achieved_tflops": flops / dt / 1e12,
        "mfu": (flops / dt / (peak * 1e12 * len(jax.devices()))) if peak else None,
        "peak_tflops_per_device": peak, "compile_s": compile_s,
    }
    if args.profile:
        from profile_summary import profile
        holder = {"state": state}  # the step donates its state: thread it through the calls
        lr = np.float32(1e-4)

        def one_step():
            holder["state"], m = step_fn(holder["state"], batch, rng, lr)
            return m

        row["profile"] = profile(one_step, f"{args.profile}/{name}_{precision}", title=
                                 f"{name} {precision}", hlo_text=compiled.as_text())
        row["profile"] = {k: row["profile"][k] for k in ("by_primitive", "by_scope", "rows")}
        row["profile"]["rows"] = row["profile"]["rows"][:15]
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
        dt_c, fl_c, _, _, _ = time_step(step_fn, state, fbatch, rng, args.steps, args.warmup)
        row.update({
            "cached_step_ms": dt_c * 1e3, "cached_samples_per_s": cfg.batch_size / dt_c,
            "cached_gflops_per_step": fl_c["model"] / 1e9, "cache_speedup": dt / dt_c,
            "feature_compute_ms_per_batch": feat_dt * 1e3,
            "feature_first_call_s": t_first,
            "feature_bytes_per_frame": int(np.prod(feats.shape[1:])) * feats.dtype.itemsize,
        })
    return row


def _flops_row(name, cfg, precision, step_fn, state, batch, rng, feed, act_cfg) -> dict:
    """--flops-only: the model FLOPs of the step (and of the cached-features step), no run."""
    row = {"variant": name, "precision": precision, "global_batch": cfg.batch_size,
           "gflops_per_step": step_flops(step_fn, state, batch, rng) / 1e9}
    if cfg.freeze_backbone:
        feats = jax.eval_shape(_features_fn(cfg, act_cfg), state["params"], batch["images"])
        fbatch = {k: v for k, v in batch.items() if k != "images"}
        fbatch["features"] = jax.device_put(jnp.zeros(feats.shape, feats.dtype), feed.sharding)
        row["cached_gflops_per_step"] = step_flops(step_fn, state, fbatch, rng) / 1e9
        row["backbone_fwd_gflops"] = _flops(_features_fn(cfg, act_cfg).lower(
            state["params"], batch["images"])) / 1e9
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized models and images")
    p.add_argument("--config", default="all", choices=("all", "paper", "sim"))
    p.add_argument("--precision", default="all", choices=("all", "fp32", "bf16"))
    p.add_argument("--steps", type=int, default=None, help="timed steps (20; quick: 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps after compile (3; quick: 1)")
    p.add_argument("--peak-fp32", type=float, default=None, help="TFLOP/s per device (H100: 67)")
    p.add_argument("--peak-bf16", type=float, default=None, help="TFLOP/s per device (H100: 989)")
    p.add_argument("--no-cache", action="store_true", help="skip the feature-cache timing")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    p.add_argument("--flops-only", action="store_true",
                   help="only count each variant's model FLOPs per step (lowering, no compile: "
                        "a CPU can count the GPU configs)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace 3 train steps per variant and print the kernels' time shares")
    p.add_argument("--breakdown", action="store_true",
                   help="also time backbone fwd, backbone fwd+bwd and model fwd+bwd on their own")
    p.add_argument("--variant", default=None,
                   help="only the variants whose name contains this (e.g. resnet18)")
    args = p.parse_args(argv)
    on_cpu = jax.devices()[0].platform == "cpu"
    if args.steps is None:
        args.steps = 3 if args.quick else 20
    if args.warmup is None:
        args.warmup = 1 if args.quick else 3
    if not on_cpu:
        args.peak_fp32 = args.peak_fp32 or 67.0
        args.peak_bf16 = args.peak_bf16 or 989.0
    precisions = ("fp32", "bf16") if args.precision == "all" else (args.precision,)
    rows = []
    for name, cfg, n_cam, hw in variants(args.quick, args.config):
        if args.variant and args.variant not in name:
            continue
        for prec in precisions:
            row = bench_one(name, cfg, n_cam, hw, prec, args)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    if args.flops_only:
        return 0
    print("\nvariant | prec | batch | step ms | samples/s | GFLOP/step | TFLOP/s | MFU | "
          "cached step ms | cache speedup")
    for r in rows:
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "n/a"
        cached = (f"{r['cached_step_ms']:.1f} | {r['cache_speedup']:.2f}x"
                  if "cached_step_ms" in r else "- | -")
        print(f"{r['variant']} | {r['precision']} | {r['global_batch']} | {r['step_ms']:.1f} | "
              f"{r['samples_per_s']:.1f} | {r['gflops_per_step']:.1f} | "
              f"{r['achieved_tflops']:.3f} | {mfu} | {cached}")
        if "loss_and_grad_ms" in r:
            print("    breakdown ms: " + ", ".join(
                f"{k[:-3]} {r[k]:.1f}" for k in ("backbone_fwd_ms", "backbone_fwd_bwd_ms",
                                                "loss_and_grad_ms", "optimizer_and_rest_ms")
                if k in r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
