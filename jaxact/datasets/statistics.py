"""What a training split measures once, on the host (numpy): the normalization statistics of
the *encoded* data — every (episode, t) sample, padded chunk steps masked out, with the chain's
encoding — and the safety envelope's largest |a_t - s_t| per joint.
"""

from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np

from jaxact import execution, normalize, transforms
from jaxact.datasets.gather import HostGather
from jaxact.datasets.sampling import FrameSampler

STATS_KEYS = ("state", "ft", "action")
# At most this many (episode, t) samples' action chunks enter the action statistics.
STATS_SAMPLES = 20000


def compute_stats(chain: transforms.Chain, gather: HostGather, frames: FrameSampler,
                  max_samples: int) -> tuple[dict[str, normalize.Stats], int]:
    """({state, ft, action} Stats, how many (episode, t) samples the action statistics used).
    State and F/T statistics use every frame of the split (exact); the action chunks, every
    sample or a seeded subset of `max_samples`."""
    ep, t = frames.all_frames()
    low = gather.lowdim(ep, t, with_actions=False)
    stats = {"state": normalize.compute(chain.encode_state(low["state"], low["state0"], np))}
    if gather.spec.has_ft:
        stats["ft"] = normalize.compute(chain.zero_ft(low["ft"], low["ft0"], np))
    ep, t = frames.subset(max_samples)
    encoded, masks = [], []
    for i in range(0, len(ep), 4096):
        b = gather.lowdim(ep[i : i + 4096], t[i : i + 4096])
        encoded.append(chain.encode_actions(b["actions"], b["state"], b["state0"], np))
        masks.append(b["action_mask"])
    stats["action"] = normalize.compute(np.concatenate(encoded), np.concatenate(masks))
    return stats, int(len(ep))


def envelope(ds, frames: FrameSampler) -> execution.Envelope:
    """The safety envelope of a policy trained on this split: the largest |a_t - s_t| per
    joint in the data (times a margin), and the robot's joint limits — or, for a spec
    without limits, the range of states and targets seen in the data (widened by the
    same distance)."""
    ep, t = frames.all_frames()
    rows = ds.episode_starts[ep] + t
    state = ds.columns["state"].take(rows).astype(np.float64)
    action = ds.columns["action"].take(rows).astype(np.float64)
    distance = execution.envelope_distance(np.abs(action - state).max(0))
    if ds.spec.joint_limits is not None:
        lower, upper = np.asarray(ds.spec.joint_limits, np.float64).T
    else:
        seen = np.concatenate([state, action])
        lower, upper = seen.min(0) - distance, seen.max(0) + distance
    return execution.Envelope(lower, upper, distance)


def as_stats(stats, where: str) -> dict[str, normalize.Stats]:
    """Statistics given as {key: Stats} or as their JSON."""
    if isinstance(stats, str):
        stats = normalize.from_json(stats, where=where)
    return dict(stats)


def stats_from_meta(meta: Mapping[str, Any]) -> dict[str, normalize.Stats]:
    """The {state, ft, action} Stats stored by BatchPipeline.meta()."""
    s = meta["stats"]
    return normalize.from_json(s if isinstance(s, str) else json.dumps(s))
