"""Named dataset recipes for `sims.collect` (`--recipe NAME`, `collect.ensure_dataset(NAME)`).

| recipe | episodes | images | for |
|---|---|---|---|
| `smoke` | 64 | none stored: `sim/qpos` + layout (re-render at 32x32) | `python -m sims.collect --out data/smoke` (the defaults) |
| `quickstart` | 12 | 32x32 x 3 cameras, stored | `python -m jaxact.train`'s CPU quickstart: minutes on 2 cores |
| `paper` | 2500 | none stored: `sim/qpos` + layout, re-rendered on device | the paper-scale GPU dataset |

All demonstrations are in-distribution layouts (ID cabinets x ID levels x ID bottle types) of
environments A and B, like the paper's training data; OOD layouts are for evaluation only.
Rendering stored images costs more than the rollouts on a CPU (sims.render: a few hundred
32x32 camera frames/s here), hence the small quickstart and image-free smoke/paper recipes.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str
    episodes: int
    environments: tuple[str, ...] = ("A", "B")
    seed: int = 0
    batch: int = 8
    image_size: int = 32  # 0: store sim state only
    render_size: int | None = None  # with image_size 0: the size the images are re-rendered at
    split: str = "id"
    note: str = ""

    def kwargs(self) -> dict:
        return {"episodes": self.episodes, "environments": list(self.environments),
                "seed": self.seed, "batch": self.batch, "image_size": self.image_size,
                "render_size": self.render_size, "split": self.split}


RECIPES = {
    r.name: r
    for r in (
        Recipe("smoke", episodes=64, image_size=0, render_size=32,
               note="the CLI defaults: no stored images, so 64 episodes take minutes on a CPU"),
        Recipe("quickstart", episodes=12, batch=8, image_size=32,
               note="CPU quickstart of python -m jaxact.train"),
        Recipe("paper", episodes=2500, batch=512, image_size=0, render_size=224,
               note="paper scale (2500 episodes, A+B); images re-rendered on device"),
    )
}


def names() -> tuple[str, ...]:
    return tuple(RECIPES)


def get(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown dataset recipe {name!r}; available: {sorted(RECIPES)}")
    return RECIPES[name]
