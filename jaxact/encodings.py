"""State/action encodings of the rail joints (seed paper §III), as pure array functions.

Every encoding is a few small facts about the rail dims r (the other dims stay absolute):
  - what the policy sees of the state,
  - whether it sees the 6-D F/T reading (zeroed at the episode start: ft_t - ft_0), and
  - the reference subtracted from the action targets (decoding adds it back).

| name        | state fed to the policy        | F/T fed           | action targets learned          |
|-------------|--------------------------------|-------------------|---------------------------------|
| `abs`       | s_t                            | ft_t - ft_0       | a_t                             |
| `eps`       | s_t[r] - s_0[r]                | ft_t - ft_0       | a_t[r] - s_0[r]                 |
| `chunk`     | s_t[r] = 0                     | ft_t - ft_0       | a_{t+k}[r] - s_t[r] for every k |
| `statefree` | 0 (the whole state)            | 0                 | a_{t+k}[r] - s_t[r] for every k |

`chunk` is the paper's 0/Chunk on the rail dims: no rail state, but the arm joints and the F/T
the robot always has.
`statefree` is the state-free policy of the paper's reference (Zhao 2025, "no state"): the
policy sees its cameras only — no joint state and no F/T (both reach the network as zeros, so
one architecture serves every encoding); its actions are chunk-relative on the rails.
Checkpoints of schema <= 2 (and their exports) come from before statefree hid the F/T:
`MEANING_SINCE` says from which checkpoint schema each encoding means what this table says, and
`check_meaning` refuses older ones (the checkpoint loader and the numpy policy call it).

Shapes: state, state0: (..., D); actions: (..., H, D) with the same leading dims as state.
All functions are jit- and vmap-able; shape checks run on static shapes at trace time. Every
function takes `xp` (jax.numpy by default, or numpy): the numpy-only robot policy runs the same
definitions. This module imports no jax at import time for that reason.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

import numpy as np


def default_xp():
    """jax.numpy, imported on first use: numpy callers (the robot's numpy-only policy) never
    import jax. Imported by name so the import-linter contract that keeps jax out of the numpy
    policy's imports sees no static import of it here."""
    return importlib.import_module("jax.numpy")


def check_rail_dims(rail_dims, dim: int | None = None, where: str = "rail dims") -> tuple[int, ...]:
    """Distinct non-negative ints (and < dim when dim is given), as a tuple."""
    dims = tuple(int(d) for d in rail_dims)
    if any(d < 0 for d in dims):
        raise ValueError(f"{where} must be non-negative indices, got {dims}")
    if len(set(dims)) != len(dims):
        raise ValueError(f"{where} must be distinct, got {dims}")
    if dim is not None:
        bad = [d for d in dims if d >= dim]
        if bad:
            raise ValueError(
                f"{where} {bad} out of range for a {dim}-D state: expected indices in [0, {dim})"
            )
    return dims


def _rail_mask(rail_dims: tuple[int, ...], dim: int, xp):
    """A boolean (D,) mask of the rail dims. Encodings select with it (jnp.where) rather than
    multiply, so the other dims pass through bit for bit (XLA flushes subnormals in arithmetic)."""
    check_rail_dims(rail_dims, dim)
    mask = [False] * dim
    for d in rail_dims:
        mask[d] = True
    return xp.asarray(mask)


def _check_state_pair(state, state0) -> None:
    if state.ndim < 1:
        raise ValueError(f"state must have shape (..., D), got a scalar")
    if state.shape != state0.shape:
        raise ValueError(
            f"state and state0 must have the same shape (..., D): got {state.shape} and "
            f"{state0.shape}"
        )


def _check_actions(actions, state) -> None:
    if actions.ndim != state.ndim + 1:
        raise ValueError(
            f"actions must have shape (..., H, D) = state.shape[:-1] + (H, {state.shape[-1]}): "
            f"got actions {actions.shape} for state {state.shape}"
        )
    if actions.shape[:-2] != state.shape[:-1] or actions.shape[-1] != state.shape[-1]:
        raise ValueError(
            f"actions must have shape {state.shape[:-1]} + (H, {state.shape[-1]}) to match the "
            f"state {state.shape}: got {actions.shape}"
        )


# What an encoding does, as six yes/no facts. A static `Encoding` answers with Python bools; a
# `TracedEncoding` answers with (possibly traced) bool arrays, so the policy's compiled program
# takes the encoding as an argument and one compilation serves abs, eps and chunk checkpoints of
# one configuration (the study's evaluations compiled once per encoding otherwise).
FLAGS = ("hide_state", "zero_rail_state", "state_origin_episode", "reference_episode",
         "reference_current", "ft_input")


def select(flag, if_true, if_false, xp):
    """`if_true()` where `flag`, else `if_false()` (both thunks). A Python bool (a static
    encoding) builds one branch only, so what passes through does so bit for bit, with no op; an
    array flag (a traced encoding) builds both and selects, which is exact too: a select copies."""
    if isinstance(flag, (bool, np.bool_)):
        return if_true() if flag else if_false()
    return xp.where(flag, if_true(), if_false())


def _either(a, b, xp):
    if isinstance(a, (bool, np.bool_)) and isinstance(b, (bool, np.bool_)):
        return bool(a or b)
    return xp.logical_or(a, b)


class _Operations:
    """The encoding's array functions, written once over `flag(name)` for both kinds."""

    rail_dims: tuple[int, ...]

    def flag(self, name: str):
        raise NotImplementedError

    def _pair(self, state, state0, xp):
        """(xp, state, state0, rail mask) of a checked (state, state0) pair."""
        xp = xp or default_xp()
        state, state0 = xp.asarray(state), xp.asarray(state0)
        _check_state_pair(state, state0)
        return xp, state, state0, _rail_mask(self.rail_dims, state.shape[-1], xp)

    def encode_state(self, state, state0, xp=None):
        xp, state, state0, rails = self._pair(state, state0, xp)
        zeros = xp.zeros_like(state)

        def rails_encoded():
            return select(self.flag("zero_rail_state"), lambda: xp.where(rails, zeros, state),
                          lambda: select(self.flag("state_origin_episode"),
                                         lambda: xp.where(rails, state - state0, state),
                                         lambda: state, xp), xp)

        return select(self.flag("hide_state"), lambda: zeros, rails_encoded, xp)

    def encode_ft(self, ft, ft0, xp=None):
        """The F/T this encoding feeds, (..., 6): zeroed at the episode start (`zero_ft`), or
        all zeros for an encoding that hides it (statefree). Shapes are checked either way."""
        xp = xp or default_xp()
        zeroed = zero_ft(ft, ft0, xp)
        return select(self.flag("ft_input"), lambda: zeroed, lambda: xp.zeros_like(zeroed), xp)

    def reference(self, state, state0, xp=None):
        """The (..., D) offset subtracted from every action of the chunk (zero off the rails)."""
        xp, state, state0, rails = self._pair(state, state0, xp)
        zeros = xp.zeros_like(state)
        return select(self.flag("reference_episode"), lambda: xp.where(rails, state0, zeros),
                      lambda: select(self.flag("reference_current"),
                                     lambda: xp.where(rails, state, zeros), lambda: zeros, xp),
                      xp)

    def _shift_actions(self, actions, state, state0, sign, xp):
        xp = xp or default_xp()
        actions, state = xp.asarray(actions), xp.asarray(state)
        _check_actions(actions, state)

        def shifted():
            rails = _rail_mask(self.rail_dims, state.shape[-1], xp)
            moved = actions + sign * self.reference(state, state0, xp)[..., None, :]
            return xp.where(rails, moved, actions).astype(actions.dtype)

        has_reference = _either(self.flag("reference_episode"), self.flag("reference_current"), xp)
        return select(has_reference, shifted, lambda: actions, xp)

    def encode_actions(self, actions, state, state0, xp=None):
        return self._shift_actions(actions, state, state0, -1, xp)

    def decode_actions(self, actions_encoded, state, state0, xp=None):
        return self._shift_actions(actions_encoded, state, state0, +1, xp)


@dataclasses.dataclass(frozen=True)
class Encoding(_Operations):
    """One encoding, bound to its rail dims. Hashable, so it can be a static jit argument."""

    name: str
    rail_dims: tuple[int, ...]
    zero_state: str  # "none" | "rails" | "all": what of the state the policy never sees
    state_origin: str  # "none" | "episode": subtract s_0 from the rail state
    action_reference: str  # "none" | "episode" | "current": subtracted from rail actions
    ft_input: bool = True  # the policy sees the F/T (zeroed at the episode start); else zeros

    def flag(self, name: str) -> bool:
        return {"hide_state": self.zero_state == "all",
                "zero_rail_state": self.zero_state == "rails",
                "state_origin_episode": self.state_origin == "episode",
                "reference_episode": self.action_reference == "episode",
                "reference_current": self.action_reference == "current",
                "ft_input": bool(self.ft_input)}[name]

    def flag_arrays(self) -> dict[str, np.ndarray]:
        """The flags as numpy bools: what a `TracedEncoding` takes (a jitted argument)."""
        return {f: np.asarray(self.flag(f)) for f in FLAGS}


@dataclasses.dataclass(frozen=True, eq=False)
class TracedEncoding(_Operations):
    """An encoding whose flags are arrays (`Encoding.flag_arrays()`, possibly traced): the same
    functions as the static `Encoding` with the same results, bit for bit, with the encoding an
    argument of the compiled program rather than part of it. It has no name: the metadata that
    is written comes from the static encoding."""

    rail_dims: tuple[int, ...]
    flags: Any

    def __post_init__(self):
        object.__setattr__(self, "rail_dims", check_rail_dims(self.rail_dims))
        missing = [f for f in FLAGS if f not in self.flags]
        if missing:
            raise ValueError(f"TracedEncoding: flags lack {missing} (expected {list(FLAGS)})")

    def flag(self, name: str):
        return self.flags[name]


_REGISTRY: dict[str, dict] = {
    "abs": dict(zero_state="none", state_origin="none", action_reference="none"),
    "eps": dict(zero_state="none", state_origin="episode", action_reference="episode"),
    "chunk": dict(zero_state="rails", state_origin="none", action_reference="current"),
    "statefree": dict(zero_state="all", state_origin="none", action_reference="current",
                      ft_input=False),
}


# The checkpoint schema (jaxact.checkpoint.CHECKPOINT_SCHEMA; exports record their checkpoint's)
# from which an encoding means what _REGISTRY says, with what it meant before; absent: always.
MEANING_SINCE: dict[str, tuple[int, str]] = {
    "statefree": (3, "its policy was trained on the F/T reading, which statefree no longer "
                     "feeds (from schema 3 it sees the cameras only)"),
}


def check_meaning(name: str, schema: int, where: str) -> None:
    """Refuse (ValueError naming `where`) a policy of encoding `name` written under checkpoint
    schema `schema` if the encoding's meaning changed since: acting on it would feed the network
    other inputs than it was trained on."""
    since = MEANING_SINCE.get(name)
    if since is not None and schema < since[0]:
        raise ValueError(f"{where}: a policy of encoding {name!r} from checkpoint schema {schema}: "
                         f"{since[1]}; retrain (and re-export) it with this jaxact")


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get(name: str, rail_dims=(0, 1)) -> Encoding:
    if name not in _REGISTRY:
        raise ValueError(f"unknown encoding {name!r}: expected one of {list(_REGISTRY)}")
    return Encoding(name=name, rail_dims=check_rail_dims(rail_dims), **_REGISTRY[name])


def zero_ft(ft, ft0, xp=None):
    """F/T calibrated to zero at the episode's start: ft - ft0 (what every encoding but
    statefree feeds; `Encoding.encode_ft` is the per-encoding input)."""
    xp = xp or default_xp()
    ft, ft0 = xp.asarray(ft), xp.asarray(ft0)
    ok = ft.shape[-1:] == (6,) and ft0.shape[-1:] == (6,)
    try:
        ok = ok and tuple(np.broadcast_shapes(ft.shape, ft0.shape)) == tuple(ft.shape)
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(
            "ft must have shape (..., 6) and ft0 a shape that broadcasts to it (e.g. (6,) or "
            f"the same): got ft {ft.shape} and ft0 {ft0.shape}"
        )
    return ft - ft0
