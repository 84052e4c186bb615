"""Shared test set-up: CPU XLA flags before jax is imported, and the persistent compile cache."""

import os

import jaxact  # noqa: F401  (sets XLA_FLAGS before jax is imported)
import jax

_cache = os.environ.get("JAXACT_COMPILATION_CACHE")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
