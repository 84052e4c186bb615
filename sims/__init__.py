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
