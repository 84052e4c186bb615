"""jaxact: Action Chunking Transformers for robots on linear rails, in JAX/Flax."""

from jaxact import _xla

_xla.configure()

__version__ = "0.1.0"
