"""Synthetic rail-robot episodes for tests, benchmarks and examples (not a simulator).

The trajectories have the structure the encodings care about: each episode starts at a rail
position drawn around a cabinet (X) and shelf level (Z), the X rail barely moves within the
episode (as in the paper's Fig. 6) and the Z rail moves a few centimetres; the arm follows smooth
curves; the F/T sensor has a per-episode offset (zeroed by the pipeline) plus a contact bump.
"""

from __future__ import annotations

import numpy as np

from jaxact.spec import GHOST, RobotSpec


def make_episode(
    rng: np.random.Generator,
    length: int,
    spec: RobotSpec = GHOST,
    image_shape: tuple[int, int] | None = None,
    cabinet: int = 0,
    level: int = 0,
    environment: str = "A",
) -> dict:
    d = spec.state_dim
    t = np.linspace(0.0, 1.0, length, dtype=np.float64)[:, None]
    state = np.zeros((length, d))
    x0 = 0.6 * cabinet + rng.uniform(-0.15, 0.15)
    z0 = 0.35 * level + 0.2 + rng.uniform(-0.02, 0.02)
    rails = list(spec.rail_dims)
    if rails:
        state[:, rails[0]] = x0 + 1e-5 * np.sin(6 * t[:, 0] + rng.uniform(0, 6))
    if len(rails) > 1:
        state[:, rails[1]] = z0 + 0.05 * np.sin(np.pi * t[:, 0])
    others = [i for i in range(d) if i not in rails]
    phase = rng.uniform(0, 2 * np.pi, len(others))
    amp = rng.uniform(0.1, 0.6, len(others))
    state[:, others] = amp * np.sin(2 * np.pi * t + phase)
    # Targets lead the state by one step (a position controller's setpoint).
    action = np.concatenate([state[1:], state[-1:]], 0) + rng.normal(0, 1e-3, (length, d))
    ep = {
        "state": state.astype(np.float32),
        "action": action.astype(np.float32),
        "meta": {"environment": environment, "cabinet": int(cabinet), "level": int(level)},
    }
    if spec.has_ft:
        bump = np.exp(-((t - 0.5) ** 2) / 0.01)
        ft = rng.normal(0, 2.0, (1, 6)) + bump * rng.normal(0, 5.0, (1, 6))
        ep["ft"] = (ft + rng.normal(0, 0.05, (length, 6))).astype(np.float32)
    if image_shape is not None:
        h, w = image_shape
        base = rng.integers(0, 256, (len(spec.cameras), 1, h, w, 3), dtype=np.uint8)
        drift = (np.arange(length, dtype=np.uint8) * 3)[:, None, None, None]
        ep["images"] = {c: base[i] + drift for i, c in enumerate(spec.cameras)}
    return ep


def make_episodes(
    n: int,
    length: int | tuple[int, int] = 60,
    spec: RobotSpec = GHOST,
    image_shape: tuple[int, int] | None = None,
    seed: int = 0,
    cabinets: int = 3,
    levels: int = 3,
) -> list[dict]:
    """n episodes over a grid of cabinets x levels in environments A/B (length fixed or a range)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = length if isinstance(length, int) else int(rng.integers(length[0], length[1] + 1))
        out.append(
            make_episode(rng, T, spec, image_shape, cabinet=i % cabinets,
                         level=(i // cabinets) % levels, environment="AB"[i % 2])
        )
    return out
