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
from jaxact.datasets.image_augment import AugmentConfig, augment_images
from jaxact.datasets.pipeline import BatchPipeline, split_episodes, stats_from_meta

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
