"""Which frames a batch holds: the episode-wise train/validation split, and the uniform draw of
(episode, t) pairs over the frames of a split that makes batch `step` a pure function of
(seed, step). numpy only.
"""

from __future__ import annotations

import numpy as np

from jaxact.datasets.format import Dataset

# How split_episodes assigns episodes; recorded with every checkpoint's dataset record.
SPLIT_RULE = ("stable-under-appends/1: a seeded permutation (seed, val_fraction) of the episodes "
              "present when the split was first made; episodes appended since go to training")


def split_episodes(ds: Dataset, val_fraction: float = 0.1, seed: int = 0, previous=None,
                   base: int | None = None):
    """Episode-wise split: (train_ids, val_ids), sorted int arrays; no episode is in both.

    At least one episode goes to validation when val_fraction > 0 and there are two or more
    episodes (of the first `base`), and at least one always stays in training.

    `base` = N makes a fresh split over the first N episodes only and puts the ones after them
    in training: the split a run made on the dataset before those were appended (the same
    permutation, so the same validation ids), for a dataset that was never split before it grew.

    Stable under appends (`SPLIT_RULE`): `previous` = {"num_episodes": N, "train": ids} is the
    split made on an earlier version of this dataset (its first N episodes); those episodes
    keep their side and the episodes appended since (N and up) all go to training, so a grown
    dataset never turns trained-on data into validation data, nor new data into validation.
    """
    n = ds.num_episodes
    if previous is not None:
        base = int(previous["num_episodes"])
        train = np.asarray(previous["train"], np.int64).reshape(-1)
        if not 1 <= base <= n:
            raise ValueError(f"split_episodes: the previous split covered {base} episodes but "
                             f"{ds.root} has {n} (expected an append: at least as many)")
        if train.size == 0 or train.min() < 0 or train.max() >= base or (
                len(np.unique(train)) != train.size):
            raise ValueError(f"split_episodes: the previous split's training ids must be distinct "
                             f"episodes in [0, {base}), got {train[:5].tolist()}...")
        val = np.setdiff1d(np.arange(base), train)
        train = np.concatenate([np.sort(train), np.arange(base, n)])
        return train.astype(np.int64), val.astype(np.int64)
    if not 0 <= val_fraction < 1:
        raise ValueError(f"split_episodes: val_fraction must be in [0, 1), got {val_fraction}")
    if n == 0:
        raise ValueError(f"split_episodes: {ds.root} is an empty dataset (no episodes to split)")
    m = n if base is None else int(base)
    if not 1 <= m <= n:
        raise ValueError(f"split_episodes: base {base} episodes, but {ds.root} has {n} "
                         f"(expected 1 <= base <= {n})")
    n_val = int(round(m * val_fraction))
    if val_fraction > 0 and m >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, m - 1)
    perm = np.random.default_rng(seed).permutation(m)
    train = np.concatenate([np.sort(perm[n_val:]), np.arange(m, n)])
    return train.astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


class FrameSampler:
    """(episode, t) pairs over the frames of `episodes` (ids into a dataset whose episode
    lengths are `lengths`), every frame equally likely."""

    def __init__(self, episodes: np.ndarray, lengths: np.ndarray, seed: int, batch_size: int):
        self.episodes = episodes
        self.lengths = lengths  # of `episodes`, in their order
        self.cum = np.cumsum(lengths)
        self.num_frames = int(self.cum[-1])
        self.seed, self.batch_size = seed, batch_size

    def sample(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """The (episode, t) pairs of batch `step`: uniform over the frames of the split."""
        rng = np.random.default_rng([self.seed, int(step)])
        u = rng.integers(0, self.num_frames, self.batch_size)
        return self.locate(u)

    def locate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat frame numbers of the split -> (episode, t)."""
        k = np.searchsorted(self.cum, u, side="right")
        t = u - (self.cum[k] - self.lengths[k])
        return self.episodes[k], t.astype(np.int64)

    def all_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Every (episode, t) of the split, in order."""
        ep = np.repeat(self.episodes, self.lengths)
        t = np.arange(self.num_frames) - np.repeat(self.cum - self.lengths, self.lengths)
        return ep, t

    def subset(self, max_samples: int) -> tuple[np.ndarray, np.ndarray]:
        """Every (episode, t), or a seeded uniform subset of `max_samples` of them (in order)."""
        if self.num_frames <= max_samples:
            return self.all_frames()
        rng = np.random.default_rng([self.seed, 0x57A7])
        u = np.sort(rng.choice(self.num_frames, size=max_samples, replace=False))
        return self.locate(u)
