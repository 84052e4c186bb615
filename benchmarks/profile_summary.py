"""Where a jitted function's time goes: a JAX profiler trace summarised as a table of kernels.

    from benchmarks.profile_summary import profile       # in a benchmark
    rows = profile(lambda: fn(*args), "/tmp/prof", repeats=3)
    python benchmarks/profile_summary.py /tmp/prof         # summarise a trace folder again

`profile` runs the (already compiled) call `repeats` times under `jax.profiler.trace`, then reads
the `*.trace.json.gz` the profiler writes (Chrome trace format) and sums the duration of every
event on the accelerator's timelines by kernel name. On a GPU those are the CUDA kernels XLA
launched (fusions, GEMMs, convolutions, sorts); each row also carries the HLO op and the source
op name the profiler recorded for it when it did, so a fusion can be traced back to the code.
On CPU there is no device timeline: the summary is of the host's XLA op events instead.
No tensorboard or xprof is needed.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys


def _latest_trace(log_dir: str) -> str:
    files = glob.glob(os.path.join(log_dir, "plugins", "profile", "*", "*.trace.json.gz"))
    if not files:
        raise FileNotFoundError(f"{log_dir}: no plugins/profile/*/*.trace.json.gz (was the "
                                "trace written?)")
    return max(files, key=os.path.getmtime)


def hlo_sources(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> "op_name @ file:line" from a compiled module's text
    (`jitted.lower(...).compile().as_text()`), for the instructions that carry metadata."""
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{([^}]*)\}", hlo_text, re.M):
        meta = m.group(2)
        op = re.search(r'op_name="([^"]*)"', meta)
        src = re.search(r'source_file="([^"]*)"', meta)
        line = re.search(r"source_line=(\d+)", meta)
        where = f"{os.path.basename(src.group(1))}:{line.group(1)}" if src and line else ""
        out[m.group(1)] = f"{op.group(1)[-90:] if op else ''} @ {where}".strip(" @")
    return out


def summarise(log_dir: str, top: int = 25, hlo_text: str | None = None) -> dict:
    """Per-kernel totals of the newest trace under `log_dir` (a `jax.profiler.trace` folder)."""
    path = _latest_trace(log_dir)
    with gzip.open(path, "rb") as f:
        trace = json.load(f)
    events = trace.get("traceEvents", [])
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {p for p, n in pname.items() if "/device:" in n and "CPU" not in n.upper()}
    if device_pids:
        spans = [e for e in events if e.get("ph") == "X" and e["pid"] in device_pids]
        where = "device"
    else:  # CPU: the XLA op events on the host threads (those that name their HLO op)
        spans = [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {})]
        where = "host"
    # A GPU trace puts the kernels on "Stream" threads and the enclosing XLA op / module spans
    # on threads of their own: keep the kernels, or everything if no thread is named so.
    tname = {(e["pid"], e.get("tid")): e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
    if where == "device":
        streams = [e for e in spans if "stream" in tname.get((e["pid"], e.get("tid")), "").lower()]
        spans = streams or spans
    total = sum(e.get("dur", 0.0) for e in spans)
    by = collections.defaultdict(lambda: {"us": 0.0, "count": 0, "args": {}})
    for e in spans:
        row = by[e.get("name", "?")]
        row["us"] += e.get("dur", 0.0)
        row["count"] += 1
        if not row["args"]:
            row["args"] = {k: str(v)[:160] for k, v in e.get("args", {}).items()
                           if k in ("hlo_op", "hlo_module", "long_name", "tf_op", "name",
                                    "source", "kernel_details")}
    rows = sorted(({"kernel": k, **v} for k, v in by.items()), key=lambda r: -r["us"])
    if hlo_text:
        src = hlo_sources(hlo_text)
        for r in rows:
            op = r["args"].get("hlo_op") or r["kernel"]
            if op in src:
                r["args"]["source"] = src[op]
    # Coarse shares over every kernel: by the primitive its source op ends in (conv, dot, reduce,
    # select, ...) and by the module path's first named scope below the jit (backbone, ...).
    by_prim, by_scope = collections.Counter(), collections.Counter()
    for r in rows:
        src = r["args"].get("source", "").split(" @ ")[0]
        parts = [p for p in src.split("/") if p]
        by_prim[parts[-1] if parts else "?"] += r["us"]
        named = [p for p in parts[1:-1] if not p.startswith(("jvp(", "transpose(", "vmap(", "jit("))]
        by_scope["/".join(named[:2]) or "?"] += r["us"]

    def shares(c):
        return [(k, v / total if total else 0.0) for k, v in c.most_common(10)]

    return {"trace": path, "where": where, "total_us": total, "kernels": len(rows),
            "rows": [dict(r, share=r["us"] / total if total else 0.0) for r in rows[:top]],
            "by_primitive": shares(by_prim), "by_scope": shares(by_scope)}


def print_summary(s: dict, title: str = "") -> None:
    print(f"--- profile {title}: {s['where']} time {s['total_us'] / 1e3:.2f} ms over "
          f"{s['kernels']} distinct kernels ({s['trace']})", flush=True)
    if s.get("by_primitive"):
        print("  by primitive: " + ", ".join(f"{k} {v:.0%}" for k, v in s["by_primitive"]))
        print("  by scope:     " + ", ".join(f"{k} {v:.0%}" for k, v in s["by_scope"]))
    for r in s["rows"]:
        extra = " ".join(f"{k}={v}" for k, v in r["args"].items())
        print(f"  {r['share']:6.1%} {r['us'] / 1e3:9.3f} ms  x{r['count']:<5d} "
              f"{r['kernel'][:70]}  {extra}", flush=True)


def profile(call, log_dir: str, repeats: int = 3, top: int = 25, title: str = "",
            hlo_text: str | None = None) -> dict:
    """Run `call()` (compiled already) `repeats` times under the profiler; print and return the
    per-kernel summary (times are totals over the repeats). With the compiled module's text,
    each kernel is annotated with the source op it came from."""
    import jax

    jax.block_until_ready(call())  # make sure nothing compiles inside the trace
    with jax.profiler.trace(log_dir):
        out = None
        for _ in range(repeats):
            out = call()
        jax.block_until_ready(out)
    s = summarise(log_dir, top, hlo_text)
    s["repeats"] = repeats
    print_summary(s, title)
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("log_dir")
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args(argv)
    print_summary(summarise(a.log_dir, a.top), a.log_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
