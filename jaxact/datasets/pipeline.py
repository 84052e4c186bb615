"""The ACT batch pipeline: (seed, step) -> a batch of encoded, normalized training samples.

`BatchPipeline` composes the parts: sampling.py (the split, and (seed, step) -> (episode, t)),
gather.py (the host part), statistics.py (the split's statistics and envelope), and here the
device part and the metadata a checkpoint carries.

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
import functools
import warnings
from typing import Any, Callable, Iterator, Mapping

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from jaxact import encodings, execution, normalize, transforms
from jaxact.datasets import statistics
from jaxact.datasets import validate as V
from jaxact.datasets.format import Dataset
from jaxact.datasets.gather import HostGather, render_image_shape
from jaxact.datasets.image_augment import AugmentConfig, augment_images, share_keys
from jaxact.datasets.sampling import SPLIT_RULE, FrameSampler, split_episodes  # noqa: F401
from jaxact.datasets.statistics import STATS_KEYS, stats_from_meta  # noqa: F401


def device_batch(chain: transforms.Chain, augment: AugmentConfig | None,
                 render_fn: Callable | None, rows: tuple[int, int], s0_noise: float, h: dict,
                 key, stats: dict, flags: Mapping[str, Any] | None = None) -> dict:
    """The device part of a batch (jitted): the chain's encode -> zero F/T -> normalize with
    the statistics as traced arrays (as in the policy), the rendering and the augmentation.
    `flags` (`Encoding.flag_arrays()`, traced) make the encoding an argument of the program
    too, as in the policy: pipelines of every encoding then compile one program, which the
    persistent compilation cache shares between a study's processes.
    `rows` = (first, global batch size) of the rows in `h` (augmentation draws per global row).
    `s0_noise` > 0: the s0 that state and targets are encoded against is moved on the rail dims
    by N(0, s0_noise^2) per sample (one draw per global row, shared by the state and the whole
    chunk, so the target relative to the state is unchanged)."""
    chain = chain.with_stats_arrays(stats)
    if flags is not None:
        chain = dataclasses.replace(
            chain, encoding=encodings.TracedEncoding(chain.encoding.rail_dims, flags))
    s, s0 = h["state"], h["state0"]
    s0_enc = s0
    if s0_noise:
        first, total = rows
        rails = list(chain.spec.rail_dims)
        keys = share_keys(jax.random.fold_in(key, 2), total, first, s.shape[0])
        noise = jax.vmap(lambda k: jax.random.normal(k, (len(rails),)))(keys)
        s0_enc = s0.at[:, rails].add(s0_noise * noise)
    out = {
        "state": chain.model_state(s, s0_enc, jnp),
        "actions": chain.model_targets(h["actions"], s, s0_enc, jnp),
        "action_mask": h["action_mask"],
        "state_raw": s,
        "state0": s0,
        "episode_index": h["episode_index"],
        "frame_index": h["frame_index"],
    }
    out["ft"] = chain.model_ft(h.get("ft", jnp.zeros((s.shape[0], 0))), h.get("ft0"), jnp)
    if "sim" in h:
        images = render_fn(h["sim"])
    elif "images" in h:
        images = h["images"]
    else:
        images = None
    if images is not None:
        out["images"] = augment_images(images, jax.random.fold_in(key, 1), augment, rows)
    return out


def _device_batch_of_step(seed: int, fn: Callable, h: dict, step, stats: dict,
                          flags: Mapping[str, Any]) -> dict:
    """`fn` with the batch's key derived inside the jitted program from `step` (a uint32
    array): deriving it on the host took two eager device ops per step."""
    return fn(h, jax.random.fold_in(jax.random.PRNGKey(seed), step), stats, flags)


class BatchPipeline:
    """Deterministic ACT batches: `batch(step)` is a pure function of (seed, step).

    Args beyond the contract: `render_fn(sim_batch) -> (B, n_cam, H, W, 3) uint8` draws the
    images on device from the dataset's 'sim' / 'sim_episode' arrays (one dict of both, each
    (B, ...)) instead of reading stored images; `stats` reuses statistics (e.g. the training
    split's, for a validation pipeline, or a checkpoint's `meta()["stats"]` JSON);
    Statistics computed here use at most `statistics.STATS_SAMPLES` (episode, t) samples for
    the actions (a seeded uniform subset beyond it; state and F/T use every frame).
    `load_images=False` leaves "images" out of the batch (e.g. when backbone features come
    from a cache keyed by the batch's episode_index/frame_index), saving the gather and copy;
    `threads` gather the cameras of a batch in parallel. `sharding` (e.g.
    `NamedSharding(mesh, P("data"))` over this host's devices) places every batch array split
    along its leading (batch) axis: host arrays go straight to their devices, and the outputs
    come out sharded the same way (batch_size must divide evenly).
    `rows` = (lo, hi): this process builds only rows lo..hi-1 of every global batch of
    `batch_size` (multi-process training: each host gathers, transfers, renders and augments
    its own share, on its own devices); the rows are exactly those of the whole batch.
    `s0_noise` (m): see `device_batch` (training only; the checkpoint's config records it).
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
        threads: int = 4,
        load_images: bool = True,
        sharding: "jax.sharding.Sharding | None" = None,
        rows: tuple[int, int] | None = None,
        s0_noise: float = 0.0,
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
        lo, hi = (0, self.batch_size) if rows is None else (int(rows[0]), int(rows[1]))
        if not 0 <= lo < hi <= self.batch_size:
            raise ValueError(f"{where}: rows {rows} is not a range of rows of a batch of "
                             f"{self.batch_size} (expected 0 <= lo < hi <= {self.batch_size})")
        self.rows = (lo, hi)
        self.augment = AugmentConfig.make(augment)
        self.render_fn = render_fn
        self.load_images = bool(load_images)
        lengths = ds.episode_lengths[self.episodes]
        self.frames = FrameSampler(self.episodes, lengths, self.seed, self.batch_size)
        self.num_frames = self.frames.num_frames

        short = self.episodes[lengths < self.chunk]
        if short.size:
            warnings.warn(
                f"{where}: {short.size} episode(s) shorter than the action chunk "
                f"({self.chunk} steps), e.g. episode {int(short[0])} with "
                f"{int(ds.episode_lengths[short[0]])} frames; their chunks are padded "
                f"(action_mask False past the end)",
                stacklevel=2,
            )

        if render_fn is not None:
            self.image_shape = render_image_shape(ds, render_fn, hi - lo, where)
        else:
            self.image_shape = ds.image_shape if ds.stores_images else None
        V.check_image_size(self.image_shape, image_size, where)
        self.gather = HostGather(ds, self.chunk, self.image_shape, render_fn is not None,
                                 self.load_images, threads)

        self.stats_sample_count = 0  # (episode, t) samples the action statistics used
        if stats is None:
            self.stats, self.stats_sample_count = statistics.compute_stats(
                self.chain, self.gather, self.frames, statistics.STATS_SAMPLES)
        else:
            self.stats = statistics.as_stats(stats, where=f"{where}: stats")
        try:
            self.chain = dataclasses.replace(self.chain, stats=self.stats)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        self.envelope = statistics.envelope(ds, self.frames)
        self._stats_arrays = self.chain.stats_arrays()
        self._encoding_flags = self.chain.encoding.flag_arrays()
        self.sharding = sharding
        self.s0_noise = float(s0_noise)
        if not (np.isfinite(self.s0_noise) and self.s0_noise >= 0):
            raise ValueError(f"{where}: s0_noise must be a number >= 0 (m), got {s0_noise}")
        fn = functools.partial(_device_batch_of_step, self.seed, functools.partial(
            device_batch, self.chain, self.augment, self.render_fn, (lo, self.batch_size),
            self.s0_noise))
        if sharding is None:
            self._device_fn = jax.jit(fn)
        else:
            self._device_fn = jax.jit(fn, out_shardings=sharding)

    # ------------------------------------------------------------------------------------
    # host side

    def sample_indices(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """The (episode, t) pairs of batch `step`: uniform over the frames of the split."""
        return self.frames.sample(step)

    def host_batch(self, step: int) -> dict[str, np.ndarray]:
        """Everything batch(step) needs (this pipeline's rows of it), gathered on the host."""
        lo, hi = self.rows
        ep, t = self.sample_indices(step)
        return self.gather.batch(ep[lo:hi], t[lo:hi])

    # ------------------------------------------------------------------------------------
    # device side

    def _to_device(self, host: dict, step: int) -> dict:
        if self.sharding is not None:
            host = jax.device_put(host, self.sharding)
        return self._device_fn(host, np.uint32(step), self._stats_arrays, self._encoding_flags)

    def batch(self, step: int) -> dict[str, jnp.ndarray]:
        """The batch of `step` (device arrays; this pipeline's rows of it); see the module
        docstring for the keys."""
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
    # metadata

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
