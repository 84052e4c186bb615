"""Which collision shape for the fallen bottle? MJX step cost of capsule / box / convex bottles.

    python benchmarks/bottle_shapes.py --batch 64 --steps 50

A minimal scene with only the contacts that matter for the bottle: a board (box) it lies on
and two box finger pads squeezing it, the bottle being a free body with one of:
  capsule+feet  capsule plus 4 small foot spheres (stands stably on its flat bottom)
  capsule       capsule alone (a rounded bottom: cannot stand upright)
  box           square-section box
  convex32      16-sided prism mesh (32 vertices), the closest to a cylinder MJX supports
Reports compile time and steady-state time per batched mjx.step; writes JSON (--json).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import sims  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402

R, H = 0.0325, 0.205


def _shape_xml(kind: str) -> tuple[str, str, list[str]]:
    if kind == "box":
        return "", f'<geom name="s0" type="box" size="{R} {R} {H / 2}"/>', ["s0"]
    if kind == "convex32":
        verts = []
        for z in (-H / 2, H / 2):
            for i in range(16):
                a = 2 * math.pi * i / 16
                verts += [R * math.cos(a), R * math.sin(a), z]
        asset = f'<asset><mesh name="prism" vertex="{" ".join(f"{v:.5f}" for v in verts)}"/></asset>'
        return asset, '<geom name="s0" type="mesh" mesh="prism"/>', ["s0"]
    cap = f'<geom name="s0" type="capsule" size="{R} {H / 2 - R - 0.004}"/>'
    if kind == "capsule":
        return "", cap, ["s0"]
    feet = "".join(
        f'<geom name="s{i + 1}" type="sphere" size="0.004" pos="{(R - 0.006) * math.cos(a):.5f} '
        f'{(R - 0.006) * math.sin(a):.5f} {-H / 2 + 0.004}"/>'
        for i, a in enumerate((0, math.pi / 2, math.pi, 1.5 * math.pi)))
    return "", cap + feet, ["s0", "s1", "s2", "s3", "s4"]


def scene(kind: str) -> str:
    asset, geoms, names = _shape_xml(kind)
    pairs = "".join(f'<pair geom1="{g}" geom2="board"/>' for g in names)
    pairs += "".join(f'<pair geom1="s0" geom2="{p}" condim="4"/>' for p in ("pad_l", "pad_r"))
    return f"""<mujoco>
  <option timestep="0.004" integrator="implicitfast" solver="Newton" iterations="10" ls_iterations="10"
          cone="elliptic" impratio="10"/>
  {asset}
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="board" type="box" size="0.4 0.2 0.01" pos="0 0 -0.01"/>
    <body name="pads" mocap="true" pos="0 0 {R}">
      <geom name="pad_l" type="box" size="0.015 0.006 0.022" pos="0 {R + 0.0058} 0"/>
      <geom name="pad_r" type="box" size="0.015 0.006 0.022" pos="0 {-R - 0.0058} 0"/>
    </body>
    <body name="bottle" pos="0 0 {R + 0.0005}" quat="0.7071068 0 0.7071068 0">
      <freejoint/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.002 0.0003"/>
      {geoms}
    </body>
  </worldbody>
  <contact>{pairs}</contact>
</mujoco>"""


def measure(kind: str, batch: int, steps: int) -> dict:
    m = mujoco.MjModel.from_xml_string(scene(kind))
    mx = mjx.put_model(m, impl="jax")
    d = jax.vmap(lambda _: mjx.make_data(mx))(jax.numpy.arange(batch))
    d = d.replace(qpos=jax.numpy.broadcast_to(mx.qpos0, d.qpos.shape))

    @jax.jit
    def run(d):
        return jax.lax.fori_loop(0, steps, lambda _, x: jax.vmap(mjx.step, in_axes=(None, 0))(mx, x), d)

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(d))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(out))
    dt = time.perf_counter() - t0
    z = float(out.qpos[0, 2])
    return {"shape": kind, "batch": batch, "steps": steps, "first_call_s": round(compile_s, 2),
            "us_per_batched_step": 1e6 * dt / steps, "physics_steps_per_s": batch * steps / dt,
            "ncon": int(out._impl.contact.dist.shape[-1]), "bottle_z_after": z}


def main(argv=None) -> None:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--shapes", nargs="+", default=["capsule+feet", "capsule", "box", "convex32"])
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    print(f"backend={jax.default_backend()} batch={args.batch}")
    print(f"{'shape':>13} {'first call s':>12} {'us/step':>9} {'steps/s':>10} {'ncon':>5}")
    for k in args.shapes:
        r = measure(k, args.batch, args.steps)
        rows.append(r)
        print(f"{k:>13} {r['first_call_s']:>12} {r['us_per_batched_step']:>9.0f} "
              f"{r['physics_steps_per_s']:>10.4g} {r['ncon']:>5}", flush=True)
    path = args.json or os.path.join(os.path.dirname(__file__), f"bottle_shapes_{jax.default_backend()}.json")
    atomic_write_json(path, {"benchmark": "bottle_shapes",
                             "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                             "machine": platform.platform(), "backend": jax.default_backend(),
                             "rows": rows}, indent=2)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
