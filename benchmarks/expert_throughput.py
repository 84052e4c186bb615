"""Demonstration throughput of the scripted expert: episodes generated per second.

    python benchmarks/expert_throughput.py --quick            # CPU: one batch of 4
    python benchmarks/expert_throughput.py --batch 256 1024   # GPU
    python benchmarks/expert_throughput.py --success 1000 --batch 500   # success per split/stage

Each batch rolls `--batch` expert episodes (ID layouts of environments A and B) for the expert's
full episode budget (`Expert.max_steps` + the recorded tail) as one jitted, vmapped `lax.scan`
(`sims.collect.run_episodes`): physics, IK and the phase machine, no rendering and no disk.
Compile time is reported apart; the rollout time is the mean of `--repeats` runs. Also prints
the share of episodes that scored 4 (what `sims.collect` keeps), and the time the paper-scale
dataset (2500 successful episodes) would take at that rate. Writes JSON with `--json`.
"""

from __future__ import annotations

import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import sims  # noqa: E402  (sets XLA flags before jax)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from sims import collect  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402

PAPER_EPISODES = 2500


def measure(batch: int, repeats: int, seed: int) -> dict:
    env = sims.make("bottle_recovery", image_size=None)
    bot = collect.expert_for(env)
    steps = bot.max_steps + collect.TAIL_STEPS
    lay = collect.sample_layouts(seed, 0, batch, ("A", "B"))
    keys = collect.episode_keys_for(seed, 0, batch)
    t0 = time.perf_counter()
    traj = jax.block_until_ready(collect.run_episodes(env, bot, keys, lay, steps))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = jax.block_until_ready(collect.run_episodes(env, bot, keys, lay, steps))
        times.append(time.perf_counter() - t0)
    dt = float(np.mean(times))
    score4 = float(np.mean(np.asarray(traj.final_stage) == 4))
    eps = batch / dt
    return {
        "batch": batch,
        "control_steps": steps,
        "compile_s": round(first - dt, 2),
        "rollout_s": round(dt, 3),
        "episodes_per_s": eps,
        "control_steps_per_s": batch * steps / dt,
        "score4_share": score4,
        "paper_dataset_min": (PAPER_EPISODES / max(score4, 1e-9)) / eps / 60.0,
    }


def success(n: int, batch: int, seed: int) -> dict:
    """Final rubric stage of the expert on `n` random ID and `n` random OOD layouts (A and B)."""
    env = sims.make("bottle_recovery", image_size=None)
    bot = collect.expert_for(env)
    steps = bot.max_steps + collect.TAIL_STEPS
    out = {}
    for split in ("id", "ood"):
        stages, t0 = [], time.perf_counter()
        for first in range(0, n, batch):
            lay = collect.sample_layouts(seed + (split == "ood"), first, batch, ("A", "B"), split)
            keys = collect.episode_keys_for(seed + 7, first, batch)
            traj = jax.device_get(collect.run_episodes(env, bot, keys, lay, steps))
            stages.extend(np.asarray(traj.final_stage)[: n - first].tolist())
        wall = time.perf_counter() - t0  # the first split includes the compilation
        st = np.asarray(stages)
        out[split] = {"layouts": int(st.size), "mean_score": float(st.mean()), "wall_s": wall,
                      "batch": batch, "control_steps": steps,
                      "score4": float(np.mean(st == 4)),
                      "reached": {str(k): float(np.mean(st >= k)) for k in (1, 2, 3, 4)}}
        print(f"{split}: {st.size} layouts, full success (score 4) {out[split]['score4']:.1%}, "
              f"mean score {st.mean():.2f}, reached stage 1/2/3/4: "
              + " / ".join(f"{out[split]['reached'][str(k)]:.1%}" for k in (1, 2, 3, 4))
              + f"; {wall:.1f} s wall", flush=True)
    return out


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="CPU: batch 4, one repeat")
    p.add_argument("--json", help="write the rows here")
    p.add_argument("--success", type=int, metavar="N",
                   help="instead: score N random ID and N random OOD layouts (one --batch size)")
    a = p.parse_args(argv)
    if a.success:
        res = success(a.success, a.batch[0], a.seed)
        if a.json:
            atomic_write_json(a.json, {"device": str(jax.devices()[0]), "jax": jax.__version__,
                                       "success": res})
        return 0
    if a.quick:
        a.batch, a.repeats = [4], 1
    rows = []
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()})")
    print("| batch | steps | compile s | rollout s | episodes/s | control steps/s | score 4 | paper set (min) |")
    print("|---|---|---|---|---|---|---|---|")
    for b in a.batch:
        r = measure(b, a.repeats, a.seed)
        rows.append(r)
        print(f"| {r['batch']} | {r['control_steps']} | {r['compile_s']:.1f} | {r['rollout_s']:.2f} | "
              f"{r['episodes_per_s']:.3f} | {r['control_steps_per_s']:.0f} | {r['score4_share']:.0%} | "
              f"{r['paper_dataset_min']:.1f} |", flush=True)
    if a.json:
        atomic_write_json(a.json, {"device": str(jax.devices()[0]), "jax": jax.__version__,
                                   "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
