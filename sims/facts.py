"""The sim's static facts, each in one place: where the joint groups sit in the GHOST order, and
the compiled model's ids and dimensions that the rubric, the IK and the expert read.

```python
from sims.facts import JOINTS
JOINTS.rails, JOINTS.arm, JOINTS.gripper      # (0, 1), (2, ..., 8), 9: positions in GHOST order
env.facts.arm_qpos, env.facts.tcp_site_id     # a TaskFacts, built once by the env
scoring.stage_flags(env.facts, data, layout)  # what sims.scoring / kinematics / expert take
```

`JOINTS` is derived from `jaxact.spec.GHOST` (the one source of the joint order and rail dims);
`TaskFacts` is built by `sims.env.BottleRecoveryEnv` from its MuJoCo model and handed to
`sims.scoring`, `sims.kinematics` and `sims.expert` instead of the env, as MuJoCo Playground
keeps a task's ids on the task: they read these few numbers, not the env's attributes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxact.spec import GHOST, RobotSpec


@dataclasses.dataclass(frozen=True)
class JointGroups:
    """Positions of the joint groups in a spec's joint order (indices into a (10,) state)."""

    rails: tuple[int, ...]  # the spec's rail dims
    arm: tuple[int, ...]
    gripper: int

    @property
    def rails_and_arm(self) -> tuple[int, ...]:
        return self.rails + self.arm


def joint_groups(spec: RobotSpec) -> JointGroups:
    """The groups of `spec`: rails = its rail dims, gripper = the joint named "gripper", arm =
    the rest. The sim needs them in that order (its actions are the concatenation of rail, arm
    and gripper targets), so any other order is refused."""
    if "gripper" not in spec.joint_names:
        raise ValueError(f"sims: the spec's joints {spec.joint_names} have no 'gripper'")
    rails = tuple(spec.rail_dims)
    gripper = spec.joint_names.index("gripper")
    arm = tuple(i for i in range(spec.state_dim) if i not in rails and i != gripper)
    if rails + arm + (gripper,) != tuple(range(spec.state_dim)):
        raise ValueError(f"sims: expected the joints ordered rails, arm, gripper; got "
                         f"{spec.joint_names} with rail dims {spec.rail_dims}")
    return JointGroups(rails, arm, gripper)


JOINTS = joint_groups(GHOST)


def _frozen(a, dtype=None) -> np.ndarray:
    a = np.array(a, dtype=dtype)  # a copy the caller cannot change under us
    a.setflags(write=False)
    return a


# eq=False: the arrays make field-wise equality ambiguous; one env builds one TaskFacts.
@dataclasses.dataclass(frozen=True, eq=False)
class TaskFacts:
    """Ids and dimensions of one compiled model (`env.facts`), per joint in GHOST order."""

    qpos_ids: np.ndarray  # (10,) qpos address of each joint
    dof_ids: np.ndarray  # (10,) dof address of each joint
    joint_range: np.ndarray  # (10, 2) float64: each joint's (lower, upper) limit in the model
    tcp_site_id: int  # the grasp point between the pads
    hand_body_id: int
    elbow_body_id: int  # link4, whose origin is the elbow (the IK's secondary task steers it)
    bottle_body_id: int
    bottle_dof_id: int  # first of the bottle's 6 free-joint dofs
    pad_geom_ids: tuple[int, int]  # left, right finger pad
    control_dt: float  # s per control step

    def __post_init__(self) -> None:
        for f in ("qpos_ids", "dof_ids", "joint_range"):
            object.__setattr__(self, f, _frozen(getattr(self, f)))

    @property
    def rail_qpos(self) -> np.ndarray:
        return self.qpos_ids[list(JOINTS.rails)]

    @property
    def arm_qpos(self) -> np.ndarray:
        return self.qpos_ids[list(JOINTS.arm)]

    @property
    def gripper_qpos(self) -> int:
        return int(self.qpos_ids[JOINTS.gripper])

    @property
    def arm_dofs(self) -> np.ndarray:
        return self.dof_ids[list(JOINTS.arm)]
