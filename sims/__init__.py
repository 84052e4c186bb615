"""sims: the simulated rail robot and shelf world, in MuJoCo MJX."""

from jaxact import _xla

_xla.configure()


def _import_mjx_quietly() -> None:
    """Import mujoco.mjx once with its optional-backend notice silenced: without the (GPU-only)
    warp package it prints "Failed to import warp: ..." twice on every import, which says
    nothing to a user of the JAX backend we use. Anything else it prints is passed on."""
    import contextlib
    import io
    import sys

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    rest = [ln for ln in buf.getvalue().splitlines()
            if not ln.startswith(("Failed to import warp:", "Failed to import mujoco_warp:"))]
    if rest:
        print("\n".join(rest), file=sys.stdout)


_import_mjx_quietly()


def make(name: str = "bottle_recovery", **kwargs):
    """Build an env (see `sims.env.make`)."""
    from sims.env import make as _make

    return _make(name, **kwargs)


# On the CPU backend, jaxlib's batched LAPACK Cholesky (MJX's Newton solver, one factorization per
# world) can deadlock XLA's thread pool: measured on the 2-core CI machine (jax 0.10.2),
# `sims.collect --batch 176` hung for good at its first batch, every worker parked inside the
# Cholesky kernel's ParallelBatchMap (gdb), with and without --xla_cpu_multi_thread_eigen=false;
# batches of 72, 128 and 129 ran. So CPU rollouts step at most this many worlds per call.
CPU_MAX_WORLDS = 128


def max_worlds(batch: int) -> int:
    """The number of worlds one jitted MJX rollout may step on this backend (see above)."""
    import jax

    return min(int(batch), CPU_MAX_WORLDS) if jax.default_backend() == "cpu" else int(batch)


def in_world_slices(fn, n: int, *batched):
    """`fn(*batched)` for n worlds (every leaf of `batched` and of fn's result has the world axis
    first), called on at most `max_worlds(n)` worlds at a time where the backend needs it. Every
    slice is padded to the same size (repeats of its last world), so one compiled program serves
    them all; the results are trimmed and concatenated, equal to one call's up to float rounding
    (each world's episode depends on its own key and layout only)."""
    import jax
    import jax.numpy as jnp

    per = max_worlds(n)
    if per >= n:
        return fn(*batched)

    def rows(lo: int, hi: int):
        def take(x):
            x = x[lo:hi]
            return x if hi - lo == per else jnp.concatenate(
                [x, jnp.repeat(x[-1:], per - (hi - lo), axis=0)])
        return jax.tree.map(take, batched)

    parts = []
    for lo in range(0, n, per):
        hi = min(lo + per, n)
        parts.append(jax.tree.map(lambda y, m=hi - lo: y[:m], fn(*rows(lo, hi))))
    return jax.tree.map(lambda *ys: jnp.concatenate(ys), *parts)
