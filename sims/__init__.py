"""sims: the simulated rail robot and shelf world, in MuJoCo MJX."""

from jaxact import _xla

_xla.configure()
