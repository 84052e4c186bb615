"""Executing predicted action chunks on a robot: episode bookkeeping, chunk queue, temporal
ensembling and the safety envelope — array code shared by the JAX and the numpy policy.

A policy's per-episode state is a small dict of arrays (the *carry*):

    s0 (D,), ft0 (6,)     the state and the F/T reading at the episode's first step
    t ()                  control steps emitted so far
    acc (H, D), wsum (H,) slot i: the weighted sum of every prediction for time t + i and
                          the sum of their weights (slot 0 is the next target)
    since_query ()        control steps emitted since the last query
    clamps (D,)           how often the envelope clamped each joint this episode

Each control step: if `needs_query`, the network predicts a chunk, which is decoded to
absolute targets with the reference of *this* step (the chain's decode) and `absorb`ed; then
`emit` pops slot 0 through the envelope.

- `ensemble` (ACT's temporal ensembling): a query every step; the prediction for time tau made
  at query time s gets weight exp(-m * i), i = 0 for the oldest prediction of tau, m = 0.01 by
  default. Since i = s - s_oldest(tau), the weights factor as exp(-m * s) times a per-tau
  constant, which the normalisation removes: so instead of the original (T, T + H, D) buffer of
  every prediction (hundreds of GB at 4096 worlds), the carry keeps the running weighted sums
  per future step (O(H * D)). Every emitted step multiplies the remaining sums by exp(m), i.e.
  weights are kept relative to the newest query, which keeps them in [1, exp(m H)] for any
  episode length.
- `chunk:K`: query, execute K actions open loop, query again (K <= H).

The envelope clamps every target to the joint limits and to a maximum distance from the
measured joint state, per joint (a position-controlled arm turns that distance into force); the
distance is the largest |a_t - s_t| seen in the training data times a margin.

Every function takes `xp` (jax.numpy or numpy) and works under jit and vmap (no Python branches
on array values); this module imports no jax at import time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

from jaxact.encodings import default_xp

DEFAULT_ENSEMBLE_M = 0.01  # the original ACT's exp(-m i)
DEFAULT_ENVELOPE_MARGIN = 1.5
# A clamp is counted (a "dangerous movement") only where it moved a joint's target by more than
# this fraction of the joint's envelope distance. Smaller corrections are a regression's
# overshoot at a limit the demonstrations command exactly (the gripper's 0 and 0.045 m: the
# quickstart policy overshoots them by 0.2-1.2 mm on most steps); the clamp still applies.
CLAMP_COUNT_FRACTION = 0.05


@dataclasses.dataclass(frozen=True)
class ExecMode:
    kind: str  # "ensemble" | "chunk"
    k: int = 1  # actions executed per query ("chunk"); 1 for "ensemble"
    m: float = DEFAULT_ENSEMBLE_M

    @classmethod
    def parse(cls, text: "str | ExecMode", chunk: int | None = None,
              m: float = DEFAULT_ENSEMBLE_M) -> "ExecMode":
        """"ensemble" or "chunk:K" (1 <= K <= chunk)."""
        if isinstance(text, ExecMode):
            mode = text
        elif text == "ensemble":
            mode = cls("ensemble", 1, float(m))
        elif isinstance(text, str) and text.startswith("chunk:"):
            try:
                k = int(text.split(":", 1)[1])
            except ValueError:
                raise ValueError(f"exec mode {text!r}: K must be an integer, e.g. chunk:10") from None
            mode = cls("chunk", k, float(m))
        else:
            raise ValueError(f"exec mode {text!r}: expected 'ensemble' or 'chunk:K'")
        if mode.k < 1 or (chunk is not None and mode.k > chunk):
            raise ValueError(f"exec mode {mode.name}: K must be in [1, {chunk}] (the chunk length)")
        if not (mode.m >= 0 and math.isfinite(mode.m)):
            raise ValueError(f"exec mode: the ensembling constant m must be >= 0, got {mode.m}")
        return mode

    @property
    def name(self) -> str:
        return "ensemble" if self.kind == "ensemble" else f"chunk:{self.k}"

    def to_dict(self) -> dict[str, Any]:
        return {"exec": self.name, "m": self.m}


@dataclasses.dataclass(frozen=True, eq=False)
class Envelope:
    """Per-joint limits [lower, upper] and the largest allowed |target - measured state|."""

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray

    def __post_init__(self):
        for f in ("lower", "upper", "max_delta"):
            object.__setattr__(self, f, np.asarray(getattr(self, f), np.float32).reshape(-1))
        if not (self.lower.shape == self.upper.shape == self.max_delta.shape):
            raise ValueError(f"Envelope: lower/upper/max_delta shapes differ: {self.lower.shape}, "
                             f"{self.upper.shape}, {self.max_delta.shape}")
        if not (np.all(np.isfinite(self.max_delta)) and np.all(self.max_delta > 0)):
            raise ValueError(f"Envelope: max_delta must be finite and > 0, got {self.max_delta}")
        if np.any(self.lower > self.upper) or np.any(np.isnan(self.lower)) or np.any(np.isnan(self.upper)):
            raise ValueError(f"Envelope: need lower <= upper, got {self.lower} / {self.upper}")

    @classmethod
    def from_data(cls, max_abs_delta, lower, upper,
                  margin: float = DEFAULT_ENVELOPE_MARGIN, floor: float = 1e-3) -> "Envelope":
        """From the training data's largest |a_t - s_t| per joint and the joint limits."""
        return cls(np.asarray(lower), np.asarray(upper),
                   envelope_distance(max_abs_delta, margin, floor))

    def to_dict(self) -> dict[str, Any]:
        return {"lower": self.lower.astype(float).tolist(), "upper": self.upper.astype(float).tolist(),
                "max_delta": self.max_delta.astype(float).tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "envelope") -> "Envelope":
        try:
            return cls(np.asarray(d["lower"], np.float32), np.asarray(d["upper"], np.float32),
                       np.asarray(d["max_delta"], np.float32))
        except KeyError as e:
            raise ValueError(f"{where}: missing key {e.args[0]!r} (lower, upper, max_delta)") from None

    def arrays(self) -> dict[str, np.ndarray]:
        """The envelope as a dict of arrays: what `clamp` and `emit` take, so a jitted policy
        can receive it as a traced argument (one compilation for every checkpoint)."""
        return {"lower": self.lower, "upper": self.upper, "max_delta": self.max_delta}

    def clamp(self, target, state, xp=None):
        return clamp(target, state, self.arrays(), xp)


def envelope_distance(max_abs_delta, margin: float = DEFAULT_ENVELOPE_MARGIN,
                      floor: float = 1e-3) -> np.ndarray:
    """The envelope's per-joint distance: the data's largest |a_t - s_t| times `margin`, at
    least `floor` so a joint that never moved in the data can still be commanded a little."""
    return np.maximum(np.asarray(max_abs_delta, np.float64) * margin, floor)


def clamp(target, state, envelope: Mapping[str, Any], xp=None):
    """(clamped target, per-joint bool: was it moved by more than CLAMP_COUNT_FRACTION of the
    joint's envelope distance). Limits win over the distance."""
    xp = xp or default_xp()
    lower, upper = xp.asarray(envelope["lower"]), xp.asarray(envelope["upper"])
    d = xp.asarray(envelope["max_delta"])
    lo = xp.maximum(state - d, lower)
    hi = xp.minimum(state + d, upper)
    # A measured state outside the limits (e.g. a rail pushed past its range) leaves lo > hi:
    # the limits win.
    lo = xp.minimum(lo, upper)
    hi = xp.maximum(hi, lower)
    out = xp.minimum(xp.maximum(target, lo), hi)
    return out, xp.abs(out - target) > CLAMP_COUNT_FRACTION * d


def init_carry(state0, ft0, chunk: int, xp=None) -> dict:
    """The carry at an episode's first step (before its first query)."""
    xp = xp or default_xp()
    state0 = xp.asarray(state0, xp.float32)
    d = state0.shape[-1]
    return {
        "s0": state0,
        "ft0": xp.asarray(ft0, xp.float32),
        "t": xp.zeros((), xp.int32),
        "acc": xp.zeros((chunk, d), xp.float32),
        "wsum": xp.zeros((chunk,), xp.float32),
        "since_query": xp.zeros((), xp.int32),
        "clamps": xp.zeros((d,), xp.int32),
    }


def needs_query(carry, mode: ExecMode, xp=None):
    """Whether this control step queries the network (a bool array)."""
    xp = xp or default_xp()
    if mode.kind == "ensemble":
        return xp.ones((), bool)
    return (carry["t"] == 0) | (carry["since_query"] >= mode.k)


def absorb(carry, chunk_abs, mode: ExecMode, xp=None, delay: int = 0) -> dict:
    """Add a decoded chunk (H, D) of absolute targets predicted at this step — or, with
    `delay` L > 0, predicted L control steps ago (an asynchronous robot whose query result
    arrives late): its first L actions are in the past and dropped."""
    xp = xp or default_xp()
    chunk_abs = xp.asarray(chunk_abs, xp.float32)
    h = carry["acc"].shape[0]
    if chunk_abs.shape != carry["acc"].shape:
        raise ValueError(f"absorb: chunk of shape {chunk_abs.shape}, expected {carry['acc'].shape}")
    if not 0 <= delay < h:
        raise ValueError(f"absorb: delay {delay} must be in [0, {h}) (the chunk length)")
    valid = xp.ones((h,), xp.float32)
    if delay:
        chunk_abs = xp.concatenate([chunk_abs[delay:], xp.zeros_like(chunk_abs[:delay])])
        valid = (xp.arange(h) < h - delay).astype(xp.float32)
    if mode.kind == "ensemble":
        acc, wsum = carry["acc"] + chunk_abs * valid[:, None], carry["wsum"] + valid
    else:
        acc, wsum = chunk_abs * valid[:, None], valid
    return {**carry, "acc": acc, "wsum": wsum,
            "since_query": xp.full((), delay, xp.int32)}


def emit(carry, state, envelope: "Envelope | Mapping[str, Any]", mode: ExecMode, xp=None):
    """(carry, target (D,)): the next target, through the envelope (an `Envelope` or its
    `arrays()`); advances one control step."""
    xp = xp or default_xp()
    raw = carry["acc"][0] / xp.maximum(carry["wsum"][0], 1e-30)
    # No prediction for this step (cannot happen after a query; guards a misused carry): hold.
    raw = xp.where(carry["wsum"][0] > 0, raw, xp.asarray(state, xp.float32))
    arrays = envelope.arrays() if isinstance(envelope, Envelope) else envelope
    target, clamped = clamp(raw, xp.asarray(state, xp.float32), arrays, xp)
    # Shift the window one step; older predictions gain exp(m) relative to the next query's.
    grow = math.exp(mode.m) if mode.kind == "ensemble" else 1.0
    acc = xp.concatenate([carry["acc"][1:], xp.zeros_like(carry["acc"][:1])]) * grow
    wsum = xp.concatenate([carry["wsum"][1:], xp.zeros_like(carry["wsum"][:1])]) * grow
    carry = {**carry, "acc": acc, "wsum": wsum, "t": carry["t"] + 1,
             "since_query": carry["since_query"] + 1,
             "clamps": carry["clamps"] + clamped.astype(xp.int32)}
    return carry, target
