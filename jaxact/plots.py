"""Figures. `python -m jaxact.plots dataset DIR [--out DIR]` draws the seed paper's dataset figures:

  - Fig. 4 (start_distribution.png): the start X vs Z rail position of every episode, absolute
    values, coloured by environment and marked by cabinet when the per-episode meta has them;
  - Fig. 6 (relative_trajectories.png): X and Z of 5 random episodes over time, in episode-wise
    relative values (s_t - s_0), which collapses the starts onto the origin.

Matplotlib with the Agg backend (no display needed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxact._files import atomic_target
from jaxact._cli import OneLineParser


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed): every figure of the project."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: float | None = None) -> Path:
    """Lay `fig` out, write it to `path` whole or not at all (temp file, then rename), close it."""
    fig.tight_layout()
    path = Path(path)
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    pyplot().close(fig)
    return path


def _rails(ds) -> tuple[int, int | None]:
    rails = ds.spec.rail_dims
    if not rails:
        raise ValueError(f"{ds.root}: the spec names no rail dims (nothing to plot)")
    return rails[0], (rails[1] if len(rails) > 1 else None)


def start_positions(ds) -> np.ndarray:
    """(E, D) state at every episode's first frame."""
    return np.asarray(ds.columns["state"].take(ds.episode_starts), np.float64)


def plot_start_distribution(ds, path) -> Path:
    plt = pyplot()
    x_dim, z_dim = _rails(ds)
    names = ds.spec.joint_names
    s0 = start_positions(ds)
    metas = [ds.episode_meta(i) for i in range(ds.num_episodes)]
    envs = [str(m.get("environment", "")) for m in metas]
    cabinets = [m.get("cabinet") for m in metas]
    z = s0[:, z_dim] if z_dim is not None else np.zeros(len(s0))
    fig, ax = plt.subplots(figsize=(8.0, 4.8), dpi=120)
    markers = "osD^vP*X<>"
    env_values = sorted(set(envs))
    cab_values = sorted({c for c in cabinets if c is not None}, key=str)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ei, env in enumerate(env_values):
        for ci, cab in enumerate(cab_values or [None]):
            sel = [i for i in range(len(s0)) if envs[i] == env and (cab is None or cabinets[i] == cab)]
            if not sel:
                continue
            label = ", ".join(
                p for p in ((f"env {env}" if env else ""), (f"cabinet {cab}" if cab is not None else ""))
                if p
            ) or None
            ax.scatter(s0[sel, x_dim], z[sel], s=14, alpha=0.75, color=colours[ei % len(colours)],
                       marker=markers[ci % len(markers)], label=label, edgecolors="none")
    ax.set_xlabel(f"start {names[x_dim]} (absolute)")
    ax.set_ylabel(f"start {names[z_dim]} (absolute)" if z_dim is not None else "")
    ax.set_title(f"Episode start positions on the rails ({ds.num_episodes} episodes)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, markerscale=1.2, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def random_episodes(ds, n: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(ds.num_episodes, size=min(n, ds.num_episodes), replace=False))


def relative_rail_trajectory(ds, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """(time in s (T,), rail values minus their episode-start values (T, n_rails))."""
    state = np.asarray(ds.episode(int(episode))["state"], np.float64)
    rails = list(ds.spec.rail_dims[:2])
    return np.arange(len(state)) / ds.fps, state[:, rails] - state[0, rails]


def plot_relative_trajectories(ds, path, n: int = 5, seed: int = 0) -> Path:
    plt = pyplot()
    _rails(ds)
    names = ds.spec.joint_names
    chosen = random_episodes(ds, n, seed)
    dims = list(ds.spec.rail_dims[:2])
    fig, axes = plt.subplots(len(dims), 1, figsize=(6.4, 2.6 * len(dims)), dpi=120, sharex=True,
                             squeeze=False)
    for e in chosen:
        t, rel = relative_rail_trajectory(ds, e)
        for k, ax in enumerate(axes[:, 0]):
            ax.plot(t, rel[:, k], lw=1.2, label=f"episode {int(e)}")
    for ax, d in zip(axes[:, 0], dims):
        ax.set_ylabel(f"{names[d]} - {names[d]}(0)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(f"{len(chosen)} random episodes, episode-wise relative rail values")
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("time in episode (s)")
    return save_figure(fig, path)


def dataset_figures(directory, out=None, n: int = 5, seed: int = 0) -> list[Path]:
    from jaxact.datasets.format import open_dataset

    ds = open_dataset(directory)
    out = Path(out) if out is not None else Path(directory) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_start_distribution(ds, out / "start_distribution.png"),
        plot_relative_trajectories(ds, out / "relative_trajectories.png", n=n, seed=seed),
    ]


def main(argv=None) -> int:
    p = OneLineParser(prog="python -m jaxact.plots", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dataset", help="Fig. 4 and Fig. 6 of a native dataset")
    d.add_argument("dir")
    d.add_argument("--out", default=None, help="output folder (default DIR/figures)")
    d.add_argument("--episodes", type=int, default=5, help="episodes in the trajectory figure")
    d.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    try:
        for f in dataset_figures(a.dir, a.out, n=a.episodes, seed=a.seed):
            print(f)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
