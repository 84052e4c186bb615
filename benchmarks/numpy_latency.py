"""Milliseconds per policy query of the exported network: numpy vs JAX-CPU vs onnxruntime.

    python benchmarks/numpy_latency.py                                # quickstart + sim, 1 and 4 threads
    python benchmarks/numpy_latency.py --presets paper --reps 5 --json out.json

What is timed: one query's network forward at batch 1 (normalized state + F/T and uint8 images
of every camera at the model's size -> the normalized chunk), i.e. what dominates
`NumpyPolicy.act` on a query step; the chain and execution around it (a few (H, D) array ops)
are not included. Weights are the preset's architecture at its init (random; latency does not
depend on the values). Backends:
  numpy  jaxact.numpy_policy.forward over export.inference_weights, prepare()-d once
         before timing as NumpyPolicy does at load (BLAS: numpy's own)
  jax    the Flax model under jax.jit on the CPU backend (XLA's CPU matmuls), precision highest
  onnx   export.to_onnx's graph in onnxruntime's CPU provider (needs the `export` extra)
Each (backend, threads) runs in its own process pinned to the first `threads` CPUs
(os.sched_setaffinity, like `taskset -c 0-(n-1)`), with OMP/OpenBLAS/MKL thread counts and
onnxruntime's intra-op threads set to n; a row whose thread count exceeds this machine's
schedulable CPUs is skipped, not estimated. Every backend's output is checked against numpy's.

Image sizes: quickstart 32x32 (the quickstart dataset), sim 64x64, paper 224x224; 3 cameras.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMAGE_SIZE = {"quickstart": 32, "sim": 64, "paper": 224}
BACKENDS = ("numpy", "jax", "onnx")
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _act_config(preset: str):
    from jaxact.config import preset as make_preset
    from jaxact.export import export_config

    return export_config(make_preset(preset).act_config(n_cameras=3))


def build_artifacts(preset: str, work: Path, backends) -> dict:
    """Weights (npz), the ONNX graph, config and one input, written once per preset."""
    import dataclasses

    import jaxact  # noqa: F401
    import jax
    import numpy as np

    from jaxact import export as ex
    from jaxact.models import init_params

    cfg = _act_config(preset)
    size = (IMAGE_SIZE[preset],) * 2
    t0 = time.perf_counter()
    params = init_params(cfg, 0, size)
    weights = ex.inference_weights(params, cfg, size)
    np.savez(work / "weights.npz", **weights)
    rng = np.random.default_rng(0)
    np.savez(work / "inputs.npz", state=rng.standard_normal((1, cfg.state_dim), np.float32),
             ft=rng.standard_normal((1, cfg.ft_dim), np.float32),
             images=rng.integers(0, 256, (1, cfg.n_cameras, *size, 3), dtype=np.uint8))
    (work / "config.json").write_text(json.dumps({"act_config": dataclasses.asdict(cfg),
                                                  "image_size": list(size)}))
    info = {"params": int(sum(v.size for v in weights.values())),
            "build_s": round(time.perf_counter() - t0, 1)}
    if "onnx" in backends:
        try:
            with jax.default_matmul_precision("highest"):
                model = ex.to_onnx(params, cfg, size)
            (work / "model.onnx").write_bytes(model.SerializeToString())
        except ImportError as e:
            info["onnx"] = f"skipped: {e}"
    return info


# ------------------------------------------------------------------------------------- child

def child(backend: str, threads: int, work: Path, reps: int) -> dict:
    import numpy as np

    cfg_all = json.loads((work / "config.json").read_text())
    cfg, size = cfg_all["act_config"], tuple(cfg_all["image_size"])
    with np.load(work / "inputs.npz") as z:
        inputs = {k: z[k] for k in z.files}
    extra = {}
    if backend == "numpy":
        from jaxact.numpy_policy import forward, prepare

        with np.load(work / "weights.npz") as z:
            weights = {k: z[k] for k in z.files}
        t0 = time.perf_counter()
        weights = prepare(weights, cfg)  # once, at load time, as NumpyPolicy does
        extra["prepare_s"] = round(time.perf_counter() - t0, 3)

        def run():
            return forward(weights, cfg, inputs["state"], inputs["ft"], inputs["images"])
    elif backend == "jax":
        import jaxact  # noqa: F401
        import jax

        jax.config.update("jax_platforms", "cpu")
        from jaxact.models import ACT, ACTConfig, init_params

        act_cfg = ACTConfig(**cfg)
        params = init_params(act_cfg, 0, size)
        with jax.default_matmul_precision("highest"):
            apply = jax.jit(lambda p, b: ACT(act_cfg).apply({"params": p}, b, train=False)[0])
            batch = {k: jax.device_put(v) for k, v in inputs.items()}

            def run():
                return np.asarray(apply(params, batch))
    elif backend == "onnx":
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        sess = ort.InferenceSession(str(work / "model.onnx"), opts,
                                    providers=["CPUExecutionProvider"])

        def run():
            return sess.run(None, inputs)[0]
    else:
        raise ValueError(backend)
    t0 = time.perf_counter()
    out = run()  # compile / first call
    first = time.perf_counter() - t0
    for _ in range(2):
        run()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        times.append((time.perf_counter() - t0) * 1e3)
    np.save(work / f"out_{backend}_{threads}.npy", np.asarray(out))
    return {"median_ms": statistics.median(times), "min_ms": min(times),
            "max_ms": max(times), "reps": reps, "first_call_s": round(first, 2), **extra}


def _run_child(backend, threads, work, reps, cpus):
    env = {**os.environ, **{k: str(threads) for k in THREAD_ENV}}
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    code = (f"import os, json, sys; os.sched_setaffinity(0, {cpus[:threads]!r}); "
            f"sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); import numpy_latency as m; "
            f"print('RESULT', json.dumps(m.child({backend!r}, {threads}, "
            f"m.Path({str(work)!r}), {reps})))")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=3600)
    for line in done.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return {"error": (done.stderr.strip().splitlines() or ["no output"])[-1][:300]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--presets", default="quickstart,sim")
    p.add_argument("--threads", default="1,4")
    p.add_argument("--backends", default=",".join(BACKENDS))
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    presets = args.presets.split(",")
    backends = args.backends.split(",")
    threads = [int(t) for t in args.threads.split(",")]
    cpus = sorted(os.sched_getaffinity(0))
    results = {"host": {"machine": platform.machine(), "processor": platform.processor(),
                        "schedulable_cpus": len(cpus), "os_cpu_count": os.cpu_count(),
                        "python": platform.python_version()},
               "what": "ms per query: the network forward at batch 1, 3 cameras",
               "rows": []}
    print(f"# {len(cpus)} schedulable CPUs (os.cpu_count {os.cpu_count()})")
    for preset in presets:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            info = build_artifacts(preset, work, backends)
            print(f"# {preset}: {info}")
            for n in threads:
                for backend in backends:
                    row = {"preset": preset, "image": IMAGE_SIZE[preset], "backend": backend,
                           "threads": n, **{k: v for k, v in info.items() if k != "onnx"}}
                    if n > len(cpus):
                        row["skipped"] = f"only {len(cpus)} schedulable CPUs"
                    elif backend == "onnx" and not (work / "model.onnx").exists():
                        row["skipped"] = info.get("onnx", "no ONNX model")
                    else:
                        row.update(_run_child(backend, n, work, args.reps, cpus))
                        ref, out = work / f"out_numpy_{n}.npy", work / f"out_{backend}_{n}.npy"
                        if ref.exists() and out.exists():
                            import numpy as np

                            row["max_abs_diff_vs_numpy"] = float(
                                np.abs(np.load(out) - np.load(ref)).max())
                    results["rows"].append(row)
                    shown = (f"{row['median_ms']:9.2f} ms (min {row['min_ms']:.2f}, "
                             f"max {row['max_ms']:.2f})" if "median_ms" in row
                             else row.get("skipped") or row.get("error"))
                    print(f"{preset:10s} {backend:6s} threads={n}: {shown}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
