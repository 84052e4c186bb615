"""The host side of a batch: s_t, s_0, F/T at t and at the episode start, the next `chunk`
actions (edge-padded past the episode end, with a mask) and the images — or the sim arrays a
`render_fn` draws them from on device — read straight from the memory-mapped arrays (numpy).
"""

from __future__ import annotations

import concurrent.futures
from typing import Callable

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from jaxact.datasets.format import Dataset


def render_image_shape(ds: Dataset, render_fn: Callable, batch_size: int,
                       where: str) -> tuple[int, int]:
    """The (H, W) that `render_fn` draws from a batch of `ds`'s sim arrays (traced shapes
    only), checked to be (B, n_cam, H, W, 3) uint8 for the dataset's cameras."""
    if not (ds.sim_keys or ds.sim_episode_keys):
        raise ValueError(f"{where}: render_fn given but the dataset has no 'sim' arrays")
    spec_in = {}
    for k in ds.sim_keys:
        col = ds.columns[f"sim/{k}"]
        spec_in[k] = jax.ShapeDtypeStruct((batch_size, *col.shape[1:]), col.dtype)
    for k, col in ds.sim_episode.items():
        spec_in[k] = jax.ShapeDtypeStruct((batch_size, *col.shape[1:]), col.dtype)
    out = jax.eval_shape(render_fn, spec_in)
    cameras = ds.spec.cameras
    if (len(out.shape) != 5 or out.shape[:2] != (batch_size, len(cameras))
            or out.shape[-1] != 3 or out.dtype != jnp.uint8):
        raise ValueError(
            f"{where}: render_fn returned {out.shape} {out.dtype}, expected "
            f"({batch_size}, {len(cameras)}, H, W, 3) uint8 for cameras {list(cameras)}"
        )
    return (int(out.shape[2]), int(out.shape[3]))


class HostGather:
    """Reads the samples (episode, t) of a batch from `ds`. `image_shape` None: no stored
    images to read; `render` True: the sim arrays instead; `load_images` False: neither.
    `threads` copy the cameras of a batch in parallel (0: in this thread)."""

    def __init__(self, ds: Dataset, chunk: int, image_shape, render: bool, load_images: bool,
                 threads: int):
        self.ds, self.spec, self.chunk = ds, ds.spec, chunk
        self.image_shape, self.render, self.load_images = image_shape, render, load_images
        self._pool = concurrent.futures.ThreadPoolExecutor(max(1, threads)) if threads else None

    def lowdim(self, ep, t, with_actions=True) -> dict[str, np.ndarray]:
        """state, state0 (the episode's first), ft, ft0 and the action chunk with its mask."""
        ds = self.ds
        start = ds.episode_starts[ep]
        length = ds.episode_lengths[ep]
        row = start + t
        # s0 and the F/T zero: the episode's first frame, or the origin recorded for an episode
        # that continues another (a branch from a state a policy visited).
        out = {
            "state": ds.columns["state"].take(row),
            "state0": ds.origin_state[ep],
        }
        if self.spec.has_ft:
            out["ft"] = ds.columns["ft"].take(row)
            out["ft0"] = ds.origin_ft[ep]
        if with_actions:
            k = np.arange(self.chunk)
            mask = (t[:, None] + k) < length[:, None]
            rows = np.minimum(row[:, None] + k, (start + length - 1)[:, None])
            out["actions"] = ds.columns["action"].take(rows)
            out["action_mask"] = mask
        return out

    def batch(self, ep, t) -> dict[str, np.ndarray]:
        """Everything the device part needs for the samples (ep, t)."""
        out = self.lowdim(ep, t)
        out["episode_index"] = ep.astype(np.int32)
        out["frame_index"] = t.astype(np.int32)
        row = self.ds.episode_starts[ep] + t
        if not self.load_images:
            pass
        elif self.render:
            sim = {k: self.ds.columns[f"sim/{k}"].take(row) for k in self.ds.sim_keys}
            sim.update({k: col.take(ep) for k, col in self.ds.sim_episode.items()})
            out["sim"] = sim
        elif self.image_shape is not None:
            out["images"] = self._images(row)
        return out

    def _images(self, row) -> np.ndarray:
        cams = self.spec.cameras
        h, w = self.image_shape
        buf = np.empty((len(row), len(cams), h, w, 3), np.uint8)
        cols = [self.ds.columns[f"images/{c}"] for c in cams]

        def fill(i):
            cols[i].copy_rows(row, buf[:, i])

        if self._pool is not None and len(cams) > 1:
            list(self._pool.map(fill, range(len(cams))))
        else:
            for i in range(len(cams)):
                fill(i)
        return buf
