"""Frozen-backbone feature cache: backbone(images) computed once per dataset frame.

With a frozen backbone and no image augmentation, a frame's features never change during
training, so recomputing them every step (the ViT-S/14 is most of the paper model's FLOPs) is
wasted work. The cache is a memory-mapped .npy array on the host, (frames, n_cam, h, w, C), in
the model's compute precision (float32; float16 storage for bf16 runs), keyed by a hash of the
backbone params, image size and dataset; batches gather their rows by (episode_index,
frame_index). Host memory/disk: frames * n_cam * h * w * C * itemsize (paper config, 224²
ViT-S/14: 3 * 256 * 384 * 4 B = 1.2 MB per frame in fp32).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxact._files import atomic_target
from jaxact.checkpoint import state_checksum
from jaxact.models.act import ACTConfig, backbone_features


class FeatureCache:
    def __init__(self, path: Path, ds, row_to_slot: np.ndarray, array: np.ndarray):
        self.path = path
        self.ds = ds
        self.row_to_slot = row_to_slot
        self.array = array

    @classmethod
    def build(cls, directory: Path, ds, episodes, act_cfg: ACTConfig, params, image_size: int,
              batch: int = 32, log=print) -> "FeatureCache":
        from jaxact.transforms import resize_images  # noqa: PLC0415

        episodes = np.asarray(episodes, np.int64)
        rows = np.concatenate([np.arange(ds.episode_starts[e], ds.episode_starts[e]
                                         + ds.episode_lengths[e]) for e in episodes])
        store_dtype = np.float32 if act_cfg.dtype == "float32" else np.float16
        key = hashlib.sha256(json.dumps({
            "backbone": act_cfg.backbone, "dtype": act_cfg.dtype, "image_size": image_size,
            "params": state_checksum(params["backbone"]), "dataset": str(ds.root),
            "version": ds.version, "episodes": episodes.tolist(),
        }, sort_keys=True).encode()).hexdigest()[:16]
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"{key}.npy"
        row_to_slot = np.full(ds.num_frames, -1, np.int64)
        row_to_slot[rows] = np.arange(rows.size)
        if path.exists():
            log(f"feature cache: reusing {path}")
            return cls(path, ds, row_to_slot, np.load(path, mmap_mode="r"))

        cams = ds.spec.cameras
        size = (image_size, image_size) if image_size else None
        fn = jax.jit(lambda p, im: backbone_features(act_cfg, p, resize_images(im, size, jnp)))
        bb_params = params
        probe = fn(bb_params, _frames(ds, cams, rows[:1]))
        shape = (rows.size, *probe.shape[1:])
        log(f"feature cache: computing {shape} {np.dtype(store_dtype).name} features of "
            f"{rows.size} frames -> {path}")
        with atomic_target(path) as tmp:  # complete or absent, never half-written
            arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=store_dtype, shape=shape)
            for i in range(0, rows.size, batch):
                r = rows[i: i + batch]
                imgs = _frames(ds, cams, r)
                if len(r) < batch:  # one compiled shape: pad the last block
                    imgs = np.concatenate([imgs, np.repeat(imgs[-1:], batch - len(r), 0)])
                arr[i: i + len(r)] = np.asarray(fn(bb_params, imgs))[: len(r)].astype(store_dtype)
            arr.flush()
            del arr
        return cls(path, ds, row_to_slot, np.load(path, mmap_mode="r"))

    def gather(self, batch) -> np.ndarray:
        ep = np.asarray(batch["episode_index"], np.int64)
        t = np.asarray(batch["frame_index"], np.int64)
        slots = self.row_to_slot[self.ds.episode_starts[ep] + t]
        if (slots < 0).any():
            raise ValueError(f"feature cache {self.path}: frames outside the cached split")
        order = np.argsort(slots)  # sorted reads are kinder to the page cache
        out = np.empty((len(slots), *self.array.shape[1:]), self.array.dtype)
        out[order] = self.array[slots[order]]
        return out


def _frames(ds, cams, rows) -> np.ndarray:
    return np.stack([ds.columns[f"images/{c}"].take(rows) for c in cams], axis=1)
