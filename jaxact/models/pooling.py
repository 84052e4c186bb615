"""Max-pooling over the two spatial axes of (..., H, W, C) arrays, "SAME" padding, two paths.

- "reduce_window": `flax.linen.max_pool` (XLA's reduce_window; its gradient is XLA's
  select-and-scatter).
- "slices": the max of the window's shifted strided slices, with a gradient written out the
  same way (each offset's share padded back into place and summed). It is the same function
  with the same gradient: the forward max is exact, and the cotangent of each window goes to
  its FIRST maximal element in row-major window order, as select-and-scatter's `>=` selection
  gives it. Only the rounding of a pixel's sum of shares from overlapping windows can differ:
  they are added in float32 (at least) and rounded once. Everything is elementwise work that
  XLA fuses, where select-and-scatter is one kernel of its own.

Which path a traced call takes: `layers.speed_paths(max_pool=...)` or `JAXACT_MAX_POOL`
(default "reduce_window" until a GPU run shows the other faster; see benchmarks/RESULTS.md).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from jaxact.models import layers


def max_pool(x, window: tuple[int, int], strides: tuple[int, int]):
    """Max over (window) patches of the spatial axes (-3, -2), stepping `strides`, SAME padding."""
    if layers.max_pool_path() == "reduce_window":
        return nn.max_pool(x, window, strides=strides, padding="SAME")
    return _max_pool_slices(x, tuple(window), tuple(strides))


def _geometry(shape, window, strides):
    """SAME pads ((lo, hi) per spatial axis, as reduce_window's) and the output's (oh, ow)."""
    pads = lax.padtype_to_pads(shape[-3:-1], window, strides, "SAME")
    out = tuple(-(-n // s) for n, s in zip(shape[-3:-1], strides))
    return pads, out


def _pad_spatial(x, pads, value):
    lead = [(0, 0, 0)] * (x.ndim - 3)
    return lax.pad(x, jnp.asarray(value, x.dtype), lead + [(*pads[0], 0), (*pads[1], 0), (0, 0, 0)])


def _offsets(window):
    return [(i, j) for i in range(window[0]) for j in range(window[1])]  # row-major: the ties' order


def _shifted(xp, i, j, out, strides):
    """xp's elements that offset (i, j) of every window reads: (..., oh, ow, C)."""
    nd = xp.ndim
    start = [0] * (nd - 3) + [i, j, 0]
    limit = list(xp.shape[:-3]) + [i + (out[0] - 1) * strides[0] + 1,
                                   j + (out[1] - 1) * strides[1] + 1, xp.shape[-1]]
    return lax.slice(xp, start, limit, [1] * (nd - 3) + [strides[0], strides[1], 1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _max_pool_slices(x, window, strides):
    return _forward(x, window, strides)[0]


def _forward(x, window, strides):
    pads, out = _geometry(x.shape, window, strides)
    xp = _pad_spatial(x, pads, -jnp.inf)
    y = functools.reduce(jnp.maximum, (_shifted(xp, i, j, out, strides) for i, j in _offsets(window)))
    return y, (x, y)


def _backward(window, strides, residuals, g):
    x, y = residuals
    pads, out = _geometry(x.shape, window, strides)
    xp = _pad_spatial(x, pads, -jnp.inf)
    # A pixel in several windows sums their shares: in float32 at least, then rounded once.
    acc = jnp.promote_types(g.dtype, jnp.float32)
    g = g.astype(acc)
    zero = jnp.zeros((), acc)
    lead = [(0, 0, 0)] * (x.ndim - 3)
    taken = jnp.zeros(y.shape, bool)
    grad = jnp.zeros(xp.shape, acc)
    for i, j in _offsets(window):
        hit = (_shifted(xp, i, j, out, strides) == y) & ~taken
        taken = taken | hit
        # This offset's share back where it was read: padded low by the offset, inside by
        # stride - 1, high by what is left of the padded axis.
        high = (xp.shape[-3] - i - (out[0] - 1) * strides[0] - 1,
                xp.shape[-2] - j - (out[1] - 1) * strides[1] - 1)
        grad = grad + lax.pad(jnp.where(hit, g, zero), zero, lead + [
            (i, high[0], strides[0] - 1), (j, high[1], strides[1] - 1), (0, 0, 0)])
    (top, _), (left, _) = pads
    return (grad[..., top:top + x.shape[-3], left:left + x.shape[-2], :].astype(x.dtype),)


_max_pool_slices.defvjp(_forward, _backward)
