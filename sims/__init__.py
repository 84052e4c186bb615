"""sims: the simulated rail robot and shelf world, in MuJoCo MJX."""

from jaxact import _xla

_xla.configure()


def make(name: str = "bottle_recovery", **kwargs):
    """Build an env (see `sims.env.make`); imported lazily so `import sims` stays light."""
    from sims.env import make as _make

    return _make(name, **kwargs)
