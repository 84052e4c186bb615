"""Batches/s of the ACT batch pipeline (jaxact.datasets.BatchPipeline) at the paper and sim configs.

    python benchmarks/pipeline_throughput.py --quick     # CPU: small dataset, few batches
    python benchmarks/pipeline_throughput.py             # GPU: the full configs
    python benchmarks/pipeline_throughput.py --json out.json

Configs (each builds its own synthetic dataset in a temp dir with write_dataset):
  paper:         3 cameras 224x224 stored as uint8, batch 128, chunk 100, encoding eps
  paper+aug:     the same with shift 8 px + brightness/contrast/saturation 0.2 on device
  sim:           3 cameras 64x64 stored, batch 64, chunk 50
  sim-render:    no stored images: a toy pure-JAX render_fn (one coloured square per camera, its
                 position from the stored qpos) draws 3 x 64x64 inside the jitted batch function —
                 pipeline overhead of on-device rendering, not sims.render's cost

Rows per config:
  memcpy    baseline: one contiguous copy of a host batch's bytes (memory-bandwidth ceiling)
  host      host gather only (numpy from the memory-mapped arrays), batches/s
  device    the jitted device function on an already gathered host batch (incl. host->device copy)
  batch     pipe.batch(step) sequentially (host + device), the training loop without overlap
  iterate   pipe.iterate(prefetch=3): host gather of later steps overlaps the device work
Each timed with block_until_ready after compile/warm-up; the page cache is warm (the dataset was
just written), which is the steady state of a multi-epoch run on a machine with enough RAM.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
import warnings
from pathlib import Path

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from jaxact._cli import OneLineParser
import jaxact.datasets as jd
from jaxact.datasets.synthetic import make_episode
from jaxact.spec import GHOST

CONFIGS = {
    "paper": dict(hw=(224, 224), batch=128, chunk=100, augment=None, render=False),
    "paper+aug": dict(hw=(224, 224), batch=128, chunk=100, render=False,
                      augment={"shift": 8, "brightness": 0.2, "contrast": 0.2, "saturation": 0.2}),
    "sim": dict(hw=(64, 64), batch=64, chunk=50, augment=None, render=False),
    "sim-render": dict(hw=(64, 64), batch=64, chunk=50, augment=None, render=True),
}


def toy_render(hw):
    h, w = hw

    def render(sim):
        ys = jnp.arange(h)[:, None]
        xs = jnp.arange(w)[None, :]
        cams = []
        for c in range(3):
            y0 = sim["qpos"][:, 0, None, None] * (h - 8)
            x0 = sim["qpos"][:, 1, None, None] * (w - 8) + c
            inside = (ys >= y0) & (ys < y0 + 8) & (xs >= x0) & (xs < x0 + 8)
            cams.append(jnp.where(inside[..., None], sim["colour"][:, None, None, :], 40))
        return jnp.stack(cams, 1).astype(jnp.uint8)

    return render


def build(root: Path, frames: int, episode_len: int, hw, render: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    eps = []
    n_eps = max(1, frames // episode_len)
    for i in range(n_eps):
        ep = make_episode(rng, episode_len, GHOST, None if render else hw, cabinet=i % 3,
                          level=(i // 3) % 3)
        if render:
            ep["sim"] = {"qpos": rng.uniform(0, 1, (episode_len, 2)).astype(np.float32)}
            ep["sim_episode"] = {"colour": rng.integers(0, 256, 3).astype(np.uint8)}
        eps.append(ep)
    return jd.write_dataset(root, eps, GHOST, source="benchmark",
                            render_shape=hw if render else None)


def timed(fn, n):
    out = fn(0)
    jax.block_until_ready(out)
    t = time.perf_counter()
    for i in range(1, n + 1):
        out = fn(i)
    jax.block_until_ready(out)
    return n / (time.perf_counter() - t)


def bench(name, cfg, frames, episode_len, n, tmp):
    t0 = time.perf_counter()
    ds = build(Path(tmp) / name, frames, episode_len, cfg["hw"], cfg["render"])
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pipe = jd.BatchPipeline(ds, encoding="eps", chunk=cfg["chunk"], batch_size=cfg["batch"],
                                augment=cfg["augment"], seed=0,
                                render_fn=toy_render(cfg["hw"]) if cfg["render"] else None)
    stats_s = time.perf_counter() - t0
    host = pipe.host_batch(0)
    t0 = time.perf_counter()
    jax.block_until_ready(pipe._to_device(host, 0))
    compile_s = time.perf_counter() - t0
    r = {
        "config": name, "cameras": 3, "image": list(cfg["hw"]), "batch": cfg["batch"],
        "chunk": cfg["chunk"], "augment": cfg["augment"], "render_fn": cfg["render"],
        "dataset_frames": ds.num_frames, "dataset_write_s": round(write_s, 2),
        "stats_s": round(stats_s, 2), "compile_s": round(compile_s, 2),
        "host_batch_mb": round(sum(np.asarray(v).nbytes for v in jax.tree.leaves(host)) / 2**20, 1),
    }
    # Baseline: one contiguous copy of as many bytes as a host batch (the memory-bandwidth
    # ceiling of any host gather on this machine).
    blob = np.ones(sum(np.asarray(v).nbytes for v in jax.tree.leaves(host)), np.uint8)
    r["memcpy_bps"] = timed(lambda i: blob.copy(), n)
    r["host_bps"] = timed(pipe.host_batch, n)
    r["device_bps"] = timed(lambda i: pipe._to_device(host, 0), n)
    r["batch_bps"] = timed(pipe.batch, n)
    it = pipe.iterate(start=0, prefetch=3)
    next(it)
    r["iterate_bps"] = timed(lambda i: next(it)[1], n)
    it.close()
    return r


def main(argv=None):
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized: small datasets, few batches")
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--batches", type=int, default=None, help="timed batches per row")
    p.add_argument("--frames", type=int, default=None, help="frames per synthetic dataset")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    n = a.batches or (3 if a.quick else 30)
    frames = a.frames or (600 if a.quick else 6000)
    backend = jax.default_backend()
    device = jax.devices()[0].device_kind
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.configs.split(","):
            results.append(bench(name, CONFIGS[name], frames, 200, n, tmp))
            r = results[-1]
            print(f"{name:11s} host {r['host_bps']:7.2f}  device {r['device_bps']:7.2f}  batch "
                  f"{r['batch_bps']:7.2f}  iterate {r['iterate_bps']:7.2f} batches/s  "
                  f"(host batch {r['host_batch_mb']} MB, compile {r['compile_s']} s)", flush=True)
    print()
    print(f"backend {backend} ({device}), {platform.node()}, jax {jax.__version__}, "
          f"{n} timed batches per row")
    print("| config | images | batch | chunk | memcpy baseline | host | device | batch() | iterate() |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['config']} | 3x{r['image'][0]}x{r['image'][1]} | {r['batch']} | {r['chunk']} | "
              f"{r['memcpy_bps']:.1f} | {r['host_bps']:.2f} | {r['device_bps']:.2f} | {r['batch_bps']:.2f} | "
              f"{r['iterate_bps']:.2f} |")
    out = {"backend": backend, "device": device, "host": platform.node(),
           "jax": jax.__version__, "quick": a.quick, "timed_batches": n, "results": results}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
        print(f"wrote {a.json}")
    return out


if __name__ == "__main__":
    main()
