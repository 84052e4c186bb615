"""The robot's facts that every stage must agree on: joint order, rail dims, cameras, rate.

One `RobotSpec` is the single source of truth. The simulator builds its model from it, the
dataset writer stores it in `meta.json`, training stores it in the checkpoint metadata and the
exported numpy policy reads it back. Pure Python (no jax): the numpy policy imports it too.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

FT_DIM = 6  # force (3) + torque (3) at the wrist


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    joint_names: tuple[str, ...]
    rail_dims: tuple[int, ...]
    cameras: tuple[str, ...]
    fps: float
    has_ft: bool = True
    # (lower, upper) of every joint's position target, in joint_names order; None = unknown
    # (the policy's safety envelope then falls back to the range seen in the training data).
    joint_limits: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        if self.joint_limits is not None:
            limits = tuple((float(lo), float(hi)) for lo, hi in self.joint_limits)
            if len(limits) != len(self.joint_names) or any(lo > hi for lo, hi in limits):
                raise ValueError(
                    f"RobotSpec: joint_limits must give (lower <= upper) for each of the "
                    f"{len(self.joint_names)} joints, got {self.joint_limits}")
            object.__setattr__(self, "joint_limits", limits)
        object.__setattr__(self, "rail_dims", tuple(int(d) for d in self.rail_dims))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError(f"RobotSpec: joint names must be unique, got {self.joint_names}")
        bad = [d for d in self.rail_dims if not 0 <= d < self.state_dim]
        if bad:
            raise ValueError(
                f"RobotSpec: rail dims {bad} out of range for a {self.state_dim}-D state "
                f"(expected indices in [0, {self.state_dim}))"
            )
        if self.fps <= 0:
            raise ValueError(f"RobotSpec: fps must be positive, got {self.fps}")

    @property
    def state_dim(self) -> int:
        return len(self.joint_names)

    @property
    def action_dim(self) -> int:
        # Actions are target joint positions: same components as the state.
        return len(self.joint_names)

    @property
    def ft_dim(self) -> int:
        return FT_DIM if self.has_ft else 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "joint_names": list(self.joint_names),
            "rail_dims": list(self.rail_dims),
            "cameras": list(self.cameras),
            "fps": self.fps,
            "has_ft": self.has_ft,
            "joint_limits": None if self.joint_limits is None else [list(p) for p in self.joint_limits],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RobotSpec":
        missing = {"joint_names", "rail_dims", "cameras", "fps"} - set(d)
        if missing:
            raise ValueError(f"RobotSpec: missing keys {sorted(missing)} in {sorted(d)}")
        return cls(
            joint_names=tuple(d["joint_names"]),
            rail_dims=tuple(d["rail_dims"]),
            cameras=tuple(d["cameras"]),
            fps=float(d["fps"]),
            has_ft=bool(d.get("has_ft", True)),
            joint_limits=d.get("joint_limits"),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, s: str) -> "RobotSpec":
        return cls.from_dict(json.loads(s))


# The Ghost-style rail robot of the seed paper: X and Z rails, a 7-DoF arm, a gripper, stereo
# head cameras on the carriage and a wrist camera; teleoperated data at 50 Hz.
GHOST = RobotSpec(
    joint_names=(
        "rail_x",
        "rail_z",
        "arm_1",
        "arm_2",
        "arm_3",
        "arm_4",
        "arm_5",
        "arm_6",
        "arm_7",
        "gripper",
    ),
    rail_dims=(0, 1),
    cameras=("head_left", "head_right", "wrist"),
    fps=50.0,
    has_ft=True,
    # The simulated robot's actuator ranges (sims.mjcf builds its MJCF from these): rails in m,
    # arm in rad (Franka Panda limits), gripper finger travel in m.
    joint_limits=(
        (-0.25, 3.85),
        (0.0, 2.0),
        (-2.8973, 2.8973),
        (-1.7628, 1.7628),
        (-2.8973, 2.8973),
        (-3.0718, -0.0698),
        (-2.8973, 2.8973),
        (-0.0175, 3.7525),
        (-2.8973, 2.8973),
        (0.0, 0.045),
    ),
)
