"""Dataset figures (paper Fig. 4 and Fig. 6): the plotted data and the PNGs."""

import matplotlib.image as mpimg
import numpy as np

import jaxact.datasets as jd
from jaxact import plots
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST


def test_dataset_figures(tmp_path):
    eps = make_episodes(12, length=(20, 40), seed=5)
    ds = jd.write_dataset(tmp_path / "d", eps, GHOST)
    # Fig. 4 data: absolute start values of every episode.
    np.testing.assert_array_equal(plots.start_positions(ds), [e["state"][0] for e in eps])
    # Fig. 6 data: episode-relative rails, starting at 0, time in seconds at the dataset rate.
    chosen = plots.random_episodes(ds, 5, seed=1)
    assert len(set(chosen.tolist())) == 5
    t, rel = plots.relative_rail_trajectory(ds, chosen[0])
    s = eps[chosen[0]]["state"].astype(np.float64)
    np.testing.assert_allclose(rel, s[:, :2] - s[0, :2])
    np.testing.assert_allclose(t[1] - t[0], 1 / GHOST.fps)
    assert plots.main(["dataset", str(tmp_path / "d"), "--out", str(tmp_path / "fig")]) == 0
    for name in ("start_distribution.png", "relative_trajectories.png"):
        img = mpimg.imread(tmp_path / "fig" / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img[..., :3].std() > 0.05  # drawn, not blank
    assert plots.main(["dataset", str(tmp_path / "missing")]) == 2
