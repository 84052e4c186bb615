"""A trained checkpoint as a policy that acts exactly as it was trained.

```python
policy = jaxact.policy.load("runs/quickstart", step=None, exec="ensemble")   # or "chunk:K"
policy.reset()                      # the next act() is the first of an episode
targets = policy.act(obs)           # obs = env.observe(state) of one world -> (10,) absolute
```

The pure functional core (what batched rollouts use; jit/vmap-able, the parameters traced):

```python
carry = policy.init(obs0)                              # records s0 and the F/T origin
carry, targets = policy.step(params, carry, obs)       # query if due, then emit one target
carry = policy.query(params, carry, obs)               # the two halves of step, for callers
carry, targets = policy.emit(params, carry, obs)       # that schedule queries themselves
```
`params = policy.params` holds the network weights *and* the checkpoint's normalization
statistics, safety envelope and encoding (as flags: `encodings.TracedEncoding`), so one
compilation serves every checkpoint of a configuration, abs, eps and chunk alike (`policy.core`
is the hashable static part: config, image sizes, execution mode; `policy.encoding` the name).

Per query: the chain (`jaxact.transforms`) encodes and normalizes state and F/T with the
episode's s0 and F/T origin, resizes the cameras to the network's size; the network predicts a
normalized chunk (z = 0, no dropout); the chain decodes it with this step's reference (`chunk`
decodes with the state at the step it was predicted) into absolute targets; `jaxact.execution`
absorbs it (temporal ensembling or the chunk:K queue) and emits the next target through the
safety envelope, counting clamps.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Mapping

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from jaxact import encodings, execution, transforms
from jaxact.checkpoint import check_schema, is_weights_file
from jaxact.models.act import ACT, ACTConfig
from jaxact.spec import RobotSpec


@dataclasses.dataclass(frozen=True)
class PolicyCore:
    """The static part of a policy: hashable, so jitted functions are shared by every
    checkpoint with the same configuration. Everything numeric comes in `params`."""

    act_cfg: ACTConfig
    spec: RobotSpec
    norm_mode: str
    stats_floors: tuple[tuple[str, float], ...]
    image_shape: tuple[int, int]  # what the network sees
    input_image_shape: tuple[int, int]  # what the cameras must deliver (the dataset's size)
    mode: execution.ExecMode

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.spec.cameras

    @property
    def chunk(self) -> int:
        return self.act_cfg.chunk

    def chain(self, params) -> transforms.Chain:
        """The chain with the statistics and encoding flags of `params` (arrays, possibly
        traced): the encoding is an argument of the compiled program, not part of it."""
        stats = transforms.stats_from_arrays(params["stats"], dict(self.stats_floors))
        encoding = encodings.TracedEncoding(self.spec.rail_dims, params["encoding"])
        return transforms.Chain(self.spec, encoding, self.norm_mode, stats, self.image_shape)

    # ---- observations -------------------------------------------------------------------
    def _ft(self, obs):
        if self.spec.has_ft:
            return jnp.asarray(obs["ft"], jnp.float32)
        return jnp.zeros((0,), jnp.float32)

    def _images(self, obs):
        imgs = obs["images"]
        stacked = jnp.stack([jnp.asarray(imgs[c]) for c in self.cameras])
        want = (len(self.cameras), *self.input_image_shape, 3)
        if stacked.shape != want or stacked.dtype != jnp.uint8:
            raise ValueError(f"policy: camera images must be uint8 {want[1:]} each "
                             f"({list(self.cameras)}), got {stacked.dtype} {stacked.shape[1:]}")
        return stacked

    # ---- the functional core ----------------------------------------------------------------
    def init(self, obs0) -> dict:
        """The carry of a new episode whose first observation is `obs0`."""
        return execution.init_carry(jnp.asarray(obs0["state"], jnp.float32), self._ft(obs0),
                                    self.chunk, jnp)

    def model_inputs(self, params, carry, obs) -> dict:
        """The network's inputs for this observation (one world, no batch axis)."""
        chain = self.chain(params)
        state = jnp.asarray(obs["state"], jnp.float32)
        return {"state": chain.model_state(state, carry["s0"], jnp),
                "ft": chain.model_ft(self._ft(obs), carry["ft0"], jnp),
                "images": chain.model_images(self._images(obs), jnp)}

    def forward(self, model_params, inputs) -> jax.Array:
        """The network's normalized chunk (H, D) for one world's model inputs."""
        batch = {k: v[None] for k, v in inputs.items()}
        pred, _, _ = ACT(self.act_cfg).apply({"params": model_params}, batch, train=False)
        return pred[0]

    def predict(self, params, carry, obs) -> jax.Array:
        """The decoded chunk (H, D) of absolute targets the network predicts for `obs`."""
        inputs = self.model_inputs(params, carry, obs)
        pred = self.forward(params["model"], inputs)
        state = jnp.asarray(obs["state"], jnp.float32)
        return self.chain(params).decode_actions(pred, state, carry["s0"], jnp)

    def query(self, params, carry, obs) -> dict:
        """Run the network on `obs` and absorb its decoded chunk into the carry."""
        return execution.absorb(carry, self.predict(params, carry, obs), self.mode, jnp)

    def emit(self, params, carry, obs):
        """(carry, target (D,)): the next absolute target, through the envelope."""
        return execution.emit(carry, jnp.asarray(obs["state"], jnp.float32), params["envelope"],
                              self.mode, jnp)

    def step(self, params, carry, obs):
        """(carry, target): one control step — query when due, then emit."""
        if self.mode.kind == "ensemble":
            carry = self.query(params, carry, obs)
        else:
            # Under vmap a cond runs both branches; batched rollouts schedule queries with
            # query()/emit() instead (a scan over queries around a scan over K steps).
            carry = jax.lax.cond(execution.needs_query(carry, self.mode, jnp),
                                 lambda c: self.query(params, c, obs), lambda c: c, carry)
        return self.emit(params, carry, obs)


@functools.lru_cache(maxsize=32)
def _jitted(core: PolicyCore, name: str):
    return jax.jit(getattr(core, name))


class Policy:
    """A checkpoint's policy: `params` + `core` (functional), `reset()`/`act()` (one world)."""

    def __init__(self, core: PolicyCore, params: dict, meta: dict, step: int | None = None,
                 source: str = ""):
        self.core = core
        self.params = params
        self.meta = meta
        self.step_number = step
        self.source = source
        self.encoding: str = meta["data"]["encoding"]
        # the core's chain with the named encoding in place of the flags (what exports write)
        named = encodings.get(self.encoding, core.spec.rail_dims)
        self.chain = dataclasses.replace(core.chain(params), encoding=named)
        flags = {f: bool(np.asarray(v)) for f, v in params["encoding"].items()}
        if flags != {f: named.flag(f) for f in encodings.FLAGS}:
            raise ValueError(f"{source or 'policy'}: params['encoding'] {flags} are not the "
                             f"flags of the metadata's encoding {self.encoding!r}")
        env = params["envelope"]
        self.envelope = execution.Envelope(np.asarray(env["lower"]), np.asarray(env["upper"]),
                                           np.asarray(env["max_delta"]))
        self._carry = None

    # the functional core, bound to this policy's static part
    def init(self, obs0):
        return self.core.init(obs0)

    def step(self, params, carry, obs):
        return self.core.step(params, carry, obs)

    def query(self, params, carry, obs):
        return self.core.query(params, carry, obs)

    def predict(self, params, carry, obs):
        return self.core.predict(params, carry, obs)

    def emit(self, params, carry, obs):
        return self.core.emit(params, carry, obs)

    @property
    def mode(self) -> execution.ExecMode:
        return self.core.mode

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.core.cameras

    def with_exec(self, exec: str) -> "Policy":
        """The same checkpoint with another execution mode."""
        mode = execution.ExecMode.parse(exec, self.core.chunk)
        return Policy(dataclasses.replace(self.core, mode=mode), self.params, self.meta,
                      self.step_number, self.source)

    # ---- stateful use (one world) -----------------------------------------------------------
    def reset(self) -> None:
        """The next act() is the first step of a new episode."""
        self._carry = None

    @property
    def clamp_counts(self) -> np.ndarray:
        """How often the envelope clamped each joint in this episode."""
        d = self.core.spec.state_dim
        return np.zeros(d, np.int64) if self._carry is None else np.asarray(self._carry["clamps"])

    def check_obs(self, obs: Mapping[str, Any]) -> dict:
        """The observation as arrays, or a clear error for what is missing or malformed."""
        return transforms.check_observation(obs, self.core.spec, self.core.cameras,
                                            self.core.input_image_shape)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The (D,) absolute joint targets for this observation of the current episode."""
        obs = self.check_obs(obs)
        if self._carry is None:
            self._carry = _jitted(self.core, "init")(obs)
        self._carry, target = _jitted(self.core, "step")(self.params, self._carry, obs)
        return np.asarray(target)


# -------------------------------------------------------------------------------------- load

def _resolve(path: Path, step: int | None) -> tuple[Path, int | None]:
    """(run directory, step) from a run dir, its checkpoints/ dir or a checkpoints/<step> dir."""
    path = path.absolute()
    if is_weights_file(path):  # itself, its step in its metadata
        return path, step
    if path.name.isdigit() and path.parent.name == "checkpoints":
        if step is not None and step != int(path.name):
            raise ValueError(f"{path} is step {path.name}, but step={step} was asked for")
        return path.parent.parent, int(path.name)
    if path.name == "checkpoints":
        return path.parent, step
    return path, step


def _check_meta(meta: Mapping[str, Any], where: str) -> None:
    check_schema(meta, where)
    for key in ("config", "act_config", "image_shape", "data"):
        if key not in meta:
            raise ValueError(f"{where}: checkpoint metadata lacks {key!r}")
    if not isinstance(meta["data"], Mapping):
        raise ValueError(f"{where}: checkpoint metadata 'data' must be an object (the batch "
                         f"pipeline's meta()), got {type(meta['data']).__name__}")
    for key in ("spec", "encoding", "stats", "envelope", "image_shape"):
        if key not in meta["data"]:
            raise ValueError(f"{where}: checkpoint metadata lacks data[{key!r}]")
    # the model's input size and the cameras' (the dataset's)
    for shape, name in ((meta["image_shape"], "image_shape"),
                        (meta["data"]["image_shape"], "data['image_shape']")):
        if (not isinstance(shape, (list, tuple)) or len(shape) != 2
                or not all(isinstance(v, int) and v >= 1 for v in shape)):
            raise ValueError(f"{where}: checkpoint metadata {name} must be [H, W] with "
                             f"positive integers, got {shape!r}")


def _flat_shapes(tree) -> dict[str, tuple[int, ...]]:
    return {"/".join(str(getattr(k, "key", k)) for k in path): tuple(np.shape(leaf))
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _check_params(params_model, act_cfg: ACTConfig, image_shape, where: str) -> None:
    """The restored weights must be those of the metadata's model (names and shapes, compared
    with an abstract init of act_config: no compute); otherwise acting would fail deep inside
    Flax, or a checkpoint of another model config would pass for this one."""
    from jaxact.models.act import init_params

    want = _flat_shapes(jax.eval_shape(lambda: init_params(act_cfg, 0, tuple(image_shape))))
    got = _flat_shapes(params_model)
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    shapes = [f"{k} {got[k]} (expected {want[k]})" for k in sorted(set(want) & set(got))
              if got[k] != want[k]]
    if missing or extra or shapes:
        parts = [f"missing {missing[:3]}" if missing else "",
                 f"unexpected {extra[:3]}" if extra else "",
                 f"shapes {shapes[:3]}" if shapes else ""]
        raise ValueError(f"{where}: the checkpoint's weights are not those of its act_config "
                         f"(another model config?): " + "; ".join(x for x in parts if x))


def from_checkpoint(params_model, meta: Mapping[str, Any], exec: str = "ensemble",
                    step: int | None = None, source: str = "") -> Policy:
    """A Policy from restored model params and the checkpoint's metadata."""
    where = source or "checkpoint"
    _check_meta(meta, where)
    try:
        act_cfg = ACTConfig(**meta["act_config"])
    except TypeError as e:
        raise ValueError(f"{where}: act_config does not match this jaxact's ACTConfig ({e})") from None
    _check_params(params_model, act_cfg, meta["image_shape"], where)
    chain = transforms.Chain.from_meta(meta, where=where)
    data = meta["data"]
    try:
        envelope = execution.Envelope.from_dict(data["envelope"], where=f"{where}: envelope")
    except ValueError as e:  # Envelope's own checks do not know the file
        message = str(e)
        raise ValueError(message if message.startswith(where) else f"{where}: {message}") \
            from None
    if envelope.lower.shape != (chain.spec.action_dim,):
        raise ValueError(f"{where}: envelope is {envelope.lower.shape[0]}-D, expected "
                         f"{chain.spec.action_dim}")
    mode = execution.ExecMode.parse(exec, act_cfg.chunk)
    core = PolicyCore(
        act_cfg=act_cfg, spec=chain.spec, norm_mode=chain.norm_mode,
        stats_floors=tuple(sorted((k, float(v.floor)) for k, v in chain.stats.items())),
        image_shape=tuple(int(v) for v in meta["image_shape"]),
        input_image_shape=tuple(int(v) for v in data["image_shape"]),
        mode=mode)
    stats = jax.tree_util.tree_map(jnp.asarray, chain.stats_arrays())
    # Through the host: an Orbax restore gives arrays committed to the training run's mesh, a
    # weights file plain ones, and the sharding is part of every compiled program -- so each
    # kind would compile its own rollout (minutes on a GPU, per feedback round).
    model = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)), params_model)
    params = {"model": model, "stats": stats,
              "envelope": {k: jnp.asarray(v) for k, v in envelope.arrays().items()},
              "encoding": {k: jnp.asarray(v) for k, v in chain.encoding.flag_arrays().items()}}
    return Policy(core, params, dict(meta), step, source)


def load(run_or_checkpoint_dir: str | Path, step: int | None = None,
         exec: str = "ensemble") -> Policy:
    """The policy of a training run's checkpoint (default: the newest intact step), or of a
    weights file (`python -m jaxact.checkpoint weights`: what a device job brings back)."""
    from jaxact import checkpoint

    path = Path(run_or_checkpoint_dir)
    if not path.exists():
        raise ValueError(f"{path}: no such run or checkpoint directory")
    if checkpoint.is_weights_file(path):
        params, meta = checkpoint.load_weights(path)
        if step is not None and step != int(meta.get("step", -1)):
            raise ValueError(f"{path}: a weights file of step {meta.get('step')}, but step={step} "
                             "was asked for")
        return from_checkpoint(params, meta, exec, int(meta.get("step", 0)), str(path.absolute()))
    run, step = _resolve(path, step)
    if not (run / "checkpoints").is_dir():
        raise ValueError(f"{path}: not a jaxact run (no checkpoints/ directory in {run})")
    params, meta = checkpoint.load(run, step)
    return from_checkpoint(params, meta, exec, int(meta.get("step", step or 0)), str(run))


def ensemble_weights(n: int, m: float = execution.DEFAULT_ENSEMBLE_M) -> np.ndarray:
    """The original ACT's normalised weights exp(-m i) over n predictions, i = 0 the oldest."""
    w = np.exp(-m * np.arange(n))
    return w / w.sum()


__all__ = ["Policy", "PolicyCore", "load", "from_checkpoint", "ensemble_weights"]
