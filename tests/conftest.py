"""Shared test set-up: CPU XLA flags before jax is imported, and the persistent compile cache."""

import hashlib
import os
import re
from pathlib import Path

# The suite is compile-bound on CPU (MJX rollouts and renders of a few steps): LLVM at -O0
# compiles those programs ~35% faster (an MJX scan of 4 worlds: 59 s -> 38 s) and runs them ~3x
# slower, which a few steps barely feel (the whole suite on 2 cores: 1483 s -> 1009 s). Set before jax is imported; CLI subprocesses inherit it.
# An XLA_FLAGS that already names the level wins.
_OPT = "xla_backend_optimization_level"
if _OPT not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_OPT}=0".strip()

import jaxact  # noqa: E402,F401  (XLA_FLAGS and $JAXACT_COMPILATION_CACHE before jax is imported)
import pytest


def digest(root) -> dict[str, str]:
    """Every file under root (hidden ones included) -> sha256; a file: {name: sha256}. Equal
    digests before and after mean "unchanged"."""
    root = Path(root)
    if root.is_file():
        return {root.name: hashlib.sha256(root.read_bytes()).hexdigest()}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def refused_by(capsys, main, argv, match: str) -> str:
    """main(argv) exits 2 with one stderr line matching `match` and no traceback."""
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's usage errors exit from inside the parser
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2, (argv, rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(match, lines[0]), lines[0]
    return lines[0]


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


TINY_TRAIN = dict(steps=2, batch_size=4, hidden=32, ff=64, heads=2, enc_layers=1, dec_layers=1,
                  cvae_layers=1, chunk=8, progress=False, ckpt_every=2, log_every=1)


@pytest.fixture(scope="session")
def tiny_checkpoint(train_dataset, tmp_path_factory):
    """tiny_checkpoint(encoding="eps", **overrides) -> run dir of a 2-step quickstart-style
    training run on the shared synthetic dataset (real training, real Orbax); one per
    configuration, shared by every test of the session (they share one compiled step)."""
    from jaxact import train
    from jaxact.config import preset

    runs = {}

    def make(encoding: str = "eps", **overrides):
        key = (encoding, tuple(sorted(overrides.items())))
        if key not in runs:
            out = tmp_path_factory.mktemp(f"tiny_{encoding}") / "run"
            cfg = preset("quickstart", dataset=str(train_dataset), out=str(out),
                         encoding=encoding, **{**TINY_TRAIN, **overrides})
            result = train.run(cfg, log=lambda *a, **k: None)
            assert result.status == "done", result
            runs[key] = out
        return runs[key]

    return make
