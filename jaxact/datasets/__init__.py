"""Datasets: the native on-disk format, validation, the ACT batch pipeline, importers/exporters.

    import jaxact.datasets as jd
    ds = jd.write_dataset(path, episodes, spec, source="...")   # or jd.open_dataset(path)
    train_ids, val_ids = jd.split_episodes(ds, val_fraction=0.1, seed=0)
    pipe = jd.BatchPipeline(ds, episodes=train_ids, encoding="eps", chunk=100, batch_size=128)
    batch = pipe.batch(step)

The on-disk format is documented in data/README.md.
"""

from jaxact.datasets.format import (
    FORMAT_VERSION,
    Dataset,
    append_episodes,
    compact_dataset,
    open_dataset,
    prune_versions,
    validate_dataset,
    write_dataset,
)

# The batch pipeline and augmentation need jax; the format, validation, importers and the
# `python -m jaxact.datasets` tools do not, so those names load on first use (1.8 s of jax
# import saved for every tool that only reads or writes data).
_LAZY = {"AugmentConfig": "image_augment", "augment_images": "image_augment",
         "BatchPipeline": "pipeline", "split_episodes": "sampling", "stats_from_meta": "pipeline"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"jaxact.datasets.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'jaxact.datasets' has no attribute {name!r}")


__all__ = [
    "FORMAT_VERSION",
    "AugmentConfig",
    "BatchPipeline",
    "Dataset",
    "append_episodes",
    "augment_images",
    "compact_dataset",
    "open_dataset",
    "prune_versions",
    "split_episodes",
    "stats_from_meta",
    "validate_dataset",
    "write_dataset",
]
