"""`python -m jaxact.train`: the training CLI (an entry point: the top layer, which may use the
simulator). With no flags it is the CPU quickstart, the README's main job: it makes the small
quickstart dataset with the embedded simulator if it is missing, then trains.

    python -m jaxact.train                          # the CPU quickstart on the simulator's data
    python -m jaxact.train --preset paper --dataset DIR --vit-weights dinov2-small.safetensors
    python -m jaxact.train --out runs/x --resume    # continue exactly where runs/x stopped

Only the default quickstart dataset path is ever generated: any other --dataset that does not
exist is an error (a mistyped path must not start a simulation).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jaxact  # noqa: F401  (XLA flags before jax)
from jaxact.config import TrainConfig, parse_args

QUICKSTART = TrainConfig()  # the dataclass defaults are the quickstart


def _is_main_job(cfg: TrainConfig) -> bool:
    return cfg == QUICKSTART


def _has_checkpoints(out: str) -> list[int]:
    d = Path(out) / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def ensure_quickstart_dataset(cfg: TrainConfig, log=print) -> None:
    """Generate the quickstart dataset at its default path if it is missing (nothing else)."""
    path = Path(cfg.dataset)
    if path.exists() or cfg.preset != "quickstart" or cfg.dataset != QUICKSTART.dataset:
        return
    from sims import collect

    log(f"making the quickstart dataset in {path} with the embedded simulator ...")
    collect.ensure_dataset(recipe="quickstart", out=str(path))


def main(argv=None) -> int:
    from jaxact import train

    cfg = parse_args(argv)
    try:
        if _is_main_job(cfg) and _has_checkpoints(cfg.out):
            # The README's main job is safe to run again: it continues (or finds finished) the
            # run it made before instead of refusing.
            steps = _has_checkpoints(cfg.out)
            print(f"jaxact.train: {cfg.out} already holds checkpoints {steps}; continuing that "
                  f"run (--resume)")
            cfg = dataclasses.replace(cfg, resume=True)
        ensure_quickstart_dataset(cfg)
        result = train.run(cfg)
    except ValueError as e:
        print(f"jaxact.train: {e}", file=sys.stderr)
        return 2
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
