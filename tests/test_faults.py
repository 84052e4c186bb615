"""Faults: a writer killed at any moment, two writers at once, a full disk.

Each case runs the real writer in a subprocess (SIGKILL cannot be caught, so the process must
really die) and then checks, from the outside, that the dataset or run directory is at its
previous version and valid, and that the next writer completes the job without manual clean-up.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact.datasets import format as F
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST

from conftest import digest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]




def child(code: str, *args, **kw) -> subprocess.Popen:
    """A Python subprocess running `code` (dedented) with the repository on its path."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            **kw)


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def episodes_for(k: int, n: int = 3, image_shape=(16, 16)) -> list[dict]:
    """The episodes of append number k (tagged, so every landed append can be found)."""
    eps = make_episodes(n, length=(20, 40), image_shape=image_shape, seed=100 + k)
    for j, e in enumerate(eps):
        e["meta"] = {"append": k, "j": j}
    return eps


def assert_episodes_are(ds, tags: list[tuple[int, int]]):
    """The dataset holds exactly these (append, j) episodes, each bit-equal to its source."""
    got = [(ds.episode_meta(i)["append"], ds.episode_meta(i)["j"]) for i in range(ds.num_episodes)]
    assert got == tags
    for i, (k, j) in enumerate(tags):
        want = episodes_for(k)[j]
        np.testing.assert_array_equal(ds.episode(i)["state"], want["state"])
        np.testing.assert_array_equal(ds.episode(i)["images"]["wrist"], want["images"]["wrist"])


APPEND_LOOP = """
    import sys
    sys.path.insert(0, sys.argv[2])
    import jaxact.datasets as jd
    from test_faults import episodes_for
    k = int(sys.argv[3])
    while True:
        print("start", k, flush=True)
        jd.append_episodes(sys.argv[1], episodes_for(k))
        print("done", k, flush=True)
        k += 1
"""


# ============================================================================ SIGKILL: append


@pytest.mark.parametrize("delay_ms", [0, 7, 15, 30, 60])
def test_sigkill_during_append_leaves_a_valid_version_and_the_next_append_lands(tmp_path, delay_ms):
    """A writer appending in a loop is killed `delay_ms` after an append started: whatever the
    moment (part half-written, renamed, meta.json written, CURRENT replaced), the dataset opens
    at a complete version holding exactly the appends that finished (or the one that had just
    reached CURRENT), validates, and the next append lands without manual clean-up."""
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0), GHOST)
    p = child(APPEND_LOOP, path, ROOT / "tests", 1)
    started = 0
    try:
        for line in p.stdout:
            if line.startswith("start"):
                started = int(line.split()[1])
                if started == 3:  # two appends done; kill inside the third
                    time.sleep(delay_ms / 1000)
                    break
    finally:
        p.kill()
        p.wait()
    assert p.returncode == -signal.SIGKILL, p.stderr.read()
    ds = jd.validate_dataset(path)
    landed = ds.version - 1  # appends 1..landed are live (3 if the kill came after CURRENT)
    assert landed >= 2, landed
    tags = [(k, j) for k in range(landed + 1) for j in range(3)]
    assert_episodes_are(ds, tags)
    # The next writer removes what the dead one left and appends.
    ds = jd.append_episodes(path, episodes_for(landed + 1))
    assert ds.version == landed + 2
    assert_episodes_are(jd.validate_dataset(path), tags + [(landed + 1, j) for j in range(3)])
    hidden = [str(q.relative_to(path)) for q in path.rglob(".*") if q.name != F.LOCK_FILE]
    assert hidden == []
    assert sorted(q.name for q in (path / "parts").iterdir()) == [
        f"p{i:06d}" for i in range(1, landed + 3)]


def test_next_writer_removes_a_killed_appends_leftovers(tmp_path):
    """The exact leftovers of each crash point, made by hand: a half-written hidden part, a
    complete part no version lists, a meta.json of a version CURRENT never named, a hidden
    CURRENT replacement. Readers ignore them; the next append removes them and lands."""
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0), GHOST)
    before = digest(path)
    (path / "parts/.p000002.tmp-99999-0badc0de").mkdir()
    (path / "parts/.p000002.tmp-99999-0badc0de/state.npy").write_bytes(b"\x93NUMPY half")
    (path / "parts/p000002").mkdir()
    (path / "parts/p000002/state.npy").write_bytes(b"orphan")
    (path / "v000002").mkdir()
    (path / "v000002/meta.json").write_text('{"not": "live"}')
    (path / ".CURRENT.tmp-99999-0badc0de").write_text("v000002\n")
    assert jd.validate_dataset(path).version == 1
    ds = jd.append_episodes(path, episodes_for(1))
    assert ds.version == 2 and ds.num_episodes == 6
    assert_episodes_are(jd.validate_dataset(path), [(k, j) for k in (0, 1) for j in range(3)])
    after = digest(path)
    for name, sha in before.items():  # version 1 is untouched (CURRENT moved on)
        assert name == "CURRENT" or after[name] == sha, name
    assert jd.open_dataset(path, version=1).num_episodes == 3


# ========================================================================= concurrent appends

CONCURRENT = """
    import sys, time
    sys.path.insert(0, sys.argv[2])
    import jaxact.datasets as jd
    from test_faults import episodes_for
    k, start_at = int(sys.argv[3]), float(sys.argv[4])
    time.sleep(max(0.0, start_at - time.time()))
    ds = jd.append_episodes(sys.argv[1], episodes_for(k))
    print("landed", k, ds.version, flush=True)
"""


def test_two_concurrent_appends_both_land(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0), GHOST)
    start_at = time.time() + 2.0  # both past their imports, then append at the same moment
    procs = [child(CONCURRENT, path, ROOT / "tests", k, start_at) for k in (1, 2)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    versions = sorted(int(out.split()[2]) for out, _ in outs)
    assert versions == [2, 3]  # one after the other, under the lock
    ds = jd.validate_dataset(path)
    assert ds.version == 3 and ds.num_episodes == 9
    order = [ds.episode_meta(i)["append"] for i in range(3, 9, 3)]
    assert sorted(order) == [1, 2]
    assert_episodes_are(ds, [(0, j) for j in range(3)] + [(k, j) for k in order for j in range(3)])


def test_an_append_that_cannot_get_the_lock_is_refused_clearly(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0), GHOST)
    holder = child("""
        import sys, time
        sys.path.insert(0, sys.argv[2])
        from pathlib import Path
        from jaxact.datasets import format as F
        with F._lock(Path(sys.argv[1])):
            print("holding", flush=True)
            time.sleep(60)
    """, path, ROOT)
    try:
        assert holder.stdout.readline().strip() == "holding"
        before = digest(path)
        with pytest.raises(ValueError, match=r"d/\.lock: another writer is changing this "
                                             r"dataset; waited 0\.5 s for it"):
            jd.append_episodes(path, episodes_for(1), lock_timeout=0.5)
        assert digest(path) == before
    finally:
        holder.kill()
        holder.wait()
    # Its holder died (SIGKILL): the kernel released the lock, nobody has to remove a file.
    assert jd.append_episodes(path, episodes_for(1), lock_timeout=5).version == 2


# ============================================================================ SIGKILL: write


WRITE = """
    import sys
    sys.path.insert(0, sys.argv[2])
    import jaxact.datasets as jd
    from jaxact.spec import GHOST
    from test_faults import episodes_for
    eps = [e for k in range(1, 5) for e in episodes_for(k)]
    print("start", flush=True)
    jd.write_dataset(sys.argv[1], eps, GHOST, overwrite=True)
    print("done", flush=True)
"""


@pytest.mark.parametrize("delay_ms", [5, 40, 120])
def test_sigkill_during_an_overwrite_leaves_the_old_or_the_new_dataset(tmp_path, delay_ms):
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0), GHOST)
    p = child(WRITE, path, ROOT / "tests")
    try:
        assert p.stdout.readline().strip() == "start"
        time.sleep(delay_ms / 1000)
    finally:
        p.kill()
        p.wait()
    ds = jd.validate_dataset(path)  # never missing, never half-written
    assert ds.num_episodes in (3, 12)
    # The next writer clears the dead one's hidden temporary and writes.
    ds = jd.write_dataset(path, episodes_for(5), GHOST, overwrite=True)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["d"]
    assert_episodes_are(jd.validate_dataset(path), [(5, j) for j in range(3)])


# ====================================================================== SIGKILL: sims.collect


# test_collect.py holds the SIGKILL of `python -m sims.collect` (its rerun reuses that file's
# compiled expert rollout).


# ================================================================================= full disk

FULL_APPEND = """
    import resource, signal, sys
    sys.path.insert(0, sys.argv[2])
    import jaxact.datasets as jd
    from test_faults import episodes_for
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # write() then fails with EFBIG
    limit = int(sys.argv[3])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    try:
        jd.append_episodes(sys.argv[1], episodes_for(1, image_shape=(48, 48)))
    except OSError as e:
        print(f"OSError: {e}", flush=True)
        sys.exit(3)
"""


def test_file_size_limit_during_append_keeps_the_previous_version(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, episodes_for(0, image_shape=(48, 48)), GHOST)
    before = digest(path)
    p = child(FULL_APPEND, path, ROOT / "tests", 64 * 1024)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 3, err
    assert out.startswith("OSError: [Errno 27] append_episodes: writing ") and out.rstrip().endswith(
        "; the dataset stays at version 1"), out
    assert "File too large" in out and ".npy" in out  # the reason and the file
    assert digest(path) == before and sorted(q.name for q in tmp_path.iterdir()) == ["d"]
    assert jd.validate_dataset(path).version == 1
    assert jd.append_episodes(path, episodes_for(1, image_shape=(48, 48))).version == 2


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str):
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()[:80]}); the RLIMIT_FSIZE "
                    f"tests cover the same paths")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def test_full_disk_during_append_and_write_keeps_the_previous_state(tmp_path, capsys):
    """A real ENOSPC (a 1 MiB tmpfs): an append and an overwrite each fail with one clear
    error and leave the dataset as it was. (With memory-mapped writes a full tmpfs kills the
    writer with SIGBUS instead.)"""
    with small_tmpfs(tmp_path / "disk", "2m") as disk:
        path = disk / "d"
        jd.write_dataset(path, episodes_for(0, image_shape=(32, 32)), GHOST)
        before = digest(path)
        big = episodes_for(1, n=12, image_shape=(32, 32))  # ~3 MB of images
        with pytest.raises(OSError, match=r"append_episodes: writing .*/d failed: No space left "
                                          r"on device \(.*\.npy\); the dataset stays at version 1"):
            jd.append_episodes(path, big)
        assert digest(path) == before
        with pytest.raises(OSError, match=r"write_dataset: writing .*/d failed: No space left on "
                                          r"device .*nothing was written \(the existing dataset "
                                          r"is unchanged\)"):
            jd.write_dataset(path, big, GHOST, overwrite=True)
        assert digest(path) == before and sorted(q.name for q in disk.iterdir()) == ["d"]
        assert jd.validate_dataset(path).version == 1
        # The command line says it in one line (exit 1: the machine, not the input).
        from jaxact.datasets.__main__ import main as cli

        jd.write_dataset(tmp_path / "src", episodes_for(3, n=12, image_shape=(64, 64)), GHOST)
        capsys.readouterr()
        assert cli(["export-lerobot", str(tmp_path / "src"), str(disk / "lr")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "export-lerobot: writing" in err[0] and "No space left" in err[0]
        assert sorted(q.name for q in disk.iterdir()) == ["d"]
        small = episodes_for(2, n=1, image_shape=(32, 32))
        assert jd.append_episodes(path, small).version == 2  # what fits still lands


# ======================================================================= checkpoint full disk

CKPT = """
    import json, resource, signal, sys
    import jaxact  # noqa: F401
    import jax.numpy as jnp
    import numpy as np
    from jaxact.checkpoint import Checkpointer
    run, mode = sys.argv[1], sys.argv[2]
    state = {"step": jnp.int32(0), "params": {"w": jnp.asarray(
        np.random.default_rng(int(sys.argv[3])).standard_normal((256, 256)), jnp.float32)}}
    ck = Checkpointer(run, background=sys.argv[4] == "background")
    if mode == "limited":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (32 * 1024, 32 * 1024))
    try:
        ck.save(int(sys.argv[3]), state, {"note": "x"})
        ck.close()  # a background write's failure surfaces here
    except Exception as e:
        print(json.dumps({"error": type(e).__name__, "message": str(e)[:2000]}), flush=True)
        sys.exit(3)
    print(json.dumps({"saved": int(sys.argv[3])}), flush=True)
"""


@pytest.mark.parametrize("writer", ["foreground", "background"])
def test_full_disk_during_checkpoint_save_keeps_the_previous_step(tmp_path, writer):
    """Step 1 saved; step 2's save hits a 32 KiB file-size limit (its 256 KiB array cannot be
    written): the save (or, written in the background as training does, the wait for it)
    raises, and step 1 still restores with a matching checksum."""
    run = tmp_path / "run"
    p = child(CKPT, run, "free", 1, writer)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    p = child(CKPT, run, "limited", 2, writer)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 3, (out, err)
    failure = json.loads(out.strip().splitlines()[-1])
    # Orbax's own error names the file it could not write and why.
    assert "File too large" in failure["message"] and "checkpoints/2" in failure["message"], failure
    import numpy as np

    from jaxact.checkpoint import Checkpointer

    ck = Checkpointer(run)
    try:
        assert ck.steps() == [1]
        step, state, meta = ck.restore_latest(quarantine=False)
        assert step == 1 and meta["note"] == "x"
        want = np.random.default_rng(1).standard_normal((256, 256)).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(state["params"]["w"]), want)
    finally:
        ck.close()
    # The next save of step 2 (a resumed run) replaces the unfinished temporary and lands.
    p = child(CKPT, run, "free", 2, writer)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    ck = Checkpointer(run)
    try:
        assert ck.steps() == [1, 2] and ck.restore_latest(quarantine=False)[0] == 2
    finally:
        ck.close()
    assert sorted(q.name for q in (run / "checkpoints").iterdir()) == ["1", "2"]



def test_a_background_save_keeps_the_state_it_was_given_when_the_next_step_donates_it(tmp_path):
    """The training loop donates the state to the next step right after a background save
    returns: what lands on disk is still the state that was saved."""
    import jax
    import jax.numpy as jnp

    from jaxact.checkpoint import Checkpointer, state_checksum

    w0 = np.random.default_rng(5).standard_normal((512, 512)).astype(np.float32)
    state = {"step": jnp.int32(3), "params": {"w": jnp.asarray(w0)}}
    want = state_checksum(state)
    ck = Checkpointer(tmp_path / "run", background=True)
    ck.save(3, state, {"note": "x"})
    bump = jax.jit(lambda s: jax.tree_util.tree_map(lambda x: x + 1, s), donate_argnums=0)
    for _ in range(3):
        state = bump(state)
    jax.block_until_ready(state)
    ck.close()
    ck = Checkpointer(tmp_path / "run")
    try:
        step, got, meta = ck.restore_latest(quarantine=False)
    finally:
        ck.close()
    assert step == 3 and meta["state_checksum"] == want
    np.testing.assert_array_equal(np.asarray(got["params"]["w"]), w0)
    one = np.float32(1)
    np.testing.assert_array_equal(np.asarray(state["params"]["w"]), w0 + one + one + one)

def test_atomic_target_keeps_the_suffix_and_leaves_the_old_file_on_failure(tmp_path):
    """Writers that choose the format from the name (matplotlib here) write through
    `atomic_target`: the PNG lands whole and reads back; a writer that raises midway leaves the
    previous file byte-identical and no temporary beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image
    import matplotlib.pyplot as plt

    from jaxact._files import atomic_target, atomic_write_text

    path = tmp_path / "plot.png"
    fig, ax = plt.subplots(figsize=(2, 1), dpi=50)
    ax.plot([0, 1], [1, 0])
    with atomic_target(path) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == path.parent and not path.exists()
        fig.savefig(tmp)
    plt.close(fig)
    assert matplotlib.image.imread(path).shape[:2] == (50, 100)
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="midway"):
        with atomic_target(path) as tmp:
            tmp.write_bytes(b"\x89PNG half")
            raise RuntimeError("killed midway")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    atomic_write_text(tmp_path / "a.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "plot.png"]


def test_atomic_write_json_round_trips_and_leaves_nothing_when_the_object_cannot_be_written(
        tmp_path):
    """The benchmarks' --json writer: what it writes reads back equal; an object JSON cannot hold
    fails before anything lands, so an earlier result stays byte-identical, no temporary left."""
    import json

    from jaxact._files import atomic_write_json

    path = tmp_path / "rows.json"
    doc = {"rows": [{"worlds": 4096, "steps_per_s": 1.5e5}], "device": "H100"}
    atomic_write_json(path, doc)
    assert json.loads(path.read_text()) == doc
    before = path.read_bytes()
    with pytest.raises(TypeError):
        atomic_write_json(path, {"rows": [object()]})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["rows.json"]
