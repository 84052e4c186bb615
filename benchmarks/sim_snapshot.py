"""Save a PNG of the three cameras for a few layouts (a visual check of robot, shelf, bottle).

    python benchmarks/sim_snapshot.py --size 128 --out benchmarks/sim_snapshot.png

Rows: environment A / ID, environment B / ID, the OOD cabinet with the unseen bottle type, each
at reset and after a scripted reach over the bottle; columns: head_left, head_right, wrist.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile
import zlib

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import sims  # noqa: E402  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sims import kinematics as kin  # noqa: E402
from sims import layouts, world  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402


def write_png(path: str, rgb: np.ndarray) -> None:
    """Minimal RGB8 PNG writer (no image library needed); atomic via a temp file."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[i].tobytes() for i in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)) or ".", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(png)
    os.replace(tmp, path)


def main(argv=None) -> None:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "sim_snapshot.png"))
    args = p.parse_args(argv)
    env = sims.make("bottle_recovery", image_size=args.size)
    lays = [layouts.make_layout(0, 1, 2, 0, 0.05, 0.3), layouts.make_layout(1, 0, 3, 1, -0.1, np.pi - 0.2),
            layouts.make_layout(1, world.OOD_CABINET, 1, world.OOD_BOTTLE_TYPES[0], 0.1, 0.1)]
    lay = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *lays)
    n = len(lays)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n), lay)
    frames = [jax.jit(jax.vmap(env.observe))(state)["images"]]
    # Reach over the bottle (8 cm above it, fingers open) so the wrist camera looks down at it.
    target = lay.bottle_pos.at[:, 2].add(0.08)
    q = jax.jit(jax.vmap(lambda l, q, t: kin.solve_ik(env.facts, env.world_model(l), q, t, kin.grasp_frame(
        (0, 0, -1), (0, 1, 0)))))(lay, state.data.qpos, target)
    step = jax.jit(jax.vmap(env.step))
    a0, a1 = jax.vmap(env.joint_state)(state), q[:, env.qpos_ids]
    for i in range(60):
        state = step(state, a0 + min(1.0, (i + 1) / 40) * (a1 - a0))
    frames.append(jax.jit(jax.vmap(env.observe))(state)["images"])
    rows = []
    for w in range(n):
        for f in frames:
            rows.append(np.concatenate([np.asarray(f[c][w]) for c in env.cameras], axis=1))
    write_png(args.out, np.concatenate(rows, axis=0))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
