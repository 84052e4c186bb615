"""The shelf world's geometry: cabinets, levels, environments A/B and bottle types.

Plain Python/numpy facts shared by the MJCF builder (`sims.mjcf`), the layout sampler
(`sims.layouts`) and the env (`sims.env`). World frame: X along the shelves (the X rail), Y from
the rail towards the shelves, Z up. The robot works from the *back* of a walk-in cooler: it sees
the bottles' backs and the shelf boards' rear edge at ``y = rail_distance``.

Cabinets 0-2 are the in-distribution (ID) cabinets; cabinet 3 is only used for OOD evaluation.
Levels 1-4 are ID levels, levels 0 and 5 (the lowest and highest) are OOD, so the evaluation grid
has 4 ID and 2 OOD Z values as in the paper.
"""

from __future__ import annotations

import dataclasses

import numpy as np

N_CABINETS = 4
ID_CABINETS = (0, 1, 2)
OOD_CABINET = 3
N_LEVELS = 6
ID_LEVELS = (1, 2, 3, 4)
OOD_LEVELS = (0, 5)

CABINET_WIDTH = 0.90  # m, along X
CABINET_X0 = 0.45  # centre of cabinet 0 in environment A
SHELF_DEPTH = 0.45  # m, along Y
BOARD_THICKNESS = 0.02
FIRST_BOARD_TOP = 0.25  # top surface of level 0 in environment A
LEVEL_PITCH = 0.33  # vertical distance between boards
WALL_THICKNESS = 0.02

# Standing bottles: each level of each cabinet holds STANDING_PER_LEVEL bottles in `LANES`
# possible X lanes, in the rear part of the board (seen from the robot); which lanes are filled
# is the environment's bottle arrangement. The fallen bottle lies in the free front strip.
LANES = 5
LANE_HALF_SPAN = 0.34  # lanes at cabinet centre + linspace(-span, span, LANES)
STANDING_PER_LEVEL = 3
LANE_DEPTH = 0.31  # distance of the standing bottles' axes from the board's robot-side edge, m
FALLEN_DEPTH = 0.11  # where the fallen bottle's axis lies, from the robot-side edge
SLOT_HALF_SPAN = 0.30  # fallen-bottle X slots span cabinet centre +- this
SLOTS_PER_CABINET = 12  # 3 ID cabinets x 12 = the paper's 36 X values


@dataclasses.dataclass(frozen=True)
class Environment:
    """One physical test site. A and B differ as in the paper: shelf positions, the bottle
    arrangement and the rail's distance to the shelves (a few cm)."""

    name: str
    rail_distance: float  # y of the boards' robot-side edge
    cabinet_x_shift: float  # every cabinet shifted along X
    level_z_shift: float  # every board shifted along Z
    standing_lanes: tuple[tuple[int, ...], ...]  # per level: the lanes holding standing bottles


ENVIRONMENTS = (
    Environment(
        "A",
        rail_distance=0.50,
        cabinet_x_shift=0.0,
        level_z_shift=0.0,
        standing_lanes=((0, 1, 4), (0, 2, 4), (1, 2, 4), (1, 2, 3), (0, 3, 4), (0, 2, 3)),
    ),
    Environment(
        "B",
        rail_distance=0.54,
        cabinet_x_shift=0.05,
        level_z_shift=0.02,
        standing_lanes=((1, 2, 3), (0, 1, 3), (0, 2, 3), (0, 1, 4), (1, 3, 4), (0, 1, 2)),
    ),
)
ENV_INDEX = {e.name: i for i, e in enumerate(ENVIRONMENTS)}


@dataclasses.dataclass(frozen=True)
class BottleType:
    name: str
    radius: float
    height: float
    mass: float
    rgba: tuple[float, float, float, float]
    cap_rgba: tuple[float, float, float, float]
    in_distribution: bool


BOTTLE_TYPES = (
    BottleType("pet500", 0.0325, 0.205, 0.53, (0.45, 0.70, 0.95, 1.0), (0.95, 0.95, 0.95, 1.0), True),
    BottleType("pet350", 0.0290, 0.165, 0.38, (0.30, 0.80, 0.35, 1.0), (0.95, 0.85, 0.10, 1.0), True),
    BottleType("glass_amber", 0.0360, 0.225, 0.75, (0.60, 0.30, 0.08, 1.0), (0.85, 0.10, 0.10, 1.0), False),
)
ID_BOTTLE_TYPES = tuple(i for i, b in enumerate(BOTTLE_TYPES) if b.in_distribution)
OOD_BOTTLE_TYPES = tuple(i for i, b in enumerate(BOTTLE_TYPES) if not b.in_distribution)
# The MJCF is compiled with the largest bottle so MuJoCo's bounding radii (used by MJX's
# broad phase) cover every type swapped in per world.
LARGEST_BOTTLE_TYPE = int(np.argmax([b.radius + b.height for b in BOTTLE_TYPES]))


# Per-environment tables (float64, host side). The formulas below take a table argument:
# `sims.layouts` passes float32 device copies of these, so the same formula runs traced.
CABINET_X_SHIFT = np.asarray([e.cabinet_x_shift for e in ENVIRONMENTS])
LEVEL_Z_SHIFT = np.asarray([e.level_z_shift for e in ENVIRONMENTS])
RAIL_DISTANCE = np.asarray([e.rail_distance for e in ENVIRONMENTS])


def cabinet_x(env, cabinet, x_shift=CABINET_X_SHIFT):
    """X of a cabinet's centre (`x_shift`: the per-environment table to read the shift from)."""
    return CABINET_X0 + cabinet * CABINET_WIDTH + x_shift[env]


def board_top(env, level, z_shift=LEVEL_Z_SHIFT):
    """Z of a level's board top surface (`z_shift`: the per-environment table)."""
    return FIRST_BOARD_TOP + level * LEVEL_PITCH + z_shift[env]


def rail_distance(env, distance=RAIL_DISTANCE):
    """Y of the boards' robot-side edge (`distance`: the per-environment table)."""
    return distance[env]


def slot_offsets() -> np.ndarray:
    """The fallen bottle's X slots within a cabinet, relative to its centre."""
    return np.linspace(-SLOT_HALF_SPAN, SLOT_HALF_SPAN, SLOTS_PER_CABINET)
