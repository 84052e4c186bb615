"""CPU compile and run time of one MJX program under extra XLA flags (why the test suite runs at
LLVM -O0: tests/conftest.py).

The program: 4 worlds reset, then 12 control steps of `vmap(env.step)` and
`observe_as_trained` at 32x32 in one `lax.scan`, jitted. Each flag set runs in a fresh process
with no compilation cache, so every figure is a cold compile (beside the CPU flag jaxact sets):
  python benchmarks/cpu_compile_flags.py [--flag= --flag=--xla_backend_optimization_level=0 ...]
(`--flag=` with nothing after it: no extra flag; without any --flag, the four sets below).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._xla import cpu_flags  # noqa: E402

CHILD = """
import json, time
import sims, jax, jax.numpy as jnp
env = sims.make("bottle_recovery", image_size=None)
lay = env.eval_layouts(0, 4, split="id")
keys = jax.random.split(jax.random.PRNGKey(0), 4)
def run(keys, lay):
    s = jax.vmap(env.reset)(keys, lay)
    def body(s, _):
        s = jax.vmap(env.step)(s, s.data.qpos[:, :10])
        obs = jax.vmap(lambda st: env.observe_as_trained(st, 32))(s)
        return s, jnp.sum(jax.tree_util.tree_leaves(obs)[0].astype(jnp.float32))
    s, o = jax.lax.scan(body, s, None, length=12)
    return s.data.qpos, o
t = time.perf_counter(); compiled = jax.jit(run).lower(keys, lay).compile()
compile_s = time.perf_counter() - t
jax.block_until_ready(compiled(keys, lay))
t = time.perf_counter(); out = jax.block_until_ready(compiled(keys, lay))
print(json.dumps({"compile_s": round(compile_s, 1), "run_s": round(time.perf_counter() - t, 3),
                  "qpos_sum": float(jnp.sum(out[0]))}))
"""
BASE = cpu_flags()  # the flag jaxact itself sets on this jaxlib ("" where XLA dropped it)
DEFAULT_FLAGS = ["", "--xla_backend_optimization_level=0", "--xla_backend_optimization_level=1",
                 "--xla_llvm_disable_expensive_passes=true"]


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--flag", action="append", dest="flags",
                   help=f"one extra XLA flag set (after '='), beside {BASE}; repeatable")
    a = p.parse_args(argv)
    a.flags = a.flags if a.flags is not None else DEFAULT_FLAGS
    env = {k: v for k, v in os.environ.items() if k != "JAXACT_COMPILATION_CACHE"}
    print("| extra XLA flags | compile s | run s (2nd call) |\n|---|---|---|")
    for extra in a.flags:
        r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                           cwd=ROOT, env={**env, "XLA_FLAGS": f"{BASE} {extra}".strip()})
        if r.returncode != 0:
            print(f"| {extra or 'none'} | failed: {r.stderr.strip().splitlines()[-1:]} | |")
            continue
        row = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"| {extra or 'none'} | {row['compile_s']} | {row['run_s']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
