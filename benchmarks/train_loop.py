"""The whole `python -m jaxact.train` loop against its train step alone (issue 15 item 2).

    python benchmarks/train_loop.py --steps 60 --json loop.json -- --preset sim --dataset DIR
    python benchmarks/train_loop.py --quick        # CPU: the quickstart dataset, tiny model

Three figures for one training configuration (the flags after `--`, as jaxact.train takes
them), in one process tree on one machine:

1. loop: `python -m jaxact.train FLAGS --steps S` as a subprocess — host gather, transfer,
   on-device rendering and augmentation, the step, logging: samples/s of its metrics.jsonl
   windows (the trainer starts its clock after the first, compiling, step and stops it over
   checkpoint writes; the first window is dropped as warm-up), median over the windows;
2. step alone: the same jitted train step on one batch already on the devices, timed over
   --step-reps calls (block_until_ready at the end), after 3 warm-up calls;
3. data alone: the pipeline's `iterate` (host gather on a prefetch thread, transfer, device
   part) without the step, over the same number of batches.

The loop runs first, in its own process, so the in-process figures do not hold its device
memory. The target (issue 15): loop within 10% of the step alone (ratio >= 0.9).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jaxact  # noqa: E402,F401  (XLA flags before jax)
from jaxact._cli import OneLineParser  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

QUICK = ("--dataset data/quickstart --batch-size 8 --chunk 8 --hidden 32 --ff 64 --heads 4 "
         "--enc-layers 1 --dec-layers 2 --cvae-layers 1 --latent 8 --val-every 0").split()


def loop_rate(flags: list[str], steps: int, log_every: int, workdir: Path) -> dict:
    out = workdir / "run"
    cmd = [sys.executable, "-m", "jaxact.train", *flags, "--steps", str(steps), "--log-every",
           str(log_every), "--ckpt-every", str(10 * steps), "--no-progress", "--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"train_loop: jaxact.train failed (rc {proc.returncode}):\n"
                         f"{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    windows = [r["samples_per_s"] for r in rows[1:] if r["step"] > 1]
    if not windows:
        raise SystemExit(f"train_loop: too few log windows in {out}/metrics.jsonl; raise --steps")
    return {"samples_per_s": statistics.median(windows), "windows": windows,
            "wall_s": round(wall, 1)}


def in_process_rates(flags: list[str], reps: int, workdir: Path) -> dict:
    from jax.sharding import Mesh

    from jaxact import train
    from jaxact.train.__main__ import parse

    cfg = parse([*flags, "--out", str(workdir / "unused")])
    feed = train.Feeder(Mesh(np.asarray(jax.devices()), ("data",)), cfg.batch_size)
    ds, pipe, _, _ = train.open_data(cfg, None, lambda *a, **k: None, feed=feed)
    act_cfg = cfg.act_config(len(ds.spec.cameras), ds.spec.state_dim, ds.spec.ft_dim,
                             ds.spec.action_dim)
    state = jax.device_put(train.init_state(cfg, act_cfg, train.model_image_shape(cfg, pipe),
                                            log=lambda *a, **k: None), feed.replicated)
    step_fn, _ = train.make_train_step(*train.step_key(cfg, act_cfg))
    rng = jax.device_put(jax.random.PRNGKey(cfg.seed), feed.replicated)
    lr = np.float32(cfg.lr)

    def model_batch(b):
        return feed({k: b[k] for k in train.MODEL_KEYS if k in b})

    batch = model_batch(pipe.batch(0))
    for _ in range(3):
        state, m = step_fn(state, batch, rng, lr)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(reps):
        state, m = step_fn(state, batch, rng, lr)
    jax.block_until_ready(m)
    step_s = (time.perf_counter() - t0) / reps

    it = pipe.iterate(1, None)
    for _ in range(3):
        jax.block_until_ready(model_batch(next(it)[1]))
    t0 = time.perf_counter()
    for _ in range(reps):
        b = model_batch(next(it)[1])
    jax.block_until_ready(b)
    data_s = (time.perf_counter() - t0) / reps
    it.close()
    n = cfg.batch_size
    return {"step_ms": 1e3 * step_s, "step_samples_per_s": n / step_s,
            "data_ms": 1e3 * data_s, "data_samples_per_s": n / data_s,
            "batch_size": n, "devices": len(jax.devices()), "backend": jax.default_backend()}


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=60, help="steps of the jaxact.train loop")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--step-reps", type=int, default=20, help="timed calls of the step alone")
    ap.add_argument("--quick", action="store_true", help="CPU: quickstart data, tiny model")
    ap.add_argument("--json", default=None)
    ap.add_argument("flags", nargs=argparse.REMAINDER, help="-- then jaxact.train flags")
    a = ap.parse_args(argv)
    flags = [f for f in a.flags if f != "--"] or []
    if a.quick:
        flags = QUICK + flags
    if not flags:
        ap.error("give the training flags after --, or --quick")
    work = Path(tempfile.mkdtemp(prefix="train_loop_"))
    try:
        loop = loop_rate(flags, a.steps, a.log_every, work)
        alone = in_process_rates(flags, a.step_reps, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ratio = loop["samples_per_s"] / alone["step_samples_per_s"]
    row = {"flags": flags, "loop": loop, **alone, "loop_over_step": ratio,
           "host": os.uname().nodename, "jax": jax.__version__,
           "devices_kind": jax.devices()[0].device_kind}
    print(f"train loop vs step alone ({alone['backend']}, {alone['devices']} device(s), "
          f"batch {alone['batch_size']}): loop {loop['samples_per_s']:.1f} samples/s (median of "
          f"{len(loop['windows'])} windows), step alone {alone['step_samples_per_s']:.1f} "
          f"({alone['step_ms']:.1f} ms), data alone {alone['data_samples_per_s']:.1f} "
          f"({alone['data_ms']:.1f} ms/batch); loop/step = {ratio:.3f} (target >= 0.9)")
    if a.json:
        Path(a.json).write_text(json.dumps(row, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
