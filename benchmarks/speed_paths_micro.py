"""Issue 15's speed paths alone, on the GPU: attention (XLA vs cuDNN fused), dropout masks
(flax per-element threefry vs the packed mask vs an rbg key) and the ResNet18 stem's max-pool
(reduce_window vs shifted slices), forward + backward, at the paper step's shapes. Also checks
cuDNN's result against XLA's in fp32 (relative L2 error) and the two max-pools' gradients.

    python benchmarks/speed_paths_micro.py --json micro.json
"""

from __future__ import annotations

import json
import sys
import time

import jaxact  # noqa: F401  (XLA flags before jax)
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxact._cli import OneLineParser
from jaxact._files import atomic_write_json
from jaxact.models.layers import PackedDropout, attend

# (name, B, T, S, heads, head_dim, padded keys?)
ATTENTION = [
    ("resnet enc self 149", 128, 149, 149, 8, 64, False),
    ("cvae self 102, padded", 128, 102, 102, 8, 64, True),
    ("vit enc self 770", 128, 770, 770, 8, 64, False),
    ("vit backbone self 257", 384, 257, 257, 6, 64, False),
]


def _ms(fn, *a, iters=20):
    jax.block_until_ready(fn(*a))
    jax.block_until_ready(fn(*a))
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn(*a)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters * 1e3


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def attention_rows(quick: bool):
    rows = []
    for name, b, t, s, n, h, padded in ATTENTION:
        b = 2 if quick else b
        r = np.random.default_rng(0)
        q, k, v = (jnp.asarray(r.standard_normal(sh), jnp.bfloat16)
                   for sh in ((b, t, n, h), (b, s, n, h), (b, s, n, h)))
        g = jnp.asarray(r.standard_normal((b, t, n, h)), jnp.bfloat16)
        lengths = jnp.asarray(r.integers(2, s + 1, b) if padded else np.full(b, s), jnp.int32)
        mask = (jnp.arange(s)[None, :] < lengths[:, None])[:, None, None, :] if padded else None

        def loss(path, q, k, v):
            out = attend(q, k, v, mask=mask if path == "xla" else None,
                         kv_lengths=lengths if (padded and path != "xla") else None, path=path)
            return jnp.sum(out.astype(jnp.float32) * g.astype(jnp.float32))

        row = {"shape": name, "B": b, "T": t, "S": s, "heads": n, "head_dim": h}
        grads = {}
        for path in ("xla", "cudnn"):
            fn = jax.jit(jax.value_and_grad(lambda q, k, v, p=path: loss(p, q, k, v),
                                            argnums=(0, 1, 2)))
            try:
                row[f"{path}_fwd_bwd_ms"] = _ms(fn, q, k, v)
                grads[path] = fn(q, k, v)[1]
            except Exception as e:  # noqa: BLE001  (report, keep going)
                row[f"{path}_error"] = f"{type(e).__name__}: {str(e)[:300]}"
        ref = jax.jit(jax.grad(lambda q, k, v: loss("xla", q, k, v), argnums=(0, 1, 2)))(
            *(a.astype(jnp.float32) for a in (q, k, v)))
        for path, gr in grads.items():
            row[f"{path}_grad_rel_err_vs_fp32"] = max(_rel(a, r_) for a, r_ in zip(gr, ref))
        if "cudnn_fwd_bwd_ms" in row:
            row["speedup"] = row["xla_fwd_bwd_ms"] / row["cudnn_fwd_bwd_ms"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def dropout_rows(quick: bool):
    shape = (2 * 149 if quick else 128 * 149, 3200)  # the ResNet18 step's encoder FF activations
    x = jnp.asarray(np.random.default_rng(0).standard_normal(shape), jnp.bfloat16)
    rows = []

    def run(name, apply, key):
        def f(x, key):
            return jnp.sum(apply(x, key).astype(jnp.float32) ** 2)
        fn = jax.jit(jax.value_and_grad(f))
        ms = _ms(fn, x, key)
        keep = float(jnp.mean(fn(x, key)[1] != 0))
        rows.append({"dropout": name, "shape": list(shape), "fwd_bwd_ms": ms, "keep": keep})
        print(json.dumps(rows[-1]), flush=True)

    p = 0.1
    run("flax nn.Dropout, threefry", lambda x, k: nn.Dropout(p).apply(
        {}, x, deterministic=False, rngs={"dropout": k}), jax.random.PRNGKey(0))
    run("packed (threefry, 4 per hash)", lambda x, k: PackedDropout(p).apply(
        {}, x, False, rngs={"dropout": k}), jax.random.PRNGKey(0))
    run("flax nn.Dropout, rbg key", lambda x, k: nn.Dropout(p).apply(
        {}, x, deterministic=False, rngs={"dropout": k}), jax.random.key(0, impl="rbg"))
    run("no dropout (x only)", lambda x, k: x, jax.random.PRNGKey(0))
    return rows


def max_pool_rows(quick: bool):
    """The ResNet18 stem's 3x3/2 max-pool, forward + backward, on both paths, at the paper
    step's shape (128 samples x 3 cameras of 112x112x64 after the stem), in bf16 as trained."""
    from jaxact.models import pooling
    from jaxact.models.layers import speed_paths

    shape = (2 if quick else 384, 112, 112, 64)
    r = np.random.default_rng(0)
    x = jnp.asarray(np.maximum(r.standard_normal(shape), 0), jnp.bfloat16)  # after the ReLU
    g = jnp.asarray(r.standard_normal((shape[0], 56, 56, 64)), jnp.bfloat16)
    rows, grads = [], {}
    for path in ("reduce_window", "slices"):
        with speed_paths(max_pool=path):  # read at trace time: the first call below traces
            fn = jax.jit(jax.value_and_grad(lambda x: jnp.sum(
                pooling.max_pool(x, (3, 3), (2, 2)).astype(jnp.float32) * g.astype(jnp.float32))))
            ms = _ms(fn, x)
        grads[path] = np.asarray(fn(x)[1], np.float32)
        rows.append({"max_pool": path, "shape": list(shape), "dtype": "bfloat16", "fwd_bwd_ms": ms})
    diff = np.abs(grads["slices"] - grads["reduce_window"])
    with speed_paths(max_pool="reduce_window"):  # the exact gradient: the same ties, in fp32
        ref = jax.jit(jax.grad(lambda x: jnp.sum(pooling.max_pool(x, (3, 3), (2, 2)) * g.astype(
            jnp.float32))))(x.astype(jnp.float32))
    for row in rows:
        row["grad_max_abs_diff"] = float(diff.max())
        row["grad_elements_differing"] = int(np.count_nonzero(diff))
        row["grad_rel_err_vs_fp32"] = _rel(grads[row["max_pool"]], ref)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--quick", action="store_true", help="batch 2 (a CPU check of the script)")
    args = ap.parse_args(argv)
    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "attention": attention_rows(args.quick), "dropout": dropout_rows(args.quick),
           "max_pool": max_pool_rows(args.quick)}
    if args.json:
        atomic_write_json(args.json, out)
    print("\nattention fwd+bwd ms: xla | cudnn | speedup | cudnn grad rel err (vs fp32 XLA)")
    for r in out["attention"]:
        print(f"  {r['shape']}: {r.get('xla_fwd_bwd_ms', float('nan')):.2f} | "
              f"{r.get('cudnn_fwd_bwd_ms', float('nan')):.2f} | {r.get('speedup', 0):.2f}x | "
              f"{r.get('cudnn_grad_rel_err_vs_fp32', float('nan')):.2e} "
              f"{r.get('cudnn_error', '')}")
    print("dropout fwd+bwd ms:")
    for r in out["dropout"]:
        print(f"  {r['dropout']}: {r['fwd_bwd_ms']:.3f} (keep {r['keep']:.4f})")
    print("stem max-pool fwd+bwd ms (bf16):")
    for r in out["max_pool"]:
        print(f"  {r['max_pool']}: {r['fwd_bwd_ms']:.3f} (grad rel err vs fp32 "
              f"{r['grad_rel_err_vs_fp32']:.2e}; the paths differ in {r['grad_elements_differing']}"
              f" elements, by at most {r['grad_max_abs_diff']:.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
