"""`python -m jaxact.train`: the training CLI (an entry point: the top layer, which may use the
simulator). With no flags it is the CPU quickstart, the README's main job: it makes the small
quickstart dataset with the embedded simulator if it is missing, trains, evaluates the policy
on a small ID + OOD sample of simulated episodes (Tables I and II with the scripted expert's row
beside them) and exports it to a numpy-only policy file.

    python -m jaxact.train                          # the CPU quickstart on the simulator's data
    python -m jaxact.train --preset paper --dataset DIR --vit-weights dinov2-small.safetensors
    python -m jaxact.train --out runs/x --resume    # continue exactly where runs/x stopped
    python -m jaxact.train --feedback-rounds 2      # then 2 rounds of python -m jaxact.feedback

Only the default quickstart dataset path is ever generated: any other --dataset that does not
exist is an error (a mistyped path must not start a simulation).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Sequence

import jaxact  # noqa: F401  (XLA flags before jax)
from jaxact.config import TrainConfig, build_parser, preset

QUICKSTART = TrainConfig()  # the dataclass defaults are the quickstart


def _is_main_job(cfg: TrainConfig) -> bool:
    # --feedback-rounds K only adds feedback rounds after it.
    return dataclasses.replace(cfg, feedback_rounds=0) == QUICKSTART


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


def parse(argv: Sequence[str] | None = None) -> TrainConfig:
    """The CLI's config: flags over the preset (TrainConfig checks the values, naming the flag),
    then what the run needs of the files it names (`TrainConfig.check_run_inputs`)."""
    given = vars(build_parser().parse_args(argv))
    name = given.pop("preset", "quickstart")
    cfg = preset(name, **given)
    cfg.check_run_inputs()
    return cfg


def main(argv=None) -> int:
    from jaxact import train

    try:
        cfg = parse(argv)
        if _is_main_job(cfg) and _has_checkpoints(cfg.out):
            # The README's main job is safe to run again: it continues (or finds finished) the
            # run it made before instead of refusing.
            steps = _has_checkpoints(cfg.out)
            print(f"jaxact.train: {cfg.out} already holds checkpoints {steps}; continuing that "
                  f"run (--resume)")
            cfg = dataclasses.replace(cfg, resume=True)
        times = train.PhaseTimes()
        with times.phase("dataset"):
            ensure_quickstart_dataset(cfg)
        with times.phase("training"):
            result = train.run(cfg)
        if _is_main_job(dataclasses.replace(cfg, resume=False)) and result.status == "done":
            finish_main_job(cfg, times=times)
            print(f"jaxact.train: the main job took {times.summary()}")
        if cfg.feedback_rounds and result.status == "done":
            # The shortcut for `python -m jaxact.feedback --run OUT --rounds K` (its defaults).
            from jaxact import feedback

            feedback.run(feedback.FeedbackConfig(run=cfg.out, rounds=cfg.feedback_rounds,
                                                 progress=cfg.progress))
    except ValueError as e:
        print(f"jaxact.train: {e}", file=sys.stderr)
        return 2
    return result.exit_code


# The main job's evaluation: small enough for 2 CPU cores (each split's episodes run as one
# batch; a rollout compiles in a few minutes there). 500 control steps = 10 s of simulated time,
# the scripted task's nominal duration (the full timeout is 30 s).
QUICKSTART_EVAL = dict(episodes=8, batch=8, exec="chunk:10", steps=500, split="all")


def finish_main_job(cfg: TrainConfig, log=print, times=None) -> None:
    """Evaluate the quickstart policy in the simulator and export it for the robot (`times`:
    a `jaxact.train.PhaseTimes` that gets the two phases)."""
    from jaxact import evaluate, export
    from jaxact.train import PhaseTimes

    times = times or PhaseTimes()
    out = Path(cfg.out)
    log(f"\njaxact.train: evaluating {out} in the simulator "
        f"({QUICKSTART_EVAL['episodes']} ID + {QUICKSTART_EVAL['episodes']} OOD episodes, "
        f"{QUICKSTART_EVAL['exec']}, {QUICKSTART_EVAL['steps']} control steps each) ...")
    with times.phase("evaluation"):
        evaluate.evaluate(evaluate.EvalConfig(checkpoint=str(out), out=str(out / "eval"),
                                              **QUICKSTART_EVAL), log=log)
    path = out / "policy.npz"
    with times.phase("export"):
        result = export.export(out, path, exec=QUICKSTART_EVAL["exec"])
    log(f"jaxact.train: exported the policy to {path} ({result.bytes / 1e6:.2f} MB, numpy "
        f"only; targets within {result.parity['targets_max_abs_diff']:.2g} of the JAX policy). "
        f"Run it on the robot with jaxact.numpy_policy.NumpyPolicy.load('{path}')")


if __name__ == "__main__":
    sys.exit(main())
