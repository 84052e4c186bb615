"""Shared test set-up: CPU XLA flags before jax is imported, and the persistent compile cache."""

import os

import jaxact  # noqa: F401  (sets XLA_FLAGS before jax is imported)
import jax
import pytest

_cache = os.environ.get("JAXACT_COMPILATION_CACHE")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def train_dataset(tmp_path_factory):
    """The small synthetic dataset (8 episodes, 32x32 images) the training tests share."""
    import jaxact.datasets as jd
    from jaxact.datasets.synthetic import make_episodes
    from jaxact.spec import GHOST

    path = tmp_path_factory.mktemp("train_data") / "ds"
    jd.write_dataset(path, make_episodes(8, length=(20, 30), image_shape=(32, 32), seed=0),
                     GHOST, source="synthetic (tests/conftest.py)")
    return path
