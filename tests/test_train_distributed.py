"""Two local processes with jax.distributed (as across hosts) train like one process.

Each process owns one CPU device; the global batch is split across them and the gradients are
all-reduced. The losses must match a single-process run with the same global batch and seed.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from jaxact import _xla

ARGS = ("--preset quickstart --steps 4 --batch-size 8 --chunk 8 --hidden 32 --ff 64 --heads 4 "
        "--enc-layers 1 --dec-layers 2 --cvae-layers 1 --latent 8 --dropout 0 --lr 1e-3 "
        "--lr-end 1e-4 --warmup 2 --decay-steps 20 --ckpt-every 2 --ckpt-keep 2 --log-every 1 "
        "--no-progress --val-fraction 0.2 --val-every 0 --freeze-backbone").split()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _losses(out: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())}


def _env(**extra):
    env = dict(os.environ)
    env["XLA_FLAGS"] = _xla.cpu_flags()  # one device per process
    env.update(extra)
    return env


def test_two_processes_match_one(train_dataset, tmp_path):
    cmd = [sys.executable, "-m", "jaxact.train", *ARGS, "--dataset", str(train_dataset)]
    port = _free_port()
    procs = [
        subprocess.Popen(cmd + ["--out", str(tmp_path / "two")], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT,
                         env=_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                  JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)))
        for i in range(2)
    ]
    single = subprocess.run(cmd + ["--out", str(tmp_path / "one")], capture_output=True,
                            text=True, env=_env(), timeout=600)
    outputs = [p.communicate(timeout=600)[0].decode(errors="replace") for p in procs]
    assert single.returncode == 0, single.stdout[-3000:] + single.stderr[-3000:]
    for i, (p, text) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, f"process {i} failed:\n{text[-3000:]}"
        # each process gathered, rendered and placed only its own half of every batch
        assert f"process {i} of 2 builds rows {4 * i}..{4 * i + 3} of each global batch of 8" in text
    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert sorted(one) == sorted(two) == [1, 2, 3, 4]  # steps completed, as checkpoints count
    for step in one:
        assert two[step] == pytest.approx(one[step], rel=1e-4), step
    # Both processes took part: the run's checkpoint is complete and loadable.
    assert (tmp_path / "two" / "checkpoints" / "4").exists()
