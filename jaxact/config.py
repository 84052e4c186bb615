"""Training configuration: one dataclass, three presets, an argparse CLI generated from it.

A preset fills every field; flags given on the command line override it. The resolved config
travels with every checkpoint (as JSON) so a policy can be rebuilt from the checkpoint alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Sequence

from jaxact import encodings, normalize
from jaxact._cli import OneLineParser  # noqa: F401  (evaluate and feedback take it from here)
from jaxact.models.act import ACTConfig


# --precision -> ACTConfig (compute dtype, matmul precision). Before issue 15 "fp32" meant XLA's
# default precision, i.e. TF32 on the GPU: that is "tf32" now, and "fp32" is true FP32.
PRECISION_TO_ACT: dict[str, dict[str, str]] = {
    "fp32": {"dtype": "float32", "matmul_precision": "highest"},
    "tf32": {"dtype": "float32", "matmul_precision": "default"},
    "bf16": {"dtype": "bfloat16", "matmul_precision": "default"},
}
PRECISIONS = tuple(PRECISION_TO_ACT)


def _f(default, help: str, **kw):
    return dataclasses.field(default=default, metadata={"help": help, **kw})


def with_defaults(cls, saved: dict) -> dict:
    """A config dataclass's saved fields with those newer than the file at their defaults
    (what the code that wrote the file used for them)."""
    return {**{f.name: f.default for f in dataclasses.fields(cls)}, **saved}


# The ACTConfig fields a TrainConfig sets: all but those the data fixes (dims, cameras) and
# those --precision sets (PRECISION_TO_ACT).
_FROM_DATA = ("state_dim", "ft_dim", "action_dim", "n_cameras")
_ACT_FIELDS = {f.name: f for f in dataclasses.fields(ACTConfig)}
MODEL_FIELDS = tuple(n for n in _ACT_FIELDS
                     if n not in _FROM_DATA and n not in PRECISION_TO_ACT["fp32"])


def _model(name: str, quickstart):
    """TrainConfig's field for ACTConfig's hyperparameter `name`: ACTConfig's description (and
    choices), the quickstart's value (ACTConfig's own default is the seed paper's model)."""
    return dataclasses.field(default=quickstart, metadata={**_ACT_FIELDS[name].metadata,
                                                           "model": True})


# Every preset is complete: the dataclass defaults are the quickstart.
PRESETS: dict[str, dict[str, Any]] = {
    # CPU-sized: a small CNN and a 2+2-layer transformer on the embedded simulator's data.
    "quickstart": {},
    # Sim-sized GPU run: trainable ResNet18, mid-size transformer.
    "sim": dict(
        dataset="data/sim", out="runs/sim", steps=50000, batch_size=128, backbone="resnet18",
        hidden=256, ff=1024, heads=8, enc_layers=4, dec_layers=6, cvae_layers=4, chunk=50,
        lr=1e-4, lr_end=1e-5, warmup=1000, decay_steps=50000, ckpt_every=2000, log_every=100,
        precision="tf32",  # what this preset's "fp32" ran as on the GPU before issue 15
    ),
    # The seed paper (§IV): its model is ACTConfig's defaults (frozen DINOv2-small, decoder 9
    # layers, chunk 100, hidden 512, FF 3200, 8 heads, encoder 4 layers); cosine 1e-4 -> 1e-5
    # (warm-up 1000, decay 150000), 200k steps, 128 per GPU x 8 GPUs, FP32.
    "paper": dict(
        dataset="data/paper", out="runs/paper", steps=200000, batch_size=1024,
        **{name: _ACT_FIELDS[name].default for name in MODEL_FIELDS},
        image_size=224, warmup=1000, decay_steps=150000, lr=1e-4, lr_end=1e-5, ckpt_every=5000,
        log_every=100, precision="fp32",
    ),
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    preset: str = _f("quickstart", "preset filling every field: quickstart | sim | paper",
                     choices=tuple(PRESETS))
    encoding: str = _f("eps", "state/action encoding of the rail joints",
                       choices=encodings.names())
    dataset: str = _f("data/quickstart", "dataset directory (the native format)")
    out: str = _f("runs/quickstart", "run directory: checkpoints/, tb/, metrics.jsonl")
    steps: int = _f(2000, "total optimizer steps")
    batch_size: int = _f(16, "GLOBAL batch size, split over every device of every process")
    resume: bool = _f(False, "continue from the latest complete checkpoint in --out")
    init_from: str = _f("", "start from the weights of this checkpoint (a run directory: its "
                        "newest intact step, or RUN/checkpoints/STEP, or an .npz of `python -m "
                        "jaxact.checkpoint weights`): weights only, a fresh "
                        "optimizer and learning-rate schedule from step 0")
    feedback_rounds: int = _f(0, "CLI only: after training, run this many rounds of "
                              "`python -m jaxact.feedback` on the run (evaluate -> add expert "
                              "demonstrations where it fails -> train on); 0 = off")
    precision: str = _f("fp32", "fp32 (true FP32 matmuls/convs: precision 'highest'), tf32 (FP32 "
                        "storage, TF32 matmuls/convs on NVIDIA GPUs: XLA's default; FP32 on CPU) "
                        "or bf16 (bf16 compute, fp32 params/optimizer)",
                        choices=PRECISIONS)
    seed: int = _f(0, "seed of the init, the data order and the per-step rngs")
    # model: ACTConfig's hyperparameters (MODEL_FIELDS) at the quickstart's values
    backbone: str = _model("backbone", "small_cnn")
    freeze_backbone: bool = _model("freeze_backbone", False)
    vit_weights: str = _f("", "DINOv2-small model.safetensors (HF layout) for --backbone vit_s14")
    image_size: int = _f(0, "resize camera images to SxS on device (0 = the dataset's size)")
    hidden: int = _model("hidden", 64)
    ff: int = _model("ff", 256)
    heads: int = _model("heads", 4)
    enc_layers: int = _model("enc_layers", 2)
    dec_layers: int = _model("dec_layers", 2)
    cvae_layers: int = _model("cvae_layers", 2)
    latent: int = _model("latent", 32)
    chunk: int = _model("chunk", 20)
    dropout: float = _model("dropout", 0.1)
    # optimisation
    lr: float = _f(3e-4, "peak learning rate (after warm-up)")
    lr_end: float = _f(3e-5, "learning rate at the end of the cosine decay")
    warmup: int = _f(100, "linear warm-up steps (0 -> lr)")
    decay_steps: int = _f(2000, "cosine decay steps after the warm-up (then constant lr_end)")
    weight_decay: float = _f(1e-4, "AdamW weight decay")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this (0 = off)")
    kl_weight: float = _f(10.0, "weight of the CVAE KL term")
    # data
    norm_mode: str = _f("mean_std", "normalization of state/F-T/actions", choices=normalize.MODES)
    val_fraction: float = _f(0.1, "episodes held out for validation")
    split_base: int = _f(0, "a split made afresh covers the first N episodes only and the ones "
                         "after them train (0 = all): the split of the dataset before they were "
                         "appended (a checkpoint's own split, when it applies, always wins)")
    augment_shift: int = _f(0, "random image shift augmentation, pixels (0 = off)")
    render_size: int = _f(0, "datasets that keep simulator state: draw their camera frames at "
                          "N x N instead of the size the dataset records (0 = the dataset's)")
    s0_noise: float = _f(0.0, "std (m) of Gaussian noise on s0's rail dims, drawn per training "
                         "sample (eps only; 0 = off): how exactly the policy may rely on where "
                         "its episode started (an ablation)")
    cache_backbone_features: bool = _f(
        False, "with a frozen backbone and no image augmentation: compute backbone features once "
        "per dataset frame and train the rest on the cached features")
    # bookkeeping
    ckpt_every: int = _f(500, "save a checkpoint every N steps (and at the end)")
    ckpt_keep: int = _f(3, "keep the last K checkpoints")
    log_every: int = _f(50, "TensorBoard / metrics.jsonl every N steps")
    val_every: int = _f(0, "validation L1 (z = 0) on held-out episodes every N steps (0 = off)")
    progress: bool = _f(True, "show a progress bar with ETA")

    def __post_init__(self):
        # Values no run can use, each named by its flag (--heads 0 would otherwise be a
        # ZeroDivisionError below); checked first, in this order.
        for name in ("hidden", "ff", "heads", "enc_layers", "dec_layers", "cvae_layers"):
            _need(getattr(self, name) >= 1,
                  f"{_flag(name)} {getattr(self, name)}: expected an integer >= 1")
        for name in ("image_size", "augment_shift", "render_size", "seed", "val_every",
                     "split_base"):
            _need(getattr(self, name) >= 0,
                  f"{_flag(name)} {getattr(self, name)}: expected an integer >= 0")
        _need(math.isfinite(self.lr) and self.lr > 0, f"--lr {self.lr}: expected a number > 0")
        for name in ("lr_end", "weight_decay", "grad_clip", "kl_weight"):
            v = getattr(self, name)
            _need(math.isfinite(v) and v >= 0, f"{_flag(name)} {v}: expected a number >= 0")
        for name in ("dropout", "val_fraction"):
            _need(0 <= getattr(self, name) < 1,
                  f"{_flag(name)} {getattr(self, name)}: expected a fraction in [0, 1)")
        _need(math.isfinite(self.s0_noise) and self.s0_noise >= 0,
              f"--s0-noise {self.s0_noise}: expected a number >= 0 (m)")
        _need(self.s0_noise == 0 or self.encoding == "eps",
              f"--s0-noise {self.s0_noise} with --encoding {self.encoding}: only eps encodes "
              "against s0 (abs ignores it, chunk and statefree use s_t)")
        _need(not (self.val_every and self.val_fraction == 0),
              f"--val-every {self.val_every} needs held-out episodes: --val-fraction is 0")
        _need(not self.vit_weights or self.backbone == "vit_s14",
              f"--vit-weights {self.vit_weights} is for --backbone vit_s14, not {self.backbone} "
              "(its weights would be ignored)")
        checks = [
            (self.steps >= 1, "steps must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.hidden % self.heads == 0, f"hidden {self.hidden} not divisible by heads {self.heads}"),
            (self.hidden % 4 == 0, "hidden must be divisible by 4 (2-D sinusoidal positions)"),
            (self.chunk >= 1 and self.latent >= 1, "chunk and latent must be >= 1"),
            (self.warmup >= 0 and self.decay_steps >= 1, "warmup >= 0 and decay_steps >= 1"),
            (self.ckpt_every >= 1 and self.ckpt_keep >= 1, "ckpt_every and ckpt_keep must be >= 1"),
            (self.log_every >= 1, "log_every must be >= 1"),
            (self.feedback_rounds >= 0, "feedback_rounds must be >= 0"),
            (not self.cache_backbone_features or self.freeze_backbone,
             "--cache-backbone-features needs --freeze-backbone (trained features change)"),
            (not self.cache_backbone_features or self.augment_shift == 0,
             "--cache-backbone-features needs image augmentation off (augmented frames differ)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"TrainConfig: {msg}")

    def check_run_inputs(self) -> None:
        """What a run needs beyond valid values, checked before it starts (by `jaxact.train.run`
        and the CLI): the files it names, and the one gap a preset leaves open (the paper preset
        freezes a ViT whose weights file only the user can name)."""
        if self.vit_weights:
            _need(Path(self.vit_weights).is_file(), f"--vit-weights {self.vit_weights}: no such "
                  "file (expected DINOv2-small's model.safetensors)")
        _need(not (self.backbone == "vit_s14" and self.freeze_backbone and not self.vit_weights),
              "--freeze-backbone with --backbone vit_s14 needs --vit-weights (facebook/dinov2-small "
              "model.safetensors): random frozen features would be useless")
        out = Path(self.out)
        _need(not out.exists() or out.is_dir(), f"--out {out}: exists and is not a directory "
              "(expected a run directory)")

    def act_config(self, n_cameras: int, state_dim: int = 10, ft_dim: int = 6,
                   action_dim: int = 10) -> ACTConfig:
        return ACTConfig(
            **{name: getattr(self, name) for name in MODEL_FIELDS},
            state_dim=state_dim, ft_dim=ft_dim, action_dim=action_dim, n_cameras=n_cameras,
            **PRECISION_TO_ACT[self.precision],
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"TrainConfig: unknown keys {unknown}")
        return cls(**d)


def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_model_fields() -> None:
    """TrainConfig sets every ACTConfig hyperparameter (MODEL_FIELDS), each as ACTConfig types
    it: adding one to the model without a flag, or with another type, fails at import."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    marked = {n for n, f in fields.items() if f.metadata.get("model")}
    if marked != set(MODEL_FIELDS):
        raise TypeError(f"TrainConfig's model fields {sorted(marked)} differ from ACTConfig's "
                        f"hyperparameters {sorted(MODEL_FIELDS)}")
    for name in MODEL_FIELDS:
        if str(fields[name].type) != str(_ACT_FIELDS[name].type):
            raise TypeError(f"TrainConfig.{name} is {fields[name].type}, ACTConfig.{name} is "
                            f"{_ACT_FIELDS[name].type}")


_check_model_fields()


def preset(name: str, **overrides) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {list(PRESETS)}")
    return TrainConfig(**{**PRESETS[name], "preset": name, **overrides})


def add_dataclass_flags(p: argparse.ArgumentParser, cls, defaults, default_label: str) -> None:
    """One --flag per field of the dataclass `cls` (its metadata: help, choices); flags not
    given are left out of the namespace (argparse.SUPPRESS), so the caller fills them from a
    preset or the dataclass defaults. Shared by the train and evaluate CLIs."""
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kw: dict[str, Any] = dict(
            help=f"{f.metadata['help']} ({default_label}: {getattr(defaults, f.name)!r})",
            default=argparse.SUPPRESS)
        if f.type in ("bool", bool):
            kw["action"] = argparse.BooleanOptionalAction
        elif "nargs" in f.metadata:
            kw["nargs"] = f.metadata["nargs"]
            kw["metavar"] = f.name.upper()
        else:
            kw["type"] = {"int": int, "float": float, "str": str}[str(f.type)]
            kw["metavar"] = f.name.upper()
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
            kw.pop("metavar", None)  # --help then lists the allowed values
        p.add_argument(flag, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="python -m jaxact.train",
        description="Train an ACT policy. With no flags: the CPU quickstart on the embedded "
        "simulator's dataset. A --preset fills every field (the defaults shown below are the "
        "quickstart preset's; --preset sim or paper fills others); other flags override it.",
    )
    add_dataclass_flags(p, TrainConfig, TrainConfig(), "quickstart")
    return p


def parse_args(argv: Sequence[str] | None = None) -> TrainConfig:
    given = vars(build_parser().parse_args(argv))
    name = given.pop("preset", "quickstart")
    return preset(name, **given)
