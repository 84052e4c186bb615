"""How long a checkpoint save holds the training loop: `jaxact.checkpoint.Checkpointer` writing
in the foreground (the save returns when the step is on disk) against in the background (the
training loop's way: it returns once the state is off the device), one run, the same state.

The state is a stand-in of the sim preset's train state: `--mb` of float32 (default 288: 24.0M
weights and AdamW's two moments) in leaves of `--leaf-mb`, on the default device (the GPU's
copy to the host is part of the blocking time there):
  python benchmarks/checkpoint_save.py [--mb 288] [--saves 3] [--out DIR] [--json F]
Each mode saves `--saves` steps into its own fresh directory under `--out` (default: a temp
directory, removed at the end); reported: the median time `save` blocked, and for the
background mode the time until the write had finished (`wait`).
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxact._cli import OneLineParser  # noqa: E402


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--mb", type=float, default=288.0, help="state size (MB of float32)")
    p.add_argument("--leaf-mb", type=float, default=0.64, help="size of one leaf (MB)")
    p.add_argument("--saves", type=int, default=3, help="steps saved per mode")
    p.add_argument("--out", default="", help="where the checkpoints go (default: a temp dir)")
    p.add_argument("--json", default="", help="write the figures here too")
    a = p.parse_args(argv)
    if a.mb <= 0 or a.leaf_mb <= 0 or a.saves < 1:
        p.error("--mb and --leaf-mb must be > 0 and --saves >= 1")

    import jaxact  # noqa: F401  (XLA flags before jax)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxact.checkpoint import Checkpointer

    leaf = max(1, int(a.leaf_mb * 1e6 / 4))
    n_leaves = max(1, int(round(a.mb * 1e6 / 4 / leaf)))
    rng = np.random.default_rng(0)
    state = {"step": jnp.int32(0), "params": {
        f"l{i:04d}": jnp.asarray(rng.standard_normal(leaf, dtype=np.float32))
        for i in range(n_leaves)}}
    jax.block_until_ready(state)
    mb = sum(x.nbytes for x in jax.tree_util.tree_leaves(state)) / 1e6
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="ckpt_bench_"))
    results = {"device": str(jax.devices()[0]), "jax": jax.__version__, "state_mb": round(mb, 1),
               "leaves": n_leaves, "saves": a.saves, "modes": {}}
    print(f"checkpoint_save: {mb:.1f} MB in {n_leaves} leaves on {jax.devices()[0]}, "
          f"{a.saves} saves per mode, into {root}", flush=True)
    try:
        for mode in ("foreground", "background"):
            d = root / mode
            shutil.rmtree(d, ignore_errors=True)
            ck = Checkpointer(d, keep=a.saves + 1, background=mode == "background")
            blocked, written = [], []
            try:
                for s in range(1, a.saves + 1):
                    ck.wait()  # each save measured alone (the loop's saves are 1000 steps apart)
                    t = time.perf_counter()
                    ck.save(s, state, {"note": "benchmark"})
                    blocked.append(time.perf_counter() - t)
                    ck.wait()
                    written.append(time.perf_counter() - t)
            finally:
                ck.close()
            row = {"blocked_s": round(statistics.median(blocked), 3),
                   "written_s": round(statistics.median(written), 3),
                   "blocked_all_s": [round(x, 3) for x in blocked]}
            results["modes"][mode] = row
            print(f"  {mode:10s} save blocked {row['blocked_s']:.3f} s (median of {a.saves}: "
                  f"{row['blocked_all_s']}), on disk after {row['written_s']:.3f} s", flush=True)
    finally:
        if not a.out:
            shutil.rmtree(root, ignore_errors=True)
    fg, bg = results["modes"]["foreground"], results["modes"]["background"]
    print(f"checkpoint_save: the loop is held {bg['blocked_s']:.3f} s instead of "
          f"{fg['blocked_s']:.3f} s per save ({fg['blocked_s'] / max(bg['blocked_s'], 1e-9):.1f}x)")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
