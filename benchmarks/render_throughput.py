"""Camera frames/s of sims.render for worlds x resolutions, 3 cameras per world.

    python benchmarks/render_throughput.py --quick            # CPU: worlds (1, 64), 32^2 and 64^2
    python benchmarks/render_throughput.py                    # worlds (1, 64, 1024, 4096) x (32..224)
    python benchmarks/render_throughput.py --scene real       # sims.make('bottle_recovery') instead
    python benchmarks/render_throughput.py --png /tmp/cams.png  # also save world 0's cameras

The synthetic scene is built from an MJCF string below: a carriage on X/Z slides carrying a 7-joint
arm of capsules and boxes with a box gripper, two head cameras and a wrist camera; 3 cabinets x 6
shelf boards (boxes, with side and back panels); 10 standing bottles per level (body + neck
cylinders); one fallen bottle; a floor plane. Each world gets a different random rail/arm pose, so
the cameras see different parts of the shelf. Frames/s counts camera frames (worlds x 3 / time),
best of --repeats calls after a warm-up call. The xla_* figures are XLA's own cost analysis of the
compiled program for the first world count; it counts a loop body once (not per trip), so they
undercount the per-candidate work (see ARCHITECTURE.md for the hand count).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import platform
import sys
import time

import sims  # noqa: F401  (sets XLA_FLAGS before jax is imported)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sims import render
from jaxact._files import atomic_write_json
from jaxact._cli import OneLineParser

CAMERAS = ("head_left", "head_right", "wrist")


def _bottles_xml(cab_x: float, level_z: float, rng: np.random.Generator, skip: int | None) -> str:
    out = []
    for i in range(10):
        if i == skip:
            continue
        x = cab_x - 0.4 + 0.085 * i + 0.04
        c = rng.uniform(0.15, 0.95, 3)
        r = f"{c[0]:.2f} {c[1]:.2f} {c[2]:.2f} 1"
        out.append(
            f'<geom type="cylinder" pos="{x:.3f} 0.72 {level_z + 0.09:.3f}" size="0.03 0.08" rgba="{r}"/>'
            f'<geom type="cylinder" pos="{x:.3f} 0.72 {level_z + 0.195:.3f}" size="0.012 0.025" rgba="{r}"/>'
        )
    return "".join(out)


def synthetic_scene_xml(seed: int = 0) -> str:
    rng = np.random.default_rng(seed)
    shelf = []
    levels = [0.15 + 0.34 * k for k in range(6)]
    for cab_x in (-0.95, 0.0, 0.95):
        shelf.append(f'<geom type="box" pos="{cab_x} 0.95 1.05" size="0.46 0.01 1.05" rgba=".55 .45 .35 1"/>')
        for side in (-0.46, 0.46):
            shelf.append(f'<geom type="box" pos="{cab_x + side} 0.775 1.05" size="0.01 0.175 1.05" rgba=".5 .4 .3 1"/>')
        for k, z in enumerate(levels):
            shelf.append(f'<geom type="box" pos="{cab_x} 0.775 {z}" size="0.45 0.175 0.01" rgba=".7 .6 .45 1"/>')
            skip = 4 if (cab_x == 0.0 and k == 2) else None
            shelf.append(_bottles_xml(cab_x, z + 0.01, rng, skip))
    fallen_z = levels[2] + 0.01 + 0.03
    fallen = (
        f'<body name="fallen" pos="0.02 0.74 {fallen_z:.3f}" euler="0 90 20"><freejoint/>'
        '<geom type="cylinder" size="0.03 0.08" rgba=".9 .2 .2 1"/>'
        '<geom type="cylinder" pos="0 0 0.105" size="0.012 0.025" rgba=".9 .2 .2 1"/></body>'
    )
    # 7-joint arm pointing +y at the shelf; camera -z points +y with xyaxes "1 0 0 0 0 1".
    arm = """
      <body name="link1" pos="0 0.12 0"><joint name="arm_1" axis="0 0 1" range="-3 3"/>
        <geom type="capsule" fromto="0 0 0 0 0.12 0" size="0.045" rgba=".85 .85 .88 1"/>
        <body name="link2" pos="0 0.12 0"><joint name="arm_2" axis="1 0 0" range="-2 2"/>
          <geom type="capsule" fromto="0 0 0 0 0.22 0" size="0.04" rgba=".3 .3 .35 1"/>
          <body name="link3" pos="0 0.22 0"><joint name="arm_3" axis="0 1 0" range="-3 3"/>
            <geom type="box" pos="0 0.05 0" size="0.04 0.05 0.04" rgba=".85 .85 .88 1"/>
            <body name="link4" pos="0 0.1 0"><joint name="arm_4" axis="1 0 0" range="-2.5 2.5"/>
              <geom type="capsule" fromto="0 0 0 0 0.2 0" size="0.035" rgba=".3 .3 .35 1"/>
              <body name="link5" pos="0 0.2 0"><joint name="arm_5" axis="0 1 0" range="-3 3"/>
                <geom type="box" pos="0 0.04 0" size="0.035 0.04 0.035" rgba=".85 .85 .88 1"/>
                <body name="link6" pos="0 0.08 0"><joint name="arm_6" axis="1 0 0" range="-2 2"/>
                  <geom type="capsule" fromto="0 0 0 0 0.08 0" size="0.03" rgba=".3 .3 .35 1"/>
                  <body name="link7" pos="0 0.08 0"><joint name="arm_7" axis="0 1 0" range="-3 3"/>
                    <geom type="box" pos="0 0.015 0" size="0.05 0.015 0.03" rgba=".2 .2 .2 1"/>
                    <camera name="wrist" pos="0 0.02 0.05" xyaxes="1 0 0 0 0 1" fovy="75"/>
                    <body name="finger_l" pos="0.03 0.07 0"><joint name="gripper" type="slide" axis="1 0 0" range="0 0.03"/>
                      <geom type="box" size="0.008 0.04 0.02" rgba=".1 .1 .1 1"/></body>
                    <body name="finger_r" pos="-0.03 0.07 0">
                      <geom type="box" size="0.008 0.04 0.02" rgba=".1 .1 .1 1"/></body>
                  </body></body></body></body></body></body></body>"""
    return f"""<mujoco model="render_bench">
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 1" rgba=".75 .75 .72 1"/>
    <geom type="box" pos="0 0.0 0.02" size="1.6 0.04 0.02" rgba=".4 .4 .45 1"/>
    {''.join(shelf)}
    {fallen}
    <body name="carriage" pos="0 0 0.3">
      <joint name="rail_x" type="slide" axis="1 0 0" range="-1.2 1.2"/>
      <joint name="rail_z" type="slide" axis="0 0 1" range="0 1.6"/>
      <geom type="box" size="0.18 0.08 0.1" rgba=".25 .35 .55 1"/>
      <camera name="head_left" pos="-0.05 0.09 0.16" xyaxes="1 0 0 0 0.26 0.97" fovy="60"/>
      <camera name="head_right" pos="0.05 0.09 0.16" xyaxes="1 0 0 0 0.26 0.97" fovy="60"/>
      <geom type="sphere" pos="0 0.05 0.16" size="0.05" rgba=".9 .9 .9 1"/>
      {arm}
    </body>
  </worldbody>
</mujoco>"""


def _synthetic(num_worlds: int, seed: int):
    mj_model = mujoco.MjModel.from_xml_string(synthetic_scene_xml(seed))
    mx = mjx.put_model(mj_model)
    rng = np.random.default_rng(seed + 1)
    lo, hi = mj_model.jnt_range[:, 0], mj_model.jnt_range[:, 1]
    limited = mj_model.jnt_limited.astype(bool)
    qpos = np.tile(mj_model.qpos0, (num_worlds, 1))
    for j in range(mj_model.njnt):
        if limited[j]:
            a = mj_model.jnt_qposadr[j]
            span = hi[j] - lo[j]
            mid = 0.5 * (lo[j] + hi[j])
            # Rails anywhere, arm joints near the middle so the wrist mostly looks at the shelf.
            scale = 1.0 if j < 2 else 0.25
            qpos[:, a] = mid + scale * span * (rng.uniform(size=num_worlds) - 0.5)
    data = jax.vmap(lambda q: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q)))(jnp.asarray(qpos, jnp.float32))
    cams = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMERAS)
    return mj_model, mx, data, cams


def _time(fn, *args, repeats: int):
    out = fn(*args)
    jax.block_until_ready(out)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_synthetic(worlds, sizes, repeats, png, seed=0):
    rows = []
    mj_model, mx, data_all, cams = _synthetic(max(worlds), seed)
    scene = render.make_scene(mj_model)
    counts = {k: len(v) for k, v in zip(render.TYPES, scene.ids)}
    print(f"scene: {mj_model.ngeom} geoms, drawn {scene.num_rendered} {counts}, tile {scene.tile}, "
          f"budget {dict(zip(render.TYPES, scene.budget))}", flush=True)
    for size in sizes:
        load = _max_tile_load(scene, mx, data_all, cams, size, worlds=min(16, max(worlds)))
        over = {k: v for k, v in load.items() if scene.budget[render.TYPES.index(k)] and
                v > scene.budget[render.TYPES.index(k)]}
        print(f"  {size}^2 max geoms per tile over 16 worlds: {load}"
              f"{'  OVER BUDGET: ' + str(over) if over else ''}", flush=True)
        fn = jax.jit(jax.vmap(lambda d: render.render_cameras(scene, mx, d, cams, size, size)))
        for nw in worlds:
            data = jax.tree_util.tree_map(lambda x: x[:nw], data_all)
            try:
                if nw == worlds[0]:
                    cost = fn.lower(data).compile().cost_analysis()
                    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
                    frames = nw * len(cams)
                    flops = cost.get("flops", float("nan")) / frames
                    nbytes = cost.get("bytes accessed", float("nan")) / frames
                else:
                    flops = nbytes = float("nan")
                t0 = time.perf_counter()
                best, out = _time(fn, data, repeats=repeats)
                first = time.perf_counter() - t0
                fps = nw * len(cams) / best
                row = dict(worlds=nw, size=size, frames_per_s=fps, s_per_call=best,
                           compile_and_first_s=first, xla_flops_per_frame_loop_bodies_once=flops,
                           xla_bytes_per_frame_loop_bodies_once=nbytes)
                if png and nw == worlds[0] and size == max(sizes):
                    render.save_png(png, np.asarray(out[0]))
            except Exception as e:  # noqa: BLE001  (an OOM at 4096 x 224^2 is a result too)
                row = dict(worlds=nw, size=size, error=f"{type(e).__name__}: {str(e)[:200]}")
            rows.append(row)
            print("  " + json.dumps(row), flush=True)
    return rows


def _tile_load_one(scene, mx, d, cams, size):
    """Per type, the most geoms overlapping one tile over the cameras of one world."""
    out = {}
    for c in cams:
        per = render.tile_load(scene, d.geom_xpos, d.geom_xmat, mx.geom_size, mx.geom_rgba,
                               d.cam_xpos[c], d.cam_xmat[c], mx.cam_fovy[c], size, size)
        for k, v in per.items():
            out[k] = jnp.maximum(out.get(k, 0), v.max())
    return out


def _max_tile_load(scene, mx, data_all, cams, size, worlds):
    data = jax.tree_util.tree_map(lambda x: x[:worlds], data_all)
    res = jax.jit(jax.vmap(lambda d: _tile_load_one(scene, mx, d, cams, size)))(data)
    return {k: int(v.max()) for k, v in res.items()}


def bench_real(worlds, sizes, repeats, png, tiles=(None,), unrolls=(None,), profile_dir=None):
    """The env's own scene: sims.make('bottle_recovery'), different layouts per world."""
    if not hasattr(sims, "make"):
        raise SystemExit("--scene real needs sims.make (sims/env.py), which is not available")
    rows = []
    env = sims.make("bottle_recovery", image_size=None)
    mj_model = env.mj_model
    scene = env.render_scene  # the budgets env.observe renders with
    cams = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMERAS)
    counts = {k: len(v) for k, v in zip(render.TYPES, scene.ids)}
    print(f"scene: {mj_model.ngeom} geoms, drawn {scene.num_rendered} {counts}, tile {scene.tile}, "
          f"budget {dict(zip(render.TYPES, scene.budget))}", flush=True)
    nmax = max(worlds)
    keys = jax.random.split(jax.random.PRNGKey(0), nmax)
    layouts = jax.vmap(lambda k: env.sample_layout(k, split="id", environment="A"))(keys)
    states = jax.jit(jax.vmap(env.reset))(keys, layouts)
    models = jax.vmap(env.world_model)(states.layout)
    # Tuning sweeps (--tile, --unroll): every combination is its own compiled renderer.
    for tile, unroll, size in itertools.product(tiles, unrolls, sizes):
        sc = dataclasses.replace(env.render_scene, tile=tile) if tile else env.render_scene
        render._SCAN_UNROLL = unroll  # None: the renderer's per-backend default
        load = _max_tile_load_models(sc, models, states.data, cams, size, min(16, nmax))
        print(f"  {size}^2 tile {sc.tile} unroll {render._SCAN_UNROLL or 'default'}: max geoms per "
              f"tile over {min(16, nmax)} worlds: {load}", flush=True)
        fn = jax.jit(jax.vmap(lambda m, d, sc=sc: render.render_cameras(sc, m, d, cams, size, size)))
        for nw in worlds:
            m, d = jax.tree_util.tree_map(lambda x: x[:nw], (models, states.data))
            try:
                t0 = time.perf_counter()
                best, out = _time(fn, m, d, repeats=repeats)
                first = time.perf_counter() - t0
                row = dict(worlds=nw, size=size, tile=sc.tile, unroll=render._SCAN_UNROLL,
                           frames_per_s=nw * len(cams) / best,
                           s_per_call=best, compile_and_first_s=first)
                if profile_dir and nw == worlds[0]:
                    from profile_summary import profile
                    tag = f"tile {sc.tile} unroll {render._SCAN_UNROLL or 'default'}"
                    row["profile"] = profile(
                        lambda: fn(m, d), f"{profile_dir}/{tag.replace(' ', '_')}_{size}",
                        title=f"{nw} worlds {size}^2 {tag}",
                        hlo_text=fn.lower(m, d).compile().as_text())["rows"][:15]
                if png and nw == worlds[0] and size == max(sizes):
                    render.save_png(png, np.asarray(out[0]))
            except Exception as e:  # noqa: BLE001
                row = dict(worlds=nw, size=size, error=f"{type(e).__name__}: {str(e)[:200]}")
            rows.append(row)
            print("  " + json.dumps(row), flush=True)
    return rows


def _max_tile_load_models(scene, models, datas, cams, size, worlds):
    m, d = jax.tree_util.tree_map(lambda x: x[:worlds], (models, datas))
    load = jax.jit(jax.vmap(lambda mx, dd: _tile_load_one(scene, mx, dd, cams, size)))
    return {k: int(v.max()) for k, v in load(m, d).items()}


def main(argv=None):
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="CPU-sized: worlds (1, 64), sizes (32, 64)")
    p.add_argument("--scene", choices=("synthetic", "real"), default="synthetic")
    p.add_argument("--worlds", type=int, nargs="*", default=None)
    p.add_argument("--sizes", type=int, nargs="*", default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--png", default=None, help="save world 0's cameras at the largest size here")
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    p.add_argument("--unroll", type=int, nargs="*", default=None,
                   help="candidate slots per loop iteration of the hit search (tuning knob; "
                        "several values: a sweep, real scene only)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="real scene: profile the first world count of each setting (trace in DIR)")
    p.add_argument("--tile", type=int, nargs="*", default=None,
                   help="real scene: override the env scene's tile size (sweep; budgets kept)")
    a = p.parse_args(argv)
    if a.unroll and (len(a.unroll) > 1 or a.tile) and a.scene != "real":
        raise SystemExit("--unroll sweeps and --tile are for --scene real")
    if a.unroll:
        render._SCAN_UNROLL = a.unroll[0]
    worlds = tuple(a.worlds or ((1, 64) if a.quick else (1, 64, 1024, 4096)))
    sizes = tuple(a.sizes or ((32, 64) if a.quick else (32, 64, 128, 224)))
    repeats = a.repeats or (3 if a.quick else 10)
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform} ({dev.device_kind}); host {platform.node()} "
          f"{platform.processor() or platform.machine()}; python {sys.version.split()[0]}", flush=True)
    if a.scene == "real":
        rows = bench_real(worlds, sizes, repeats, a.png, tuple(a.tile or (None,)),
                          tuple(a.unroll or (None,)), a.profile)
    else:
        rows = bench_synthetic(worlds, sizes, repeats, a.png)
    if a.json:
        atomic_write_json(a.json, dict(device=str(dev.device_kind), unroll=render._SCAN_UNROLL,
                                       rows=rows))


if __name__ == "__main__":
    main()
