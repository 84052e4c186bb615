"""Orbax checkpoints of a training run, with the metadata needed to rebuild the policy.

Layout: <run>/checkpoints/<step>/{state, meta}. `state` is the train state pytree
{step, params, opt_state} (Orbax StandardSave); `meta` is a JSON item: the TrainConfig, the ACT
config, the pipeline's meta() (spec, encoding, chunk, normalization statistics, dataset), the
model's image size and a checksum of the state.

A weights file (`save_weights`, `python -m jaxact.checkpoint weights RUN --out FILE.npz`) is a
run's network weights alone, optionally rounded to bfloat16, with the step's metadata: one file
that a machine of limited transfer can bring home and `jaxact.train --init-from FILE.npz`
continues from (a fresh optimizer; the sim preset's 24.0M weights are 48 MB in bfloat16, ~38 MB
zlib-compressed, against the Orbax step's ~290 MB with the AdamW moments). Not an inference export (`jaxact.export`): it keeps
the CVAE encoder and the exact param tree.

Robustness:
- Orbax writes a step to a temporary directory and renames it when complete, so a run killed at
  any moment (SIGKILL mid-save included) leaves only complete steps visible.
- A step that fails to restore, or whose restored state does not match the checksum written with
  it (truncated or bit-rotten files), is reported, moved to <run>/corrupt_checkpoints/, and the
  previous step is used.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxact import encodings
from jaxact._files import ZIP_MAGIC, atomic_write, first_bytes
from jaxact.numpy_policy import bfloat16_bits_to_float32


# The checkpoint metadata's schema. 1 (unversioned): the first format. 2: the data meta carries
# the safety envelope and the robot's joint limits, and precision names are about to mean what
# they say (fp32 = FP32 matmuls, tf32, bf16). 3: the `statefree` encoding hides the F/T too (the
# policy sees its cameras only); in schema 2 it fed the F/T. Only that encoding's meaning
# changed, so a schema-2 checkpoint of any other encoding reads as before (`check_schema`).
CHECKPOINT_SCHEMA = 3
READABLE_SCHEMAS = (2, 3)


def check_schema(meta, where: str = "checkpoint") -> None:
    """Refuse (ValueError, naming `where`) checkpoint metadata this jaxact cannot act on as it
    was trained: an unversioned or newer schema, or an encoding whose meaning changed since."""
    version = meta.get("schema_version", 1)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ValueError(f"{where}: checkpoint metadata schema_version {version!r} is not an "
                         "integer")
    if version > CHECKPOINT_SCHEMA:
        raise ValueError(f"{where}: checkpoint metadata schema {version}, this jaxact reads "
                         f"schemas {list(READABLE_SCHEMAS)} (newer than this jaxact: upgrade "
                         "jaxact)")
    if version not in READABLE_SCHEMAS:
        raise ValueError(f"{where}: checkpoint metadata schema {version}, this jaxact reads "
                         f"schemas {list(READABLE_SCHEMAS)}" + (
                             " (it was written before the schema was versioned: it has no "
                             "safety envelope; retrain it)" if version == 1 else ""))
    data = meta.get("data")
    encoding = data.get("encoding") if isinstance(data, dict) else None
    if isinstance(encoding, str):
        encodings.check_meaning(encoding, version, where)


def _host_array(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        # Replicated across hosts: every process holds the full value in its first shard.
        x = x.addressable_data(0)
    return np.asarray(x)


def _path_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def state_checksum(state) -> str:
    """sha256 over every leaf's bytes, dtype and shape, keyed by its path.

    Paths are canonicalised (dict key / attribute / index -> its name) and sorted, so a state
    restored without a target (dicts and lists instead of optax's namedtuples) hashes the same
    as the one that was saved.
    """
    leaves = {
        "/".join(_path_name(e) for e in path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]
    }
    h = hashlib.sha256()
    for name in sorted(leaves):
        a = np.ascontiguousarray(_host_array(leaves[name]))
        h.update(name.encode())
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class CorruptCheckpoint(ValueError):
    pass


def _first_line(err: Exception) -> str:
    text = str(err)
    return text.splitlines()[0][:300] if text else ""


class Checkpointer:
    """The run's Orbax checkpoints. `background` True: `save` returns once the state is copied
    off the device and the write goes on in a thread (the training loop's choice: a
    sim-preset state is ~290 MB, seconds to write), so the state may be donated to the next
    step at once; `wait`/`close` (and the next `save`) wait for it. A step appears under
    `checkpoints/` only when its write has finished, either way (Orbax commits by renaming)."""

    def __init__(self, run_dir: str | Path, keep: int = 3, background: bool = False):
        self.run_dir = Path(run_dir).absolute()
        self.directory = self.run_dir / "checkpoints"
        self.keep = keep
        self.background = bool(background)
        self._mgr = self._manager()

    def _manager(self) -> ocp.CheckpointManager:
        options = ocp.CheckpointManagerOptions(
            max_to_keep=self.keep, create=True, enable_async_checkpointing=self.background
        )
        return ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    def steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, state, meta: dict[str, Any]) -> Path:
        meta = {**meta, "step": int(step), "state_checksum": state_checksum(state),
                "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self._mgr.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                    meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        if not self.background:
            self._mgr.wait_until_finished()
        return self.step_dir(step)

    def wait(self) -> None:
        """Until the last `save` is on disk (at once when nothing is being written)."""
        self._mgr.wait_until_finished()

    def read_meta(self, step: int) -> dict[str, Any]:
        out = self._mgr.restore(int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out["meta"])

    def latest_readable_meta(self) -> dict[str, Any] | None:
        """The meta of the newest step whose meta item reads (a corrupt step is skipped here and
        reported by restore_latest)."""
        for step in reversed(self.steps()):
            try:
                return self.read_meta(step)
            except Exception:  # noqa: BLE001
                continue
        return None

    def _restore_step(self, step: int, target):
        restore = ocp.args.StandardRestore(target) if target is not None else ocp.args.StandardRestore()
        out = self._mgr.restore(int(step), args=ocp.args.Composite(
            state=restore, meta=ocp.args.JsonRestore()))
        state, meta = out["state"], dict(out["meta"])
        want = meta.get("state_checksum")
        got = state_checksum(state)
        if want != got:
            raise CorruptCheckpoint(f"state checksum {got[:12]}... does not match the saved "
                                    f"{str(want)[:12]}...")
        return state, meta

    def restore_latest(self, target=None, log=print, quarantine: bool = True):
        """(step, state, meta) of the newest step that restores intact, or None if none does.

        `target` (a state pytree or its jax.ShapeDtypeStruct tree, with shardings) fixes the
        structure and placement; without it the arrays come back as saved. With `quarantine`,
        unusable steps are moved aside (training, which will write new steps); without it they
        are only reported (read-only loading).
        """
        for step in reversed(self.steps()):
            try:
                state, meta = self._restore_step(step, target)
                return step, state, meta
            except Exception as e:  # noqa: BLE001 — any failure to read means "not usable"
                if quarantine:
                    self._quarantine(step, e, log)
                else:
                    log(f"checkpoint {self.step_dir(step)} is truncated or corrupt "
                        f"({type(e).__name__}: {_first_line(e)}); trying the previous one")
        return None

    def _quarantine(self, step: int, err: Exception, log) -> None:
        src = self.step_dir(step)
        dest = self.run_dir / "corrupt_checkpoints" / f"{step}-{int(time.time())}"
        log(f"checkpoint {src} is truncated or corrupt ({type(err).__name__}: "
            f"{_first_line(err)}); moved to {dest}, using the previous checkpoint")
        if jax.process_index() == 0 and src.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(src), str(dest))
        self._mgr.close()  # the failed restore's manager (and what it still holds) goes now
        self._mgr = self._manager()  # forget the step

    def close(self) -> None:
        self._mgr.close()  # Orbax's close waits for a background write first


def load(run_or_checkpoints_dir: str | Path, step: int | None = None):
    """Load a trained policy for inference: (params, meta) of `step` (default: newest intact).

    Accepts the run directory or its checkpoints/ subdirectory. Read-only: a step that does not
    restore intact is reported (on stderr, when an older one is used) and left where it is; a
    ValueError names the directory and what was wrong when no step can be used.
    """
    p = Path(run_or_checkpoints_dir).absolute()
    run = p.parent if p.name == "checkpoints" else p
    ck = Checkpointer(run)
    try:
        if step is None:
            failures = []
            for candidate in reversed(ck.steps()):
                try:
                    state, meta = ck._restore_step(candidate, None)
                    break
                except Exception as e:  # noqa: BLE001 — any failure to read means "not usable"
                    failures.append(f"step {candidate} is truncated or corrupt "
                                    f"({type(e).__name__}: {_first_line(e)})")
            else:
                raise ValueError(f"{ck.directory}: no intact checkpoint ("
                                 + ("; ".join(failures) or "it holds no steps") + ")")
            for failure in failures:
                print(f"{ck.directory}: {failure}; using step {candidate}", file=sys.stderr)
        else:
            if step not in ck.steps():
                raise ValueError(f"{ck.directory}: no step {step} (have {ck.steps()})")
            try:
                state, meta = ck._restore_step(step, None)
            except Exception as e:  # noqa: BLE001
                raise ValueError(f"{ck.step_dir(step)}: truncated or corrupt checkpoint "
                                 f"({type(e).__name__}: {_first_line(e)})") from None
    finally:
        ck.close()
    return state["params"], meta


# ------------------------------------------------------------------------------ weights file

WEIGHTS_FORMAT = "jaxact-weights"
WEIGHTS_FORMAT_VERSION = 1
WEIGHTS_DTYPES = ("float32", "bfloat16")
_WEIGHTS_META_KEY = "__meta__"
_PARAM_PREFIX = "params/"


def flatten_params(params) -> dict[str, np.ndarray]:
    """A Flax param tree -> {"backbone/conv0/kernel": float32 array, ...} (the weights file's
    and the export's keys)."""
    out: dict[str, np.ndarray] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        names = [_path_name(e) for e in path]
        if any("/" in n for n in names):  # "/" separates the levels in the keys
            raise ValueError(f"param path {names} cannot be stored under '/'-joined keys")
        key = "/".join(names)
        arr = _host_array(leaf)
        if not np.issubdtype(arr.dtype, np.floating):
            raise TypeError(f"param {key!r} has dtype {arr.dtype}; expected a float array")
        out[key] = arr.astype(np.float32)
    return out


def bfloat16_bits(x) -> np.ndarray:
    """float32 -> the uint16 bit patterns of its nearest bfloat16 (round to nearest even);
    `numpy_policy.bfloat16_bits_to_float32` is the inverse."""
    import jax.numpy as jnp  # noqa: PLC0415

    return np.ascontiguousarray(np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16))
                                ).view(np.uint16)


def save_weights(run_dir: str | Path, out: str | Path, step: int | None = None,
                 dtype: str = "bfloat16") -> dict[str, Any]:
    """Write the network weights of a run's step (default: the newest intact) to `out` (a
    compressed .npz, atomically): every float param as float32 or as bfloat16 bit patterns (uint16), and
    the step's metadata with a "weights_file" record (source step and checksum, dtype). Returns
    that record plus "bytes"."""
    if dtype not in WEIGHTS_DTYPES:
        raise ValueError(f"weights dtype {dtype!r}: expected one of {list(WEIGHTS_DTYPES)}")
    run = Path(run_dir).absolute()
    if not (run / "checkpoints").is_dir() and not (run.name == "checkpoints" and run.is_dir()):
        raise ValueError(f"{run_dir}: not a jaxact run (no checkpoints/ in it)")
    params, meta = load(run_dir, step)
    try:
        flat = flatten_params(params)
    except TypeError as e:
        raise ValueError(f"{run_dir}: {e}") from None
    arrays = {_PARAM_PREFIX + name: bfloat16_bits(a) if dtype == "bfloat16" else a
              for name, a in flat.items()}
    record = {"format": WEIGHTS_FORMAT, "version": WEIGHTS_FORMAT_VERSION, "dtype": dtype,
              "source": str(run), "step": int(meta["step"]),
              "source_state_checksum": meta.get("state_checksum"),
              "params": len(arrays), "values": int(sum(a.size for a in arrays.values()))}
    meta = {**meta, "weights_file": record}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # zlib (savez_compressed): bfloat16 weights shrink to ~0.79 (their exponents repeat)
    atomic_write(out, lambda f: np.savez_compressed(
        f, **arrays, **{_WEIGHTS_META_KEY: np.array(json.dumps(meta, sort_keys=True))}))
    return {**record, "bytes": out.stat().st_size}


def is_weights_file(path: str | Path) -> bool:
    """Whether `path` is a file (a `save_weights` file, or something else to be refused by
    `load_weights`) rather than a run directory."""
    return Path(path).is_file()


def read_weights_meta(path: str | Path) -> dict[str, Any] | None:
    """The metadata of a `save_weights` file without its params (None where unreadable:
    `load_weights` says why)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            return json.loads(str(z[_WEIGHTS_META_KEY])) if _WEIGHTS_META_KEY in z.files else None
    except Exception:  # noqa: BLE001 — unreadable: load_weights reports it
        return None


def load_weights(path: str | Path):
    """(params as a nested dict of float32 arrays, meta) of a `save_weights` file; a ValueError
    naming the file and what was wrong when it is not one."""
    path = Path(path)
    magic = first_bytes(path, "a weights file")
    if magic != ZIP_MAGIC:  # np.load would call any other file pickled data
        raise ValueError(f"{path}: not a jaxact weights file (not an npz archive: it begins "
                         f"{magic!r}, a zip's {ZIP_MAGIC!r} expected)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 — any failure to read means "not a weights file"
        raise ValueError(f"{path}: not a readable weights file ({type(e).__name__}: "
                         f"{_first_line(e)})") from None
    if _WEIGHTS_META_KEY not in data:
        raise ValueError(f"{path}: not a jaxact weights file (no {_WEIGHTS_META_KEY} entry)")
    meta = json.loads(str(data.pop(_WEIGHTS_META_KEY)))
    rec = meta.get("weights_file", {})
    if rec.get("format") != WEIGHTS_FORMAT or rec.get("version") != WEIGHTS_FORMAT_VERSION:
        raise ValueError(f"{path}: weights file format {rec.get('format')!r} version "
                         f"{rec.get('version')!r}, expected {WEIGHTS_FORMAT!r} version "
                         f"{WEIGHTS_FORMAT_VERSION}")
    check_schema(meta, str(path))
    want = np.uint16 if rec.get("dtype") == "bfloat16" else np.float32
    params: dict[str, Any] = {}
    for key, a in data.items():
        if not key.startswith(_PARAM_PREFIX) or a.dtype != want:
            raise ValueError(f"{path}: entry {key!r} ({a.dtype}) is not a {rec.get('dtype')} "
                             "param of this weights file")
        if want == np.uint16:
            a = bfloat16_bits_to_float32(a)
        node = params
        *parents, leaf = key[len(_PARAM_PREFIX):].split("/")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = a
    if len(data) != rec.get("params"):
        raise ValueError(f"{path}: {len(data)} params, its record says {rec.get('params')}")
    return params, meta


# ---------------------------------------------------------------------------------------- CLI

class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main(argv=None) -> int:
    p = _Parser(prog="python -m jaxact.checkpoint",
                description="Checkpoint tools. weights: one step's network weights as one .npz "
                            "(for --init-from on another machine).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    w = sub.add_parser("weights", help="write a step's weights (no optimizer state) to an .npz")
    w.add_argument("run", help="run directory (or its checkpoints/)")
    w.add_argument("--out", required=True, help="output .npz")
    w.add_argument("--step", type=int, default=None, help="default: the newest intact step")
    w.add_argument("--dtype", choices=WEIGHTS_DTYPES, default="bfloat16")
    a = p.parse_args(argv)
    try:
        rec = save_weights(a.run, a.out, a.step, a.dtype)
    except ValueError as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    print(f"{a.out}: step {rec['step']} of {rec['source']}, {rec['values']:,} weights in "
          f"{rec['dtype']} ({rec['bytes'] / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
