"""The one processing chain between robot data and the network, forward and inverse.

    forward (training batches and acting):  state, s0, F/T, F/T0, images
        -> encode (rail dims)  -> zero F/T at the episode start (statefree: hide state and F/T:
           exact zeros) -> normalize (stats of the *encoded* training split) ; images -> resize
           to the model's size -> ImageNet scaling
    inverse (acting):  the network's normalized chunk -> unnormalize -> decode (add back the
        encoding's reference) -> absolute joint targets

`Chain` is built from a checkpoint's (or pipeline's) metadata, so the batch pipeline, the JAX
policy and the numpy policy apply the same definitions: acting cannot drift from training.
Every array function takes `xp` (jax.numpy by default, or numpy) and this module imports no jax
at import time: the numpy-only policy on the robot's computer imports it unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any, Mapping, Sequence

import numpy as np

from jaxact import encodings, normalize
from jaxact.encodings import default_xp
from jaxact.spec import RobotSpec

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_STAT_FIELDS = ("mean", "std", "min", "max", "q01", "q99")


# ----------------------------------------------------------------------------------- images

@functools.lru_cache(maxsize=64)
def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 weights of an antialiased linear (triangle-kernel) resize along one
    axis — the weights `jax.image.resize(..., "bilinear", antialias=True)` uses: the kernel is
    widened by the downsampling factor, each output row is normalised to sum to one."""
    if n_in < 1 or n_out < 1:
        raise ValueError(f"resize: sizes must be >= 1, got {n_in} -> {n_out}")
    scale = n_out / n_in
    inv = 1.0 / scale
    kernel_scale = max(inv, 1.0)
    sample = (np.arange(n_out, dtype=np.float64) + 0.5) * inv - 0.5
    x = np.abs(sample[None, :] - np.arange(n_in, dtype=np.float64)[:, None]) / kernel_scale
    w = np.maximum(0.0, 1.0 - x)  # (n_in, n_out)
    total = w.sum(0, keepdims=True)
    w = np.where(np.abs(total) > 1000 * np.finfo(np.float32).eps, w / np.where(total != 0, total, 1), 0)
    w = np.where((sample >= -0.5) & (sample <= n_in - 0.5), w, 0)
    return np.ascontiguousarray(w.T).astype(np.float32)


def resize_images(images, size: tuple[int, int] | None, xp=None):
    """(..., H, W, 3) uint8 -> (..., h, w, 3) uint8, antialiased bilinear, rounded to nearest.

    Written as two small matrix products so numpy and jax.numpy compute the same thing (the
    float result can differ in the last bits between backends; rounding to uint8 can then flip
    a low bit on exact .5 ties, which the parity tests allow for)."""
    xp = xp or default_xp()
    if size is None:
        return images
    h, w = int(size[0]), int(size[1])
    if tuple(images.shape[-3:-1]) == (h, w):
        return images
    rows = xp.asarray(resize_matrix(int(images.shape[-3]), h))
    cols = xp.asarray(resize_matrix(int(images.shape[-2]), w))
    x = images.astype(xp.float32)
    x = xp.einsum("hH,...HWc->...hWc", rows, x)
    x = xp.einsum("wW,...hWc->...hwc", cols, x)
    return xp.clip(xp.round(x), 0, 255).astype(xp.uint8)


def imagenet_normalize(images_uint8, xp=None, dtype=None):
    """uint8 RGB -> ImageNet-normalised float (what DINOv2 was trained on; harmless elsewhere)."""
    xp = xp or default_xp()
    x = images_uint8.astype(xp.float32) / 255.0
    x = (x - xp.asarray(IMAGENET_MEAN, xp.float32)) / xp.asarray(IMAGENET_STD, xp.float32)
    return x if dtype is None else x.astype(dtype)


# ------------------------------------------------------------------------------------ chain

def stats_from_arrays(arrays: Mapping[str, Mapping[str, Any]],
                      floors: Mapping[str, float]) -> dict[str, normalize.Stats]:
    """{key: Stats} from `Chain.stats_arrays()`-shaped arrays (possibly traced) and each key's
    std floor (a static float): how jitted code rebuilds the statistics it was passed."""
    return {k: normalize.Stats(**dict(v), count=0, floor=float(floors[k])) for k, v in arrays.items()}


@dataclasses.dataclass(frozen=True, eq=False)
class Chain:
    """encode -> zero F/T -> normalize (and the inverse for actions); images -> model size.

    `stats` may be None while the statistics are being computed (only the encoding steps can
    run then). `image_shape` is the (H, W) the network sees (None: images pass unresized).
    """

    spec: RobotSpec
    encoding: encodings.Encoding | encodings.TracedEncoding
    norm_mode: str = "mean_std"
    stats: Mapping[str, normalize.Stats] | None = None
    image_shape: tuple[int, int] | None = None

    def __post_init__(self):
        if self.norm_mode not in normalize.MODES:
            raise ValueError(f"Chain: unknown norm_mode {self.norm_mode!r}, expected one of "
                             f"{list(normalize.MODES)}")
        if tuple(self.encoding.rail_dims) != tuple(self.spec.rail_dims):
            raise ValueError(f"Chain: encoding rail dims {self.encoding.rail_dims} differ from "
                             f"the robot's {self.spec.rail_dims}")
        if self.stats is not None:
            need = ["state", "action"] + (["ft"] if self.spec.has_ft else [])
            missing = [k for k in need if k not in self.stats]
            if missing:
                raise ValueError(f"Chain: statistics lack {missing} (expected {need})")
            for k, d in (("state", self.spec.state_dim), ("action", self.spec.action_dim),
                         ("ft", self.spec.ft_dim)):
                if k in self.stats and self.stats[k].dim != d:
                    raise ValueError(f"Chain: stats[{k!r}] is {self.stats[k].dim}-D, expected {d}")
        if self.image_shape is not None:
            object.__setattr__(self, "image_shape", tuple(int(v) for v in self.image_shape))

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def make(cls, spec: RobotSpec, encoding: str, norm_mode: str = "mean_std", stats=None,
             image_shape=None) -> "Chain":
        if isinstance(stats, str):
            stats = normalize.from_json(stats)
        return cls(spec, encodings.get(encoding, spec.rail_dims), norm_mode,
                   None if stats is None else dict(stats), image_shape)

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], where: str = "checkpoint metadata") -> "Chain":
        """From a checkpoint's metadata (its "data" entry is the pipeline's meta(), the model's
        input size is "image_shape") or from a pipeline's meta() alone."""
        data = meta.get("data", meta)
        try:
            spec = RobotSpec.from_dict(data["spec"])
            stats = data["stats"]
            stats = normalize.from_json(stats if isinstance(stats, str) else json.dumps(stats),
                                        where=f"{where}: stats")
            image_shape = meta.get("image_shape", data.get("image_shape"))
            return cls.make(spec, data["encoding"], data.get("norm_mode", "mean_std"), stats,
                            image_shape)
        except KeyError as e:
            raise ValueError(f"{where}: missing key {e.args[0]!r} (expected the pipeline's "
                             "meta(): spec, encoding, norm_mode, stats)") from None
        except ValueError as e:  # an unknown encoding, a bad spec or statistics: name the file
            message = str(e)
            raise ValueError(message if message.startswith(where) else f"{where}: {message}") \
                from None

    def to_meta(self) -> dict[str, Any]:
        if not isinstance(self.encoding, encodings.Encoding):
            raise ValueError("Chain.to_meta: this chain's encoding is traced (flags, no name); "
                             "write metadata from the chain of the named encoding")
        return {
            "spec": self.spec.to_dict(),
            "encoding": self.encoding.name,
            "rail_dims": list(self.encoding.rail_dims),
            "norm_mode": self.norm_mode,
            "stats": None if self.stats is None else normalize.to_json(self.stats),
            "image_shape": None if self.image_shape is None else list(self.image_shape),
        }

    def stats_arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """The statistics as float32 arrays: what jitted code takes as a *traced* argument, so
        training and acting compute the normalization from the same float32 values with the
        same operations (baked-in constants let XLA fold them differently: 1-ulp drift)."""
        return {k: {f: np.asarray(getattr(v, f), np.float32) for f in _STAT_FIELDS}
                for k, v in self._all_stats().items()}

    def with_stats_arrays(self, arrays: Mapping[str, Mapping[str, Any]]) -> "Chain":
        """This chain with statistics rebuilt from `stats_arrays()` (possibly traced)."""
        floors = {k: v.floor for k, v in self._all_stats().items()}
        return dataclasses.replace(self, stats=stats_from_arrays(arrays, floors))

    def _all_stats(self) -> Mapping[str, normalize.Stats]:
        if self.stats is None:
            raise ValueError("Chain: no normalization statistics yet (computing them?)")
        return self.stats

    # ---- forward ----------------------------------------------------------------------------
    def _stats(self, key: str) -> normalize.Stats:
        if self.stats is None:
            raise ValueError("Chain: no normalization statistics yet (computing them?)")
        return self.stats[key]

    def encode_state(self, state, state0, xp=None):
        return self.encoding.encode_state(state, state0, xp)

    def encode_actions(self, actions, state, state0, xp=None):
        return self.encoding.encode_actions(actions, state, state0, xp)

    def zero_ft(self, ft, ft0, xp=None):
        """The F/T as this encoding feeds it, before normalization (what its statistics are
        computed over): zeroed at the episode start, or all zeros for statefree."""
        return self.encoding.encode_ft(ft, ft0, xp)

    def model_state(self, state, state0, xp=None):
        """The normalized encoded state the network sees, (..., D); exact zeros for an encoding
        that hides the whole state (statefree), whatever the statistics."""
        xp = xp or default_xp()
        encoded = self.encode_state(state, state0, xp)
        return encodings.select(
            self.encoding.flag("hide_state"), lambda: xp.zeros_like(encoded),
            lambda: normalize.normalize(encoded, self._stats("state"), self.norm_mode, xp), xp)

    def model_ft(self, ft, ft0, xp=None):
        """The normalized F/T (zeroed at the episode start) the network sees, (..., 6): exact
        zeros for an encoding that hides it (statefree), whatever the statistics; an empty
        (..., 0) array for robots without an F/T sensor."""
        xp = xp or default_xp()
        if not self.spec.has_ft:
            return xp.zeros((*xp.asarray(ft).shape[:-1], 0), xp.float32)
        encoded = self.zero_ft(ft, ft0, xp)
        return encodings.select(
            self.encoding.flag("ft_input"),
            lambda: normalize.normalize(encoded, self._stats("ft"), self.norm_mode, xp),
            lambda: xp.zeros_like(encoded), xp)

    def model_targets(self, actions, state, state0, xp=None):
        """The normalized encoded action chunk the network learns, (..., H, D)."""
        return normalize.normalize(self.encode_actions(actions, state, state0, xp),
                                   self._stats("action"), self.norm_mode, xp)

    def model_images(self, images, xp=None):
        """uint8 camera images (..., H, W, 3) -> uint8 at the network's input size."""
        return resize_images(images, self.image_shape, xp)

    # ---- inverse ----------------------------------------------------------------------------
    def decode_actions(self, actions_n, state, state0, xp=None):
        """The network's normalized chunk (..., H, D) -> absolute joint targets (..., H, D),
        decoded with the reference of the step it was predicted at (`state`, `state0`)."""
        encoded = normalize.unnormalize(actions_n, self._stats("action"), self.norm_mode, xp)
        return self.encoding.decode_actions(encoded, state, state0, xp)


# ---------------------------------------------------------------------------- observations

def check_observation(obs: Any, spec: RobotSpec, cameras: Sequence[str],
                      image_shape: tuple[int, int]) -> dict[str, Any]:
    """One world's observation {"state", "ft", "images": {camera: uint8 (H, W, 3)}} as float32 /
    uint8 numpy arrays, or a clear error naming what is missing or malformed. Both policies (JAX
    and numpy) check what they are fed with this."""
    if not isinstance(obs, Mapping):
        raise ValueError(f"policy: an observation is a dict with 'state', 'ft', 'images'; got "
                         f"{type(obs).__name__}")
    need = ["state", "images"] + (["ft"] if spec.has_ft else [])
    missing = [k for k in need if k not in obs]
    if missing:
        raise ValueError(f"policy: observation lacks {missing} (expected keys {need})")
    out: dict[str, Any] = {}
    for key, dim, what in (("state", spec.state_dim, "joints " + ", ".join(spec.joint_names)),
                           ("ft", spec.ft_dim, "force + torque")):
        if key not in need:
            out[key] = np.zeros((0,), np.float32)
            continue
        try:
            a = np.asarray(obs[key])
        except (ValueError, TypeError) as e:  # ragged nested lists and the like
            raise ValueError(f"policy: obs[{key!r}] must be a ({dim},) array of real numbers "
                             f"({what}), got {type(obs[key]).__name__} ({e})") from None
        real = np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
        if a.shape != (dim,) or not real:
            raise ValueError(f"policy: obs[{key!r}] must be a ({dim},) array of real numbers "
                             f"({what}), got {a.dtype} {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"policy: obs[{key!r}] has non-finite values: {a.tolist()}")
        out[key] = a.astype(np.float32)
    imgs = obs["images"]
    if not isinstance(imgs, Mapping):
        raise ValueError(f"policy: obs['images'] must map camera names to images, got "
                         f"{type(imgs).__name__}")
    absent = [c for c in cameras if c not in imgs]
    if absent:
        raise ValueError(f"policy: obs['images'] lacks cameras {absent} (the policy was trained "
                         f"on {list(cameras)}; got {sorted(imgs)})")
    want = (*image_shape, 3)
    images = {}
    for c in cameras:
        try:
            a = np.asarray(imgs[c])
        except (ValueError, TypeError) as e:
            raise ValueError(f"policy: obs['images'][{c!r}] must be a uint8 RGB array, got "
                             f"{type(imgs[c]).__name__} ({e})") from None
        if a.dtype != np.uint8:
            raise ValueError(f"policy: obs['images'][{c!r}] must be uint8 RGB, got {a.dtype}")
        if a.shape != want:
            raise ValueError(f"policy: obs['images'][{c!r}] must be {want} (the training data's "
                             f"image size), got {a.shape}")
        images[c] = a
    out["images"] = images
    return out
