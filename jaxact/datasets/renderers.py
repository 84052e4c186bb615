"""Renderers of datasets that store simulator state instead of camera images.

Such a dataset names its renderer in its metadata (`meta["extra"]["renderer"]`); a renderer is
registered under that name as a `jaxact.renderers` entry point (see pyproject.toml) whose
object is a factory `factory(image_shape (H, W), cameras) -> render(sim_batch) ->
(B, n_cam, H, W, 3) uint8` (pure JAX, usable inside jit). Training finds the renderer through
the name, so the learning code never imports a simulator package.
"""

from __future__ import annotations

import importlib.metadata
from typing import Any, Callable

ENTRY_POINT_GROUP = "jaxact.renderers"
# Datasets written before the name was recorded: the writer's `source` names the renderer.
_BY_SOURCE = {"sims.collect": "bottle_recovery"}


def renderer_name(meta: dict[str, Any]) -> str | None:
    name = meta.get("extra", {}).get("renderer")
    return name or _BY_SOURCE.get(meta.get("source", ""))


def available() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def load_renderer(ds) -> Callable:
    """The renderer factory the dataset `ds` names (a clear error if it names none, or if
    no installed package provides it)."""
    name = renderer_name(ds.meta)
    if name is None:
        raise ValueError(f"{ds.root}: stores simulator state but names no renderer "
                         f"(meta.json extra.renderer); cannot draw its camera frames")
    eps = available()
    if name not in eps:
        raise ValueError(f"{ds.root}: its frames are drawn by the renderer {name!r}, which no "
                         f"installed package provides (entry points {ENTRY_POINT_GROUP!r}: "
                         f"{sorted(eps) or 'none'}); install the package that made it "
                         f"(pip install -e . for the sims package)")
    return eps[name].load()
