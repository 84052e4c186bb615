"""The ACT batch pipeline: (seed, step) -> a batch of encoded, normalized training samples.

Host part (numpy): draw (episode, t) uniformly over the frames of the split, gather s_t, s_0,
F/T at t and at the episode start, the next `chunk` actions (edge-padded past the episode end,
with a mask) and the images (or the sim arrays a `render_fn` draws them from) straight from the
memory-mapped arrays. Device part (one jitted function): the encoding, the F/T zeroing, the
normalization, the on-device rendering and the image augmentation.

Every transform comes from one `jaxact.transforms.Chain` (the same one the policy rebuilds from
the checkpoint): statistics are computed once over the *encoded* training split — every
(episode, t) sample, padded chunk steps masked out — with the chain's encoding (numpy), and the
device part applies the chain's encode -> zero F/T -> normalize. The same pass measures the
largest |a_t - s_t| per joint, from which the policy's safety envelope is set.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import warnings
from typing import Any, Callable, Iterator, Mapping

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from jaxact import execution, normalize, transforms
from jaxact.datasets import validate as V
from jaxact.datasets.format import Dataset
from jaxact.datasets.image_augment import AugmentConfig, augment_images

STATS_KEYS = ("state", "ft", "action")


# How split_episodes assigns episodes; recorded with every checkpoint's dataset record.
SPLIT_RULE = ("stable-under-appends/1: a seeded permutation (seed, val_fraction) of the episodes "
              "present when the split was first made; episodes appended since go to training")


def split_episodes(ds: Dataset, val_fraction: float = 0.1, seed: int = 0, previous=None):
    """Episode-wise split: (train_ids, val_ids), sorted int arrays; no episode is in both.

    At least one episode goes to validation when val_fraction > 0 and there are two or more
    episodes, and at least one always stays in training.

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
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def _as_stats(stats, where: str) -> dict[str, normalize.Stats]:
    if isinstance(stats, str):
        stats = normalize.from_json(stats, where=where)
    return dict(stats)


class BatchPipeline:
    """Deterministic ACT batches: `batch(step)` is a pure function of (seed, step).

    Args beyond the contract: `render_fn(sim_batch) -> (B, n_cam, H, W, 3) uint8` draws the
    images on device from the dataset's 'sim' / 'sim_episode' arrays (one dict of both, each
    (B, ...)) instead of reading stored images; `stats` reuses statistics (e.g. the training
    split's, for a validation pipeline, or a checkpoint's `meta()["stats"]` JSON);
    `stats_samples` caps how many (episode, t) samples the action statistics use (a seeded
    uniform subset beyond it; state and F/T statistics always use every frame of the split).
    `load_images=False` leaves "images" out of the batch (e.g. when backbone features come
    from a cache keyed by the batch's episode_index/frame_index), saving the gather and copy;
    `threads` gather the cameras of a batch in parallel. `sharding` (e.g.
    `NamedSharding(mesh, P("data"))` over this host's devices) places every batch array split
    along its leading (batch) axis: host arrays go straight to their devices, and the outputs
    come out sharded the same way (batch_size must divide evenly).
    """

    def __init__(
        self,
        ds: Dataset,
        episodes=None,
        encoding: str = "eps",
        chunk: int = 100,
        batch_size: int = 128,
        norm_mode: str = "mean_std",
        image_size: tuple[int, int] | None = None,
        augment: AugmentConfig | Mapping[str, Any] | None = None,
        seed: int = 0,
        render_fn: Callable[[dict], jnp.ndarray] | None = None,
        stats: Mapping[str, normalize.Stats] | str | None = None,
        stats_samples: int = 20000,
        threads: int = 4,
        load_images: bool = True,
        sharding: "jax.sharding.Sharding | None" = None,
    ):
        self.ds = ds
        self.spec = ds.spec
        where = f"BatchPipeline({ds.root})"
        if episodes is None:
            episodes = np.arange(ds.num_episodes)
        self.episodes = np.asarray(episodes, np.int64).reshape(-1)
        if self.episodes.size == 0:
            raise ValueError(f"{where}: empty episode list (expected at least one episode id)")
        bad = self.episodes[(self.episodes < 0) | (self.episodes >= ds.num_episodes)]
        if bad.size:
            raise ValueError(
                f"{where}: episode ids {bad[:5].tolist()} out of range [0, {ds.num_episodes})"
            )
        if len(np.unique(self.episodes)) != self.episodes.size:
            raise ValueError(f"{where}: episode ids must be distinct")
        if chunk < 1 or batch_size < 1:
            raise ValueError(f"{where}: chunk and batch_size must be >= 1, got {chunk}, {batch_size}")
        if norm_mode not in normalize.MODES:
            raise ValueError(f"{where}: unknown norm_mode {norm_mode!r}, expected {normalize.MODES}")
        self.chain = transforms.Chain.make(self.spec, encoding, norm_mode)
        self.encoding = self.chain.encoding
        self.chunk, self.batch_size, self.norm_mode = int(chunk), int(batch_size), norm_mode
        self.seed = int(seed)
        if self.seed < 0:
            raise ValueError(f"{where}: seed must be >= 0, got {seed}")
        self.augment = AugmentConfig.make(augment)
        self.render_fn = render_fn
        self.load_images = bool(load_images)
        self._lengths = ds.episode_lengths[self.episodes]
        self._cum = np.cumsum(self._lengths)
        self.num_frames = int(self._cum[-1])
        self._pool = concurrent.futures.ThreadPoolExecutor(max(1, threads)) if threads else None

        short = self.episodes[self._lengths < self.chunk]
        if short.size:
            warnings.warn(
                f"{where}: {short.size} episode(s) shorter than the action chunk "
                f"({self.chunk} steps), e.g. episode {int(short[0])} with "
                f"{int(ds.episode_lengths[short[0]])} frames; their chunks are padded "
                f"(action_mask False past the end)",
                stacklevel=2,
            )

        self.image_shape = self._image_shape(where)
        V.check_image_size(self.image_shape, image_size, where)

        self.stats_sample_count = 0  # (episode, t) samples the action statistics used
        if stats is None:
            self.stats = self._compute_stats(stats_samples)
        else:
            self.stats = _as_stats(stats, where=f"{where}: stats")
        try:
            self.chain = dataclasses.replace(self.chain, stats=self.stats)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        self.envelope = self._envelope()
        self._stats_arrays = self.chain.stats_arrays()
        self.sharding = sharding
        if sharding is None:
            self._device_fn = jax.jit(self._device_batch)
        else:
            self._device_fn = jax.jit(self._device_batch, out_shardings=sharding)

    # ------------------------------------------------------------------------------------
    # images

    def _image_shape(self, where):
        ds = self.ds
        if self.render_fn is None:
            return ds.image_shape if ds.stores_images else None
        if not (ds.sim_keys or ds.sim_episode_keys):
            raise ValueError(f"{where}: render_fn given but the dataset has no 'sim' arrays")
        spec_in = {}
        for k in ds.sim_keys:
            col = ds.columns[f"sim/{k}"]
            spec_in[k] = jax.ShapeDtypeStruct((self.batch_size, *col.shape[1:]), col.dtype)
        for k, col in ds.sim_episode.items():
            spec_in[k] = jax.ShapeDtypeStruct((self.batch_size, *col.shape[1:]), col.dtype)
        out = jax.eval_shape(self.render_fn, spec_in)
        n_cam = len(self.spec.cameras)
        if (len(out.shape) != 5 or out.shape[:2] != (self.batch_size, n_cam)
                or out.shape[-1] != 3 or out.dtype != jnp.uint8):
            raise ValueError(
                f"{where}: render_fn returned {out.shape} {out.dtype}, expected "
                f"({self.batch_size}, {n_cam}, H, W, 3) uint8 for cameras {list(self.spec.cameras)}"
            )
        return (int(out.shape[2]), int(out.shape[3]))

    # ------------------------------------------------------------------------------------
    # host side

    def sample_indices(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """The (episode, t) pairs of batch `step`: uniform over the frames of the split."""
        rng = np.random.default_rng([self.seed, int(step)])
        u = rng.integers(0, self.num_frames, self.batch_size)
        return self._locate(u)

    def _locate(self, u):
        k = np.searchsorted(self._cum, u, side="right")
        t = u - (self._cum[k] - self._lengths[k])
        return self.episodes[k], t.astype(np.int64)

    def _lowdim(self, ep, t, with_actions=True) -> dict[str, np.ndarray]:
        ds = self.ds
        start = ds.episode_starts[ep]
        length = ds.episode_lengths[ep]
        row = start + t
        out = {
            "state": ds.columns["state"].take(row),
            "state0": ds.columns["state"].take(start),
        }
        if self.spec.has_ft:
            out["ft"] = ds.columns["ft"].take(row)
            out["ft0"] = ds.columns["ft"].take(start)
        if with_actions:
            k = np.arange(self.chunk)
            mask = (t[:, None] + k) < length[:, None]
            rows = np.minimum(row[:, None] + k, (start + length - 1)[:, None])
            out["actions"] = ds.columns["action"].take(rows)
            out["action_mask"] = mask
        return out

    def host_batch(self, step: int) -> dict[str, np.ndarray]:
        """Everything batch(step) needs, gathered on the host (numpy)."""
        ep, t = self.sample_indices(step)
        out = self._lowdim(ep, t)
        out["episode_index"] = ep.astype(np.int32)
        out["frame_index"] = t.astype(np.int32)
        row = self.ds.episode_starts[ep] + t
        if not self.load_images:
            pass
        elif self.render_fn is not None:
            sim = {k: self.ds.columns[f"sim/{k}"].take(row) for k in self.ds.sim_keys}
            sim.update({k: col.take(ep) for k, col in self.ds.sim_episode.items()})
            out["sim"] = sim
        elif self.image_shape is not None:
            cams = self.spec.cameras
            h, w = self.image_shape
            buf = np.empty((self.batch_size, len(cams), h, w, 3), np.uint8)
            cols = [self.ds.columns[f"images/{c}"] for c in cams]

            def fill(i):
                cols[i].copy_rows(row, buf[:, i])

            if self._pool is not None and len(cams) > 1:
                list(self._pool.map(fill, range(len(cams))))
            else:
                for i in range(len(cams)):
                    fill(i)
            out["images"] = buf
        return out

    # ------------------------------------------------------------------------------------
    # device side

    def _device_batch(self, h: dict, key, stats: dict) -> dict:
        chain = self.chain.with_stats_arrays(stats)  # traced, as in the policy
        s, s0 = h["state"], h["state0"]
        out = {
            "state": chain.model_state(s, s0, jnp),
            "actions": chain.model_targets(h["actions"], s, s0, jnp),
            "action_mask": h["action_mask"],
            "state_raw": s,
            "state0": s0,
            "episode_index": h["episode_index"],
            "frame_index": h["frame_index"],
        }
        out["ft"] = chain.model_ft(h.get("ft", jnp.zeros((s.shape[0], 0))), h.get("ft0"), jnp)
        if "sim" in h:
            images = self.render_fn(h["sim"])
        elif "images" in h:
            images = h["images"]
        else:
            images = None
        if images is not None:
            out["images"] = augment_images(images, jax.random.fold_in(key, 1), self.augment)
        return out

    def _key(self, step: int):
        return jax.random.fold_in(jax.random.PRNGKey(self.seed), int(step))

    def _to_device(self, host: dict, step: int) -> dict:
        if self.sharding is not None:
            host = jax.device_put(host, self.sharding)
        return self._device_fn(host, self._key(step), self._stats_arrays)

    def batch(self, step: int) -> dict[str, jnp.ndarray]:
        """The batch of `step` (device arrays); see the module docstring for the keys."""
        return self._to_device(self.host_batch(step), step)

    def iterate(self, start: int = 0, stop: int | None = None, prefetch: int = 2) -> Iterator:
        """Yield (step, batch) from `start`, gathering up to `prefetch` host batches ahead."""
        pool = concurrent.futures.ThreadPoolExecutor(1)
        pending: list = []
        step = start
        try:
            while stop is None or step < stop:
                while len(pending) <= prefetch and (stop is None or step + len(pending) < stop):
                    pending.append(pool.submit(self.host_batch, step + len(pending)))
                host = pending.pop(0).result()
                yield step, self._to_device(host, step)
                step += 1
        finally:
            for f in pending:
                f.cancel()
            pool.shutdown(wait=False)

    # ------------------------------------------------------------------------------------
    # statistics

    def _all_frames(self):
        ep = np.repeat(self.episodes, self._lengths)
        t = np.arange(self.num_frames) - np.repeat(self._cum - self._lengths, self._lengths)
        return ep, t

    def _compute_stats(self, max_samples: int) -> dict[str, normalize.Stats]:
        chain = self.chain
        # Every frame of the split: state and F/T statistics are exact.
        ep, t = self._all_frames()
        low = self._lowdim(ep, t, with_actions=False)
        stats = {"state": normalize.compute(chain.encode_state(low["state"], low["state0"], np))}
        if self.spec.has_ft:
            stats["ft"] = normalize.compute(chain.zero_ft(low["ft"], low["ft0"], np))
        # Action chunks of every (episode, t) sample (a seeded subset past max_samples).
        if self.num_frames > max_samples:
            rng = np.random.default_rng([self.seed, 0x57A7])
            u = np.sort(rng.choice(self.num_frames, size=max_samples, replace=False))
            ep, t = self._locate(u)
        encoded, masks = [], []
        for i in range(0, len(ep), 4096):
            b = self._lowdim(ep[i : i + 4096], t[i : i + 4096])
            encoded.append(chain.encode_actions(b["actions"], b["state"], b["state0"], np))
            masks.append(b["action_mask"])
        stats["action"] = normalize.compute(np.concatenate(encoded), np.concatenate(masks))
        self.stats_sample_count = int(len(ep))
        return stats

    def _envelope(self) -> execution.Envelope:
        """The safety envelope of a policy trained on this split: the largest |a_t - s_t| per
        joint in the data (times a margin), and the robot's joint limits — or, for a spec
        without limits, the range of states and targets seen in the data (widened by the
        same distance)."""
        ds = self.ds
        ep, t = self._all_frames()
        rows = ds.episode_starts[ep] + t
        state = ds.columns["state"].take(rows).astype(np.float64)
        action = ds.columns["action"].take(rows).astype(np.float64)
        distance = execution.envelope_distance(np.abs(action - state).max(0))
        if self.spec.joint_limits is not None:
            lower, upper = np.asarray(self.spec.joint_limits, np.float64).T
        else:
            seen = np.concatenate([state, action])
            lower, upper = seen.min(0) - distance, seen.max(0) + distance
        return execution.Envelope(lower, upper, distance)

    # ------------------------------------------------------------------------------------

    def meta(self) -> dict[str, Any]:
        """What a checkpoint must carry to rebuild the policy's pre/post-processing (JSON-able)."""
        return {
            **self.chain.to_meta(),  # spec, encoding, rail_dims, norm_mode, stats
            "chunk": self.chunk,
            # the dataset's frames (the chain here resizes nothing: the model's size is the
            # trainer's choice, recorded beside this in the checkpoint)
            "image_shape": None if self.image_shape is None else list(self.image_shape),
            "cameras": list(self.spec.cameras),
            "fps": self.spec.fps,
            "augment": None if self.augment is None else self.augment.to_dict(),
            "envelope": {**self.envelope.to_dict(), "margin": execution.DEFAULT_ENVELOPE_MARGIN,
                         "source": "max |a_t - s_t| over the training split x margin; limits "
                                   "from the robot spec (or the data's range)"},
            "dataset": {
                "path": str(self.ds.root),
                "version": self.ds.version,
                "source": self.ds.meta.get("source", ""),
                "num_episodes": int(self.episodes.size),
                "episodes": self.episodes.tolist(),
            },
        }


def stats_from_meta(meta: Mapping[str, Any]) -> dict[str, normalize.Stats]:
    """The {state, ft, action} Stats stored by BatchPipeline.meta()."""
    s = meta["stats"]
    return normalize.from_json(s if isinstance(s, str) else json.dumps(s))
