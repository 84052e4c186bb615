"""Training ACT, data parallel over every device of every host (`python -m jaxact.train` is
`jaxact/train/__main__.py`, the CLI entry point, which also makes the quickstart dataset).

    python -m jaxact.train                          # the CPU quickstart on the simulator's data
    python -m jaxact.train --preset paper --dataset DIR --vit-weights dinov2-small.safetensors
    python -m jaxact.train --out runs/x --resume    # continue exactly where runs/x stopped

Determinism: the batch of step k is `pipe.batch(k)`, a pure function of (seed, k), and the step's
rng is fold_in(PRNGKey(seed), k), so a resumed run repeats the uninterrupted one.

Parallelism: one 'data' mesh axis over all devices; params and optimizer state are replicated,
the global batch is split along it (jax.sharding). With JAX_COORDINATOR_ADDRESS /
JAX_NUM_PROCESSES / JAX_PROCESS_ID set (or under SLURM / Open MPI with several tasks),
jax.distributed is initialised and each process feeds its slice of the global batch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxact import encodings, transforms
from jaxact._files import atomic_write
from jaxact.config import TrainConfig
from jaxact.models.act import ACT, ACTConfig, act_loss, init_params


EXIT_NONFINITE = 3
EXIT_SIGTERM = 143

# --------------------------------------------------------------------------- distributed set-up
_DIST_DONE = False


def maybe_initialize_distributed() -> None:
    """jax.distributed.initialize when a multi-process launch is detected (idempotent)."""
    global _DIST_DONE
    if _DIST_DONE:
        return
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if k not in env]
        if missing:
            raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {missing} are not")
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
    elif int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()  # the cluster's own auto-detection
    _DIST_DONE = True


# ----------------------------------------------------------------------------- optimisation
def lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up 0 -> lr over `warmup` steps, then cosine lr -> lr_end over `decay_steps`
    steps, then constant lr_end (the paper: 1000, 150000, 1e-4 -> 1e-5)."""
    cosine = optax.cosine_decay_schedule(cfg.lr, cfg.decay_steps, alpha=cfg.lr_end / cfg.lr)
    if cfg.warmup == 0:
        return cosine
    warm = optax.linear_schedule(0.0, cfg.lr, cfg.warmup)
    return optax.join_schedules([warm, cosine], [cfg.warmup])


def lr_values(schedule: optax.Schedule, steps: int) -> np.ndarray:
    """float32[steps]: `schedule` at steps 0..steps-1, computed in one jitted call (XLA fuses
    its arithmetic, so values may differ from evaluating it step by step by a few float32
    roundings, ~1e-6 relative)."""
    return np.asarray(jax.jit(jax.vmap(schedule))(jnp.arange(max(int(steps), 0))),
                      dtype=np.float32)


def backbone_mask(params) -> dict:
    """Pytree of bools: True for the backbone's parameters."""
    return {k: jax.tree_util.tree_map(lambda _: k == "backbone", v) for k, v in params.items()}


def make_optimizer(grad_clip: float, weight_decay: float, freeze_backbone: bool,
                   params) -> optax.GradientTransformation:
    """AdamW *without* its learning-rate scaling (the step multiplies by -lr, which it takes
    as an argument, so one compiled step serves any schedule): clip_by_global_norm ->
    scale_by_adam -> add_decayed_weights, exactly optax.adamw's chain. A frozen backbone gets
    no update at all (set_to_zero on its partition: no Adam moments, no weight decay)."""
    parts = []
    if grad_clip > 0:
        parts.append(optax.clip_by_global_norm(grad_clip))
    parts += [optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8),
              optax.add_decayed_weights(weight_decay)]
    tx = optax.chain(*parts)
    if freeze_backbone:
        labels = jax.tree_util.tree_map(lambda b: "frozen" if b else "train", backbone_mask(params))
        tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
    return tx


# ------------------------------------------------------------------------------- train step
def resize_images(images, size: int):
    """(B, n_cam, H, W, 3) uint8 -> (B, n_cam, size, size, 3) uint8: the chain's resize
    (`jaxact.transforms.resize_images`), size 0 = unchanged."""
    return transforms.resize_images(images, (size, size) if size > 0 else None, jnp)


MODEL_KEYS = ("images", "state", "ft", "actions", "action_mask")


def make_loss_fn(act_cfg: ACTConfig, kl_weight: float, image_size: int):
    """loss_fn(params, batch, rng) -> (loss, metrics): the training loss (dropout and the CVAE
    latent drawn from rng). `batch` holds "features" instead of "images" when backbone
    features are cached."""
    model = ACT(act_cfg)

    def loss_fn(params, batch, rng):
        d, l = jax.random.split(rng)
        features = batch.get("features")
        if features is None:
            batch = {**batch, "images": resize_images(batch["images"], image_size)}
        pred, mu, logvar = model.apply({"params": params}, batch, train=True, features=features,
                                       rngs={"dropout": d, "latent": l})
        return act_loss(pred, mu, logvar, batch, kl_weight)

    return loss_fn


@functools.lru_cache(maxsize=16)
def make_train_step(act_cfg: ACTConfig, grad_clip: float, weight_decay: float,
                    kl_weight: float, image_size: int):
    """(step_fn, optimizer). step_fn(state, batch, base_rng, lr) -> (state, metrics).

    `batch` holds "features" instead of "images" when backbone features are cached. A
    non-finite loss or gradient leaves the state unchanged (metrics["finite"] False), so the
    last good state is never overwritten. Cached per configuration: runs in one process share
    one compiled step.
    """
    loss_fn = make_loss_fn(act_cfg, kl_weight, image_size)

    def optimizer(params):
        return make_optimizer(grad_clip, weight_decay, act_cfg.freeze_backbone, params)

    def step(state, batch, base_rng, lr):
        tx = optimizer(state["params"])
        rng = jax.random.fold_in(base_rng, state["step"])
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state["params"], batch, rng)
        gnorm = optax.tree.norm(grads) if hasattr(optax, "tree") else optax.global_norm(grads)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        updates = jax.tree_util.tree_map(lambda u: -lr * u, updates)
        params = optax.apply_updates(state["params"], updates)
        finite = jnp.isfinite(metrics["loss"]) & jnp.isfinite(gnorm)
        new = {"step": state["step"] + 1, "params": params, "opt_state": opt_state}
        new = jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, state)
        return new, {**metrics, "grad_norm": gnorm, "finite": finite, "lr": lr}

    return jax.jit(step, donate_argnums=0), optimizer


# ------------------------------------------------------------------------------ data feeding
class Feeder:
    """Puts batches on the mesh: batch axis sharded over 'data'.

    Each process builds only its own rows of the global batch (`rows`, contiguous: the rows
    the global sharding gives to this process's devices), on its own devices
    (`local_sharding`, the pipeline's output sharding); `__call__` then joins the processes'
    shards into one global array without a copy. Host (numpy) arrays of this process's rows
    are placed directly. In one process, the local and global shardings are the same."""

    def __init__(self, mesh: Mesh, global_batch: int):
        self.mesh = mesh
        self.sharding = NamedSharding(mesh, P("data"))
        self.replicated = NamedSharding(mesh, P())
        n_dev, n_proc = mesh.devices.size, jax.process_count()
        if global_batch % n_dev:
            raise ValueError(f"global batch {global_batch} is not divisible by the {n_dev} "
                             "devices (pass --batch-size as a multiple of the device count)")
        self.global_batch = global_batch
        self.multi_process = n_proc > 1
        starts = {d: (idx[0].start or 0)
                  for d, idx in self.sharding.devices_indices_map((global_batch,)).items()
                  if d.process_index == jax.process_index()}
        local = sorted(starts, key=starts.get)
        per_device = global_batch // n_dev
        lo = starts[local[0]]
        if [starts[d] for d in local] != [lo + i * per_device for i in range(len(local))]:
            raise ValueError(f"process {jax.process_index()}'s devices do not hold one "
                             f"contiguous block of the global batch: {starts}")
        self.rows = (lo, lo + per_device * len(local))
        self.local = self.rows[1] - lo
        self.local_sharding = (self.sharding if not self.multi_process else
                               NamedSharding(Mesh(np.asarray(local), ("data",)), P("data")))

    def __call__(self, batch: dict) -> dict:
        if not self.multi_process:
            return jax.device_put(batch, self.sharding)  # a no-op where already so placed
        return {k: self._global(k, v) for k, v in batch.items()}

    def _global(self, key: str, v):
        shape = (self.global_batch, *v.shape[1:])
        if v.shape[0] != self.local:
            raise ValueError(f"batch[{key!r}] has {v.shape[0]} rows; this process feeds rows "
                             f"{self.rows[0]}..{self.rows[1] - 1} ({self.local}) of the global "
                             f"batch of {self.global_batch}")
        if not isinstance(v, jax.Array):
            return jax.make_array_from_process_local_data(self.sharding, np.asarray(v), shape)
        if v.sharding != self.local_sharding:
            v = jax.device_put(v, self.local_sharding)
        return jax.make_array_from_single_device_arrays(
            shape, self.sharding, [s.data for s in v.addressable_shards])


# -------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class RunResult:
    out: Path
    start_step: int
    end_step: int
    status: str  # "done" | "nonfinite" | "sigterm"
    last_checkpoint: int | None
    exit_code: int


# Fields that may change between a run and its --resume; everything else must match.
RESUMABLE_CHANGES = {"steps", "resume", "progress", "log_every", "ckpt_every", "ckpt_keep",
                     "val_every", "out", "dataset", "feedback_rounds"}


# ------------------------------------------------------------------ datasets that grow
def dataset_fingerprint(ds) -> list[dict]:
    """What identifies the data of one dataset version: its parts in order, each by name, size
    and a digest of the per-file sha256 record meta.json keeps (None for parts written before
    checksums existed). An append adds parts after these; a rewrite or compaction replaces
    them."""
    out = []
    for p in ds.meta["parts"]:
        sha = p.get("sha256")
        digest = (hashlib.sha256(json.dumps(sha, sort_keys=True).encode()).hexdigest()
                  if sha else None)
        out.append({"name": p["name"], "num_frames": int(p["num_frames"]),
                    "num_episodes": int(p["num_episodes"]), "sha256": digest})
    return out


def continuation(recorded: dict, ds, what: str) -> tuple[int, str]:
    """How dataset `ds` relates to the one a checkpoint recorded (`meta["data"]["dataset"]`):
    (episodes appended since, a note for the log). ValueError for anything but the same data
    or an append to it (another dataset, a rewritten or compacted one)."""
    was = f"version {recorded.get('version')} of {recorded.get('path')}"
    parts = recorded.get("parts")
    if parts is None:  # written before checkpoints fingerprinted their dataset
        if ds.version == recorded.get("version"):
            return 0, ""
        raise ValueError(
            f"{what}: the checkpoint was trained on {was} and records no part fingerprints (it "
            f"predates the append check), so version {ds.version} of {ds.root} cannot be told "
            f"apart from another dataset")
    now = dataset_fingerprint(ds)
    if now[:len(parts)] != parts:
        if len(now) < len(parts):
            reason = f"it has {len(now)} parts, the checkpoint's data had {len(parts)}"
        else:
            i = next(i for i, (a, b) in enumerate(zip(now, parts)) if a != b)
            reason = (f"its part {now[i]['name']} differs from the checkpoint's part "
                      f"{parts[i]['name']} (another dataset, or one rewritten or compacted since)")
        raise ValueError(
            f"{what}: {ds.root} (version {ds.version}) is not the dataset the checkpoint was "
            f"trained on ({was}): {reason}")
    total = int(recorded["total_episodes"])
    note = ""
    here, there = str(ds.root.absolute()), recorded.get("abs_path", recorded.get("path"))
    if there is not None and here != there:
        note = f" (the checkpoint recorded it at {there}; same parts)"
    return ds.num_episodes - total, note


def _stats_shift(old: dict, new: dict) -> str:
    """The largest change of a mean, in units of the old spread, per statistics key."""
    out = []
    for k in new:
        if k in old:
            d = np.abs(np.asarray(new[k].mean) - np.asarray(old[k].mean))
            out.append(f"{k} {float(np.max(d / np.maximum(old[k].std, old[k].floor))):.3g}")
    return ", ".join(out)


def open_data(cfg: TrainConfig, resume_meta: dict | None, log, init_meta: dict | None = None,
               feed: "Feeder | None" = None):
    """(dataset, train pipeline, validation pipeline or None, the split's record). With `feed`,
    the pipelines build this process's rows of each batch on its devices.

    The split (`jaxact.datasets.split_episodes`, stable under appends): a fresh run splits the
    dataset; --resume keeps the checkpoint's split, and episodes appended since it was written
    join the training side (the statistics are then recomputed over the grown training split);
    --init-from inherits the split of the checkpoint it starts from when the dataset is that
    checkpoint's (or an append to it), and splits afresh otherwise (with that checkpoint's split
    seed, not --seed: a repeat of a round on another training seed keeps the same validation
    episodes). A split made afresh covers
    the first `split_base` episodes (all when 0), the ones after them train: feedback sets it to
    the episodes its rounds did not append, so a round-1 continuation on a re-collected copy of
    the data (the same recipe, other bytes: another GPU) still trains on every new episode.
    """
    import jaxact.datasets as jd
    from jaxact.datasets.pipeline import SPLIT_RULE

    path = Path(cfg.dataset)
    if not path.exists():
        raise ValueError(f"--dataset {path}: no such directory")
    ds = jd.open_dataset(path)
    if cfg.split_base > ds.num_episodes:
        raise ValueError(f"--split-base {cfg.split_base}: {path} (version {ds.version}) has "
                         f"only {ds.num_episodes} episodes")
    base = cfg.split_base or ds.num_episodes
    stats = None
    split = {"rule": SPLIT_RULE, "seed": cfg.seed, "val_fraction": cfg.val_fraction,
             "base_episodes": base}
    origin = None
    if resume_meta is not None:
        rec = resume_meta["data"]["dataset"]
        try:
            appended, note = continuation(rec, ds, "--resume")
        except ValueError as e:
            raise ValueError(f"{e}. Only the same dataset, or appends to it, may continue a "
                             f"run; --init-from starts a new run from its weights on any "
                             f"dataset") from None
        prev_train = np.asarray(rec["episodes"], np.int64)
        split = rec.get("split", split)
        if appended == 0:  # exactly the data the checkpoint saw: its split and its statistics
            train_ids, stats = prev_train, resume_meta["data"]["stats"]
        else:
            train_ids, _ = jd.split_episodes(ds, previous={"num_episodes": rec["total_episodes"],
                                                           "train": prev_train})
            origin = (f"--resume: {path} grew from {rec['total_episodes']} to {ds.num_episodes} "
                      f"episodes (version {rec['version']} -> {ds.version}){note}: the "
                      f"{appended} appended episodes join the training split, the old episodes "
                      f"keep their side")
        if note and appended == 0:
            log(f"--resume: dataset {path}{note}")
    elif init_meta is not None:
        rec = init_meta["data"]["dataset"]
        try:
            appended, note = continuation(rec, ds, "--init-from")
        except ValueError as e:
            # With the starting checkpoint's split seed, whatever --seed this run trains with:
            # another training seed must not move the checkpoint's episodes across the split.
            their_split = rec.get("split") or {}
            seed = int(their_split.get("seed", cfg.seed))
            split = {**split, "seed": seed}
            train_ids, val = jd.split_episodes(ds, cfg.val_fraction, seed=seed, base=base)
            same = np.array_equal(val, their_split.get("val_episodes", []))
            log(f"{e}: its split does not apply; {path} is split afresh"
                + (f" over its first {base} episodes (--split-base; the {ds.num_episodes - base}"
                   f" after them train)" if base < ds.num_episodes else "")
                + (": the checkpoint's validation episodes by id (the same seed, fraction and "
                   "count)" if same else ""))
        else:
            train_ids, _ = jd.split_episodes(ds, previous={"num_episodes": rec["total_episodes"],
                                                           "train": rec["episodes"]})
            split = rec.get("split", split)
            origin = (f"--init-from: {path} is the checkpoint's dataset{note} with {appended} "
                      f"episodes appended (version {rec['version']} -> {ds.version}): its split "
                      f"is kept, the appended episodes train")
    else:
        train_ids, _ = jd.split_episodes(ds, cfg.val_fraction, seed=cfg.seed, base=base)
    all_ids = np.arange(ds.num_episodes)
    val_ids = np.setdiff1d(all_ids, train_ids)
    augment = {"shift": cfg.augment_shift} if cfg.augment_shift else None
    render = _render_fn(ds, path, cfg.render_size)
    if render is not None and cfg.cache_backbone_features:
        raise ValueError(f"{path}: --cache-backbone-features needs stored images; this dataset "
                         "re-renders its frames on device")
    placement = {} if feed is None else {"rows": feed.rows, "sharding": feed.local_sharding}
    # With cached backbone features the batches carry no images: gathering, transferring and
    # augmenting frames that the step then drops would be most of a cached step's data cost.
    pipe = jd.BatchPipeline(ds, episodes=train_ids, encoding=cfg.encoding, chunk=cfg.chunk,
                            batch_size=cfg.batch_size, norm_mode=cfg.norm_mode, augment=augment,
                            seed=cfg.seed, stats=stats, render_fn=render,
                            load_images=not cfg.cache_backbone_features,
                            s0_noise=cfg.s0_noise, **placement)
    if pipe.image_shape is None:
        raise ValueError(f"{path}: the dataset stores no camera images; ACT needs them")
    if origin is not None:
        old = (resume_meta or init_meta)["data"]["stats"]
        shift = _stats_shift(jd.stats_from_meta({"stats": old}), pipe.stats)
        log(f"{origin}; {len(train_ids)} training, {len(val_ids)} validation episodes. "
            f"Normalization statistics recomputed over the training split (largest mean shift "
            f"in old standard deviations: {shift}); the next checkpoint records them")
    val = None
    if val_ids.size and cfg.val_every:
        val = jd.BatchPipeline(ds, episodes=val_ids, encoding=cfg.encoding, chunk=cfg.chunk,
                               batch_size=cfg.batch_size, norm_mode=cfg.norm_mode,
                               seed=cfg.seed + 1, stats=pipe.stats, render_fn=render,
                               **placement)
    record = {"abs_path": str(ds.root.absolute()), "total_episodes": int(ds.num_episodes),
              "parts": dataset_fingerprint(ds),
              "split": {**split, "val_episodes": val_ids.tolist()}}
    return ds, pipe, val, record


def _render_fn(ds, path, render_size: int = 0):
    """For datasets that keep only the simulator state: the renderer their metadata names,
    found through the `jaxact.renderers` entry points (training never imports a simulator),
    drawing at the dataset's recorded size or at `render_size` x `render_size` (--render-size:
    one state dataset serves every image size; the checkpoint records the size drawn, which
    is what the cameras of a rollout then deliver)."""
    renders = not ds.stores_images and bool(ds.sim_keys or ds.sim_episode_keys)
    if render_size and not renders:
        raise ValueError(f"{path}: --render-size {render_size} is for datasets that keep "
                         "simulator state and re-render it; this one stores its camera images "
                         "(resize them with --image-size)")
    if not renders:
        return None
    if ds.image_shape is None and not render_size:
        raise ValueError(f"{path}: stores neither images nor a render size for its sim state")
    from jaxact.datasets.renderers import load_renderer

    shape = (render_size, render_size) if render_size else tuple(ds.image_shape)
    return load_renderer(ds)(shape, ds.spec.cameras)


def model_image_shape(cfg: TrainConfig, pipe) -> tuple[int, int]:
    """The (H, W) the network sees: --image-size, else the pipeline's own image size."""
    return (cfg.image_size, cfg.image_size) if cfg.image_size else tuple(pipe.image_shape)


def init_state(cfg: TrainConfig, act_cfg: ACTConfig, image_shape, log=print, params=None):
    """The step-0 train state: `params` (e.g. --init-from's weights), else a fresh init."""
    if params is not None:
        return _state_of(cfg, act_cfg, params)
    params = init_params(act_cfg, cfg.seed, image_shape)
    # (a frozen vit_s14 without weights was refused by cfg.check_run_inputs())
    if act_cfg.backbone == "vit_s14" and cfg.vit_weights:
        from jaxact.models.backbones import load_dinov2_safetensors

        params = {**params, "backbone": load_dinov2_safetensors(cfg.vit_weights,
                                                                params["backbone"])}
        log(f"loaded DINOv2-small weights from {cfg.vit_weights}")
    return _state_of(cfg, act_cfg, params)


def _state_of(cfg: TrainConfig, act_cfg: ACTConfig, params) -> dict:
    _, optimizer = make_train_step(*step_key(cfg, act_cfg))
    opt_state = optimizer(params).init(params)
    return {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": opt_state}


def step_key(cfg: TrainConfig, act_cfg: ACTConfig) -> tuple:
    return (act_cfg, float(cfg.grad_clip), float(cfg.weight_decay), float(cfg.kl_weight),
            int(cfg.image_size))


def _check_resume_config(saved: dict, cfg: TrainConfig) -> None:
    # A field the checkpoint predates counts as its default (what that run effectively used).
    defaults = TrainConfig().to_dict()
    diff = {k: (saved.get(k, defaults[k]), v) for k, v in cfg.to_dict().items()
            if k not in RESUMABLE_CHANGES and saved.get(k, defaults[k]) != v}
    if diff:
        raise ValueError("--resume with a config that differs from the checkpoint's in "
                         + ", ".join(f"{k}: saved {a!r}, given {b!r}" for k, (a, b) in diff.items()))


class _Writer:
    """metrics.jsonl + TensorBoard scalars, process 0 only."""

    def __init__(self, out: Path, enabled: bool):
        self.enabled = enabled
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(str(out / "tb"))
        self.jsonl = open(out / "metrics.jsonl", "a", buffering=1)

    def write(self, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        for k, v in scalars.items():
            self.tb.add_scalar(f"train/{k}" if not k.startswith("val/") else k, v, step)
        self.jsonl.write(json.dumps({"step": step, **scalars}) + "\n")

    def close(self) -> None:
        if self.enabled:
            self.tb.close()
            self.jsonl.close()


class PhaseTimes:
    """Wall time per named phase of a job, for one closing line that says where a slow run
    lost its time (the compiles inside a phase are logged on their own). A phase is timed
    either as a block (`with times.phase(name):`) or as a lap (`times.lap(name)` ends the
    phase that began at the previous lap, or when the PhaseTimes was made)."""

    def __init__(self, clock=time.perf_counter):
        self._clock, self.seconds = clock, {}
        self._lap_t0 = clock()

    def _add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def lap(self, name: str) -> None:
        now = self._clock()
        self._add(name, now - self._lap_t0)
        self._lap_t0 = now

    @contextlib.contextmanager
    def phase(self, name: str):
        t0 = self._clock()
        try:
            yield
        finally:
            self._add(name, self._clock() - t0)

    def summary(self, digits: int = 0) -> str:
        """"T s (a A s, b B s, ...)": the total, then each phase in the order first timed."""
        parts = ", ".join(f"{name} {s:.{digits}f} s" for name, s in self.seconds.items())
        return f"{sum(self.seconds.values()):.{digits}f} s ({parts})"


def run(cfg: TrainConfig, log=print) -> RunResult:
    # Each phase before the first step is timed: on a device lent by the call, a restart's
    # set-up is device time too, and the log is the only place that shows where it went.
    setup = PhaseTimes()

    maybe_initialize_distributed()
    from jaxact.checkpoint import CHECKPOINT_SCHEMA, Checkpointer

    out = Path(cfg.out).absolute()
    primary = jax.process_index() == 0
    log_every_process, log = log, log if primary else (lambda *a, **k: None)
    # Checks that need no run directory come first, so a refused run leaves nothing behind.
    cfg.check_run_inputs()
    mesh = Mesh(np.asarray(jax.devices()), ("data",))
    feed = Feeder(mesh, cfg.batch_size)
    if feed.multi_process:
        log_every_process(f"jaxact.train: process {jax.process_index()} of {jax.process_count()} "
                          f"builds rows {feed.rows[0]}..{feed.rows[1] - 1} of each global batch "
                          f"of {cfg.batch_size} on its {len(jax.local_devices())} device(s)")
    if not Path(cfg.dataset).exists():
        raise ValueError(f"--dataset {cfg.dataset}: no such directory")
    if cfg.resume and not (out / "checkpoints").is_dir():
        raise ValueError(f"--resume: {out} holds no checkpoints to continue (drop --resume to "
                         "start a new run there)")
    created = not out.exists()
    ckpt = None
    try:
        # Checkpoints are written in the background: the loop goes on once the state is
        # off the device (a SIGTERM or the run's end waits for the write).
        ckpt = Checkpointer(out, keep=cfg.ckpt_keep, background=True)
        restored_meta = None
        if ckpt.steps() and not cfg.resume:
            raise ValueError(f"{ckpt.directory} already holds checkpoints {ckpt.steps()}: pass "
                             "--resume to continue, or another --out")
        if cfg.resume and ckpt.steps():
            restored_meta = ckpt.latest_readable_meta()
            if restored_meta is not None:
                _check_resume_config(restored_meta["config"], cfg)
                # A run whose encoding changed meaning since its checkpoints were written
                # would go on training a network on other inputs than it learned from.
                encodings.check_meaning(cfg.encoding, int(restored_meta.get("schema_version", 1)),
                                        f"--resume: {ckpt.directory}")
        init = None
        if cfg.init_from and restored_meta is None:  # a resumed run continues its own weights
            init = load_init(cfg.init_from)
        setup.lap("checkpoint scan")
        ds, pipe, val_pipe, data_record = open_data(
            cfg, restored_meta, log, init_meta=None if init is None else init["meta"], feed=feed)
        setup.lap("data")
    except ValueError:
        if ckpt is not None:  # (its background writer's threads would outlive the refusal)
            ckpt.close()
        if created and primary:
            shutil.rmtree(out, ignore_errors=True)
        raise
    spec = pipe.spec
    act_cfg = cfg.act_config(len(spec.cameras), spec.state_dim, spec.ft_dim, spec.action_dim)
    image_shape = model_image_shape(cfg, pipe)

    def set_up(make):
        """make(), where a refused model configuration (ValueError) leaves nothing behind."""
        try:
            return make()
        except ValueError:
            ckpt.close()
            if created and primary:
                shutil.rmtree(out, ignore_errors=True)
            raise

    # A checkpoint's state (--resume) or params (--init-from) replace the fresh ones, which are
    # then needed for their shapes only: traced, not compiled (a fresh H200's init phase took
    # 129 s, 9 s with the persistent cache: compilation, this init's among it).
    def param_shapes():
        return jax.eval_shape(lambda: init_params(act_cfg, cfg.seed, image_shape))

    def fresh_state():
        if init is None:
            return init_state(cfg, act_cfg, image_shape, log)
        return init_state(cfg, act_cfg, image_shape, log,
                          params=_init_params_from(init, param_shapes()))

    start, state = 0, None
    if cfg.resume:
        target = set_up(lambda: jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=feed.replicated),
            jax.eval_shape(lambda p: _state_of(cfg, act_cfg, p), param_shapes())))
        setup.lap("init")
        got = ckpt.restore_latest(target, log=log)
        setup.lap("restore")
        if got is not None:
            start, state, _ = got
            log(f"resumed from {ckpt.step_dir(start)} (step {start})")
        else:
            log(f"--resume: no intact checkpoint in {ckpt.directory}; starting from step 0")
    if state is None:
        state = jax.device_put(set_up(fresh_state), feed.replicated)
        setup.lap("init")
    if init is not None and start == 0:
        log(f"--init-from: weights of {init['path']} (step {init['step']}); fresh optimizer "
            f"state and learning-rate schedule from step 0 (warm-up {cfg.warmup} steps to "
            f"{cfg.lr:g}, cosine to {cfg.lr_end:g} over {cfg.decay_steps})")
    last_ckpt = start if start else None

    meta = {
        "schema_version": CHECKPOINT_SCHEMA,  # jaxact.checkpoint
        "config": cfg.to_dict(),
        "act_config": dataclasses.asdict(act_cfg),
        "image_shape": list(image_shape),
        "data": pipe.meta(),
        "jaxact_version": jaxact.__version__,
    }
    meta["data"]["dataset"].update(data_record)
    if init is not None:
        meta["init_from"] = {"path": init["path"], "step": init["step"],
                             "state_checksum": init["meta"].get("state_checksum")}
    elif restored_meta is not None and "init_from" in restored_meta:
        meta["init_from"] = restored_meta["init_from"]
    out.mkdir(parents=True, exist_ok=True)
    if primary:
        text = json.dumps(meta["config"], indent=2, sort_keys=True).encode()
        atomic_write(out / "config.json", lambda f: f.write(text))

    # The learning rate of every step, read on the host: evaluating the schedule per step
    # ran a dozen eager device ops whose result the host then waited for, which also
    # waited for the step before, so the next step was never queued ahead of the device.
    lr_table = lr_values(lr_schedule(cfg), cfg.steps)
    cache = None
    if cfg.cache_backbone_features:
        from jaxact.feature_cache import FeatureCache

        cache = FeatureCache.build(out / "feature_cache", ds, pipe.episodes, act_cfg,
                                   state["params"], cfg.image_size, log=log)
        if not pipe.load_images:
            log("feature cache: the training batches carry no images (features gathered by "
                "episode and frame)")
    step_fn, _ = make_train_step(*step_key(cfg, act_cfg))
    base_rng = jax.device_put(jax.random.PRNGKey(cfg.seed), feed.replicated)
    val_fn = _make_val_fn(act_cfg, cfg.image_size) if val_pipe is not None else None

    stop = {"sigterm": False}
    old_handler = None
    if _in_main_thread():
        old_handler = signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("sigterm", True))

    writer = _Writer(out, primary)
    from tqdm import tqdm

    # Compilation is its own phase: the progress bar (and its ETA) starts after the first step.
    bar = None
    setup.lap("the rest")
    log(f"jaxact.train: set up in {setup.summary(digits=1)}")
    if start < cfg.steps:
        log(f"jaxact.train: compiling the train step and running step {start + 1} ...")
    compile_t0 = time.perf_counter()
    status, exit_code, step_failed = "done", 0, False
    window_t, window_n = time.perf_counter(), 0
    nonfinite_at = None
    # A step's metrics are read one step late: reading them waits for the step to finish, and
    # doing that before the next step is dispatched would leave the device idle while the host
    # prepares it. Steps whose state may be saved (checkpoints, the end, SIGTERM) and the
    # first (its time is the compilation's) are read at once, as are validation steps (the
    # validation sees that step's state), so a saved state always follows steps read finite.
    unread = None
    try:
        for step, batch in pipe.iterate(start, cfg.steps):
            batch = {k: batch[k] for k in MODEL_KEYS if k in batch} | (
                {"features": cache.gather(batch)} if cache is not None else {})
            lr = lr_table[step]
            state, metrics = step_fn(state, feed(batch), base_rng, lr)
            done = step + 1
            sigterm = stop["sigterm"]  # read once: the handler may set it at any time
            saves = done % cfg.ckpt_every == 0 or done == cfg.steps or sigterm
            validates = val_fn is not None and done % cfg.val_every == 0
            to_read = [unread] if unread is not None else []
            unread = (step, metrics)
            if saves or validates or bar is None:
                to_read.append(unread)
                unread = None
            for read_step, read_metrics in to_read:
                m = jax.device_get(read_metrics)
                if bar is None:
                    log(f"jaxact.train: compiled and ran the first step in "
                        f"{time.perf_counter() - compile_t0:.1f} s")
                    bar = tqdm(total=cfg.steps, initial=read_step + 1, desc="train",
                               unit="step", disable=not (cfg.progress and primary),
                               dynamic_ncols=True)
                    window_t = time.perf_counter()  # throughput excludes the compilation
                else:
                    bar.update(1)
                    window_n += 1
                if not bool(m["finite"]):
                    nonfinite_at = read_step
                    where = (f"step {last_ckpt} in {ckpt.step_dir(last_ckpt)}" if last_ckpt
                             else "none (no checkpoint was written yet)")
                    log(f"\njaxact.train: non-finite loss at step {read_step} "
                        f"(loss={float(m['loss'])}, grad_norm={float(m['grad_norm'])}); training "
                        f"stopped. The last good checkpoint is {where}.")
                    break
                read_done = read_step + 1
                if read_done % cfg.log_every == 0 or read_done == cfg.steps:
                    dt = time.perf_counter() - window_t
                    scalars = {k: float(m[k]) for k in ("loss", "l1", "kl", "grad_norm", "lr")}
                    scalars["samples_per_s"] = window_n * cfg.batch_size / max(dt, 1e-9)
                    if val_fn is not None and read_done % cfg.val_every == 0:
                        scalars["val/l1"] = _validate(val_fn, val_pipe, state, feed, read_done)
                    writer.write(read_done, scalars)  # steps completed, as checkpoints count
                    bar.set_postfix(loss=f"{scalars['loss']:.4f}")
                    window_t, window_n = time.perf_counter(), 0
            if nonfinite_at is not None:
                status, exit_code = "nonfinite", EXIT_NONFINITE
                break
            if saves:
                ckpt.save(done, state, meta)
                last_ckpt = done
                window_t = time.perf_counter()  # throughput excludes checkpoint writes
            if sigterm:
                ckpt.wait()
                status, exit_code = "sigterm", EXIT_SIGTERM
                log(f"\njaxact.train: SIGTERM — saved {ckpt.step_dir(done)}; continue with "
                    f"--resume --out {out}")
                break
    except jax.errors.JaxRuntimeError as err:
        if not stop["sigterm"]:
            raise
        # GNU timeout (and a job system stopping a process group) sends SIGTERM to the whole
        # group: XLA's compiler subprocesses (ptxas) get it too, and the compilation then
        # fails ("No candidates could be compiled"). That is the stop, not a defect; any
        # other error still raises.
        status, exit_code, step_failed = "sigterm", EXIT_SIGTERM, True
        first_line = (str(err).strip().splitlines() or [type(err).__name__])[0]
        log(f"\njaxact.train: SIGTERM, and then the step failed ({type(err).__name__}: "
            f"{first_line[:200]}); a SIGTERM sent to the process group also stops XLA's "
            f"compiler subprocesses. Nothing was saved after "
            f"{f'step {last_ckpt}' if last_ckpt else 'the start'}; continue with --resume "
            f"--out {out}")
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        ckpt.close()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    # (after a non-finite step the next one may have run: the run ends at the bad step)
    if nonfinite_at is not None:
        end = nonfinite_at + 1
    elif step_failed:  # the failed step's state (donated, perhaps half-run) is not valid
        end = last_ckpt or start
    else:
        end = int(jax.device_get(state["step"]))
    if status == "done":
        log(f"jaxact.train: trained steps {start}..{end} -> {out}\n"
            f"  checkpoints: {ckpt.directory} (latest step {last_ckpt})\n"
            f"  TensorBoard: tensorboard --logdir {out / 'tb'}\n"
            f"  metrics:     {out / 'metrics.jsonl'}")
    return RunResult(out, start, end, status, last_ckpt, exit_code)


def load_init(path: str) -> dict:
    """The checkpoint `--init-from` names (a run directory: its newest intact step; or
    RUN/checkpoints/STEP; or a weights file of `python -m jaxact.checkpoint weights`):
    {"params", "meta", "path" (the step directory or the file), "step"}."""
    from jaxact import checkpoint

    p = Path(path).absolute()
    if p.is_file():
        try:
            params, meta = checkpoint.load_weights(p)
        except ValueError as e:
            raise ValueError(f"--init-from {e}") from None
        return {"params": params, "meta": meta, "step": int(meta["step"]), "path": str(p)}
    step = None
    if p.name.isdigit() and p.parent.name == "checkpoints":
        run_dir, step = p.parent.parent, int(p.name)
    else:
        run_dir = p.parent if p.name == "checkpoints" else p
    if not (run_dir / "checkpoints").is_dir():
        raise ValueError(f"--init-from {path}: not a jaxact run or checkpoint (no checkpoints/ "
                         f"in {run_dir})")
    params, meta = checkpoint.load(run_dir, step)
    step = int(meta["step"])
    return {"params": params, "meta": meta, "step": step,
            "path": str(run_dir / "checkpoints" / str(step))}


def _init_params_from(init: dict, fresh) -> Any:
    """`fresh` (this config's initial params, or only their shapes) with every array replaced
    by the checkpoint's; a clear error if the two models differ in any parameter's name or
    shape."""
    def flat(tree):
        return {"/".join(str(getattr(k, "key", k)) for k in path): leaf
                for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}

    got, want = flat(init["params"]), flat(fresh)
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    shapes = [f"{k}: {tuple(np.shape(got[k]))} vs {tuple(np.shape(want[k]))}"
              for k in sorted(set(want) & set(got)) if np.shape(got[k]) != np.shape(want[k])]
    if missing or extra or shapes:
        raise ValueError(
            f"--init-from {init['path']}: its model does not match this configuration ("
            + "; ".join(x for x in (f"missing {missing[:4]}" if missing else "",
                                    f"unexpected {extra[:4]}" if extra else "",
                                    f"shapes (checkpoint vs config) {shapes[:4]}" if shapes else "")
                        if x) + ")")
    paths = [p for p, _ in jax.tree_util.tree_flatten_with_path(fresh)[0]]
    leaves = [jnp.asarray(got["/".join(str(getattr(k, "key", k)) for k in p)], w.dtype)
              for p, w in zip(paths, jax.tree_util.tree_leaves(fresh))]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(fresh), leaves)


def _make_val_fn(act_cfg: ACTConfig, image_size: int):
    model = ACT(act_cfg)

    @jax.jit
    def val_l1(params, batch):
        batch = {**batch, "images": resize_images(batch["images"], image_size)}
        pred, mu, logvar = model.apply({"params": params}, batch, train=False)
        _, m = act_loss(pred, mu, logvar, batch, 0.0)
        return m["l1"]

    return val_l1


def _validate(val_fn, val_pipe, state, feed, step: int, n_batches: int = 2) -> float:
    vals = []
    for i in range(n_batches):
        b = val_pipe.batch(step * n_batches + i)
        vals.append(float(val_fn(state["params"], feed({k: b[k] for k in MODEL_KEYS}))))
    return float(np.mean(vals))


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
