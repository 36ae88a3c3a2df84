"""Typed configuration of GeoMamba-WM, its baselines and every ablation of the paper's tables.

One dataclass per part; ``GeoMambaConfig`` nests them. Presets: ``paper`` (the paper's values, cited by
section), ``cpu`` (reduced for the 2-core machines) and ``tiny`` (unit tests). Overrides use dotted keys,
``apply_overrides(cfg, ["corrector.enabled=false", "fusion.kind=adaln"])``, parsed by the type of the
field they replace. ``ABLATIONS`` maps each ablation row of the paper to the overrides that produce it.

Field docstrings (the string under each field) are the help text of ``--set`` keys;
``describe_fields()`` lists them (``goinav train --set help``).
"""

from __future__ import annotations

import ast
import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from goinav_sim import constants as C

PRECISIONS = ("fp32", "bf16")  # train.precision, planning.precision (geomamba.precision runs them)

VISION_DIM = 384  # DINOv2 ViT-S/14 token width (A.2.3); fixed by the pretrained weights
VISION_TOKENS = 256  # 224 / 14 = 16 -> 16 x 16 patch tokens


@dataclass
class VisionConfig:
    """Frozen DINOv2 ViT-S/14 (3.1, A.2.3)."""

    image_size: int = 224
    """Encoder input side; 256 x 256 renders are resized to it (A.2.3)."""
    resize: str = "bicubic"
    """Resize filter 256 -> 224: "bicubic" or "bilinear" (antialiased)."""
    patch_pool: int = 1
    """Average-pool the 16 x 16 patch grid by this factor (1 = off, 2 -> 64, 4 -> 16 tokens)."""
    weights: str | None = None
    """Checkpoint (.pth official / .safetensors official or HF); None = offline default."""


@dataclass
class GeometryConfig:
    """Point-cloud geometry encoder and its autoencoder (3.2, A.2.2, A.2.3, A.5.2, A.5.3, A.5.5)."""

    ABSENT: typing.ClassVar[dict[str, object]] = {
        "embedding": "points",
        "queries": "learned",
        "occupancy_weight": 0.0,
    }
    """What a config.json written before these keys existed meant: such a run's encoder is the
    points reading, and it must load as one."""

    points: int = C.PRIOR_QUERY_POINTS
    """Points per prior query (1024, A.2.2)."""
    features: int = len(C.PRIOR_COLUMNS)
    """Columns per prior point: x, y, z, walkable, deformable."""
    tokens: int = 16
    """Query tokens -> Z_g tokens (3.2)."""
    embedding: str = "groups"
    """Point tokens of E_G (docs/model.md, "Geometry encoder"): "groups" (Point-MAE local groups:
    FPS centres, a mini-PointNet per group, sinusoidal position embedding) or "points" (one token per
    point from a point-wise MLP on the raw columns: the reading until 2026-12, whose decoder ignored
    Z_g)."""
    queries: str = "fps"
    """E_G's query tokens: "fps" (learned + the position embedding of the first ``tokens`` FPS
    centres, as 3DShape2VecSet seeds its queries) or "learned" (learned only: the earlier reading)."""
    groups: int = 64
    """Local groups (FPS centres) of the "groups" embedding; the transformer runs over them."""
    group_size: int = 16
    """Nearest points per group (groups x group_size = the points read, as in Point-MAE)."""
    frequencies: int = 6
    """Octaves of the sinusoidal position features (2^k pi x, k < frequencies; x in metres)."""
    layers: int = 2
    """Transformer layers over the points (A.2.3)."""
    heads: int = 4
    """Attention heads (A.2.3)."""
    mlp_ratio: int = 4
    """Feed-forward width of the point transformer layers, as a multiple of the latent width."""
    decoder_queries: int = 100
    """Autoencoder reconstruction points (A.2.2)."""
    decoder_layers: int = 2
    """Decoder layers (self-attn, cross-attn, FFN each)."""
    decoder_width: int = 0
    """Width of the decoder's queries (0 = ``dim``, the paper's 384); the decoder is dropped after
    stage 0, so a narrower one only makes pretraining cheaper."""
    lambda_walk: float = 0.1
    """BCE(walkable) weight (A.2.3)."""
    lambda_deform: float = 0.01
    """BCE(deformable) weight (A.2.3)."""
    pretrain_epochs: int = 20
    """Autoencoder epochs (A.2.3)."""
    pretrain_lr: float = 3e-4
    """AdamW learning rate of the stage-0 autoencoder (A.2.3)."""
    pretrain_weight_decay: float = 1e-4
    """AdamW weight decay of the stage-0 autoencoder (A.2.3)."""
    pretrain_batch: int = 64
    """Point clouds per stage-0 update (the global batch; split across ranks)."""
    pretrain_clouds: int = 0
    """Distinct local queries per stage-0 epoch; 0 = all (the paper), else a fixed subset."""
    obstacle_weight: float = 1.0
    """Weight of the non-walkable input points in stage 0's input-to-prediction Chamfer term
    (1 = the paper's plain Chamfer)."""
    occupancy_weight: float = 1.0
    """Weight of stage 0's auxiliary occupancy target: BCE of a linear read-out of the mean-pooled
    Z_g against the query's 8 x 8 non-walkable occupancy (0 = off: the paper's loss alone)."""
    pretrain_schedule: str = "constant"
    """Stage-0 learning rate: "constant" (the paper states none) or "cosine" (linear warm-up over
    the first 5 % of the updates, then cosine decay to 0)."""
    frozen: bool = True
    """False = jointly trained, randomly initialised encoder (A.5.2)."""
    input: str = "local"
    """Geometry input (A.5.3): "local" (the 1 m query), "full_world" (the full map, world frame) or
    "full_agent" (the full map, agent-centred)."""
    deformable_label: bool = True
    """False zeroes the deformability column (A.5.5)."""
    weights: str | None = None
    """Stage-0 encoder checkpoint (.safetensors)."""


@dataclass
class CorrectorConfig:
    """SSM geometry corrector (3.3, A.2.1, Table 2)."""

    enabled: bool = True
    """False = no SSM, i.e. DINO-WM + Geometry (Table 2 "No SSM")."""
    observation_only: bool = False
    """True = SSM without geometry input (Table 2 "Observation-Only SSM")."""
    heads: int = 4
    """Attention heads of the observation-to-geometry cross-attention (A.2.1)."""
    mlp_ratio: int = 4
    """Feed-forward width of the cross-attention block, as a multiple of the latent width."""
    dropout: float = 0.1
    """Dropout in the cross-attention block (A.2.1)."""
    alpha_init: float = 0.1
    """Initial value of the learned observation gate alpha (A.2.1)."""
    gamma: float = 0.05
    """Fixed correction bound, not learned (A.2.1)."""
    reset_state: bool = False
    """Re-initialise the hidden state at every step (A.8 reset-state ablation)."""


@dataclass
class FusionConfig:
    """Latent fusion of visual and corrected geometry tokens (3.4, A.2.3, A.5.1)."""

    kind: str = "cross_attention"
    """Fusion operator: "cross_attention" (ours), "adaln" or "concat" (Table 12)."""
    heads: int = 4
    """Attention heads of the fusion block (A.2.3)."""
    mlp_ratio: int = 4
    """Feed-forward width of the fusion block, as a multiple of the latent width."""
    dropout: float = 0.1
    """Dropout in the fusion block (A.2.3)."""


@dataclass
class PredictorConfig:
    """Action-conditioned causal transformer predictor (3.1, A.2.3)."""

    layers: int = 4
    """Causal transformer blocks (A.2.3)."""
    heads: int = 4
    """Attention heads per block (A.2.3)."""
    dim: int = 256
    """Inner width; 384 -> 256 -> 384 (A.2.3)."""
    mlp_ratio: int = 4
    """Feed-forward width as a multiple of the inner width (A.2.3)."""
    dropout: float = 0.1
    """Dropout in attention and feed-forward parts (A.2.3)."""
    window: int = 3
    """Frames of context (4-frame clips = 3 transitions, A.2.3); older frames drop out of the KV cache."""
    rollout_weight: float = 0.0
    """Weight of the open-loop term: the predictor also predicts frames 2..T-1 of each clip from its own
    earlier predictions (gradients through the chain), against the same targets as the teacher-forced
    L2 (``predictor.open_loop_loss``); it enters ``wm``. 0 = teacher forcing only, the paper's reading
    (3.1, A.2.3). Why: docs/model.md, "Predictor"."""


@dataclass
class AuxConfig:
    """Hidden-state auxiliary head (3.5, A.2.3, A.6)."""

    enabled: bool = True
    """False = "SSM, No Aux Head" (Tables 2, 20)."""
    coupled: bool = False
    """True = the encoded aux gradient also updates fusion and SSM (A.6.1 "Coupled Aux Heads")."""
    hidden: int = 256
    """Hidden width of the auxiliary head's MLP."""
    weight: float = 0.05
    """lambda_A on L_aux^pred (A.2.3)."""
    coupled_weight: float = 0.05
    """lambda_A1 on L_aux^enc into the fusion objective (A.6.1; value not given, = lambda_A)."""


@dataclass
class EMAConfig:
    """EMA target copies (3.4, A.2.3)."""

    fusion_rate: float = 0.999
    """EMA decay of the target fusion module, per update (A.2.3)."""
    hidden_rate: float = 0.999
    """EMA decay of the target SSM corrector, per update (A.2.3)."""


@dataclass
class FloorConfig:
    """Variance and covariance floor on the pooled fused latent z_f during the world-model phases
    (VICReg; not in the paper, whose reading is off: both weights 0). Why and what it measured:
    docs/model.md, "Latent floor"; the terms: ``geomamba.floor``."""

    variance: float = 0.0
    """Weight of the variance hinge on z_f over a batch's B x T latents (0 = off; VICReg: 25 against
    an invariance weight of 25, i.e. 1 against the prediction loss's 1)."""
    covariance: float = 0.0
    """Weight of the off-diagonal covariance penalty on z_f (0 = off; VICReg: 1 against 25, i.e. 0.04)."""
    std: float = 1.0
    """Per-feature standard deviation the variance hinge keeps z_f at or above (VICReg's gamma)."""

    @property
    def active(self) -> bool:
        """Whether either term is on (the loss computes the floor only then)."""
        return self.variance > 0 or self.covariance > 0


@dataclass
class TargetConfig:
    """World-model target (3.4, A.9)."""

    corrected: bool = False
    """True = the EMA SSM corrects the target geometry (A.9 "Corrected Target")."""


@dataclass
class OdometryConfig:
    """Odometry drift of the prior query position (A.5.4): p_bar = p + clip_r(delta_{t-1} + eps_t).

    The prior is queried by the data loader (training) and the environment loop (inference), which call
    ``geomamba.drift.drift_offsets`` with these values; the model core only sees the resulting points.
    """

    train_radius: float = 0.0
    """Drift clip radius r in metres during training (0 = off; paper 0.1 and 0.4)."""
    infer_radius: float = 0.0
    """Drift clip radius r at inference (0 = off; paper 0.1 and 0.4)."""
    sigma: float = 0.05
    """Per-step Gaussian sd in metres (not given by the paper; our choice)."""


@dataclass
class TrainConfig:
    """Two-stage curriculum (5.1, A.2.4, A.2.5) and its ablations (A.10)."""

    STAGE2_FIELDS: typing.ClassVar[tuple[str, ...]] = (
        "stage2_epochs",
        "stage2_lr",
        "variational_fraction",
        "teacher",
        "lambda_e",
        "lambda_p",
        "lambda_h",
        "average_epochs",
    )
    """The fields only stage 2 reads: a run may start a new stage 2 from another run's stage 1
    (``goinav train --stage 2 --from RUN``) when every other field of the two configs agrees."""

    @staticmethod
    def migrate(data: dict) -> dict:
        """A train section of an older config.json in today's fields: the boolean ``bf16`` became
        ``precision`` (true = "bf16")."""
        if "bf16" not in data:
            return data
        data = dict(data)
        bf16 = data.pop("bf16")
        data.setdefault("precision", "bf16" if bf16 else "fp32")
        return data

    curriculum: str = "two_stage"
    """Curriculum: "two_stage" (ours), "aligned_only", "direct_variational" or "ladder" (A.10)."""
    clip_frames: int = 4
    """Frames per clip = 3 transitions (A.2.3)."""
    batch_size: int = 64
    """Clips per update (the global batch; split across ranks)."""
    stage1_epochs: int = 20
    """Epochs of the aligned stage 1 (A.2.5)."""
    stage1_lr: float = 3e-4
    """AdamW learning rate of stage 1 (A.2.5)."""
    stage2_epochs: int = 2
    """Epochs of the variational stage 2 (A.2.5)."""
    stage2_lr: float = 3e-5
    """AdamW learning rate of stage 2 (A.2.5)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of stages 1 and 2."""
    variational_fraction: float = 0.1
    """Share of inconsistent clips in the stage-2 cycle (90/10)."""
    reverse_fraction: float = 0.0
    """Share of the free-motion training clips (every block moved as commanded, to 1 cm) played
    backwards: the frames in reverse order, each action the negated displacement
    (``geomamba.data.reverse_clip``). A.1.5's behaviour policies never drive away from the goal (-z)
    nor past it, so the predictor otherwise never sees the moves that home from beside or beyond it
    (docs/evaluation.md, "The last metre, state by state"). 0 = the clips as stored, the paper's."""
    ladder: tuple[tuple[int, float], ...] = ((5, 0.0), (5, 0.1), (5, 0.2), (5, 0.3))
    """(epochs, variational share) of each phase of the from-scratch ladder curriculum (A.10)."""
    teacher: bool = True
    """Frozen stage-1 teacher in stage 2 (5.1)."""
    lambda_e: float = 1.0
    """Teacher-loss weight on the fused latent z_f (5.1)."""
    lambda_p: float = 1.0
    """Teacher-loss weight on the predicted latent zhat (5.1)."""
    lambda_h: float = 0.1
    """Teacher-loss weight on the SSM hidden state H (5.1)."""
    average_epochs: int = 0
    """Weight averaging (SWA, Izmailov et al. 2018): each phase also writes
    ``<phase>_average.safetensors``, the uniform mean of its weights at its last N epoch ends (kept as
    ``<phase>_epoch<k>``), and the next phase starts from, and is taught by, that average instead of the
    best-validation checkpoint (A.2.5). 0 = off, the paper's. docs/training.md, "Weight averaging"."""
    grad_clip: float = 0.0
    """Max gradient norm (0 = off, as in the paper)."""
    precision: str = "fp32"
    """Forward passes of the world-model phases: "fp32" or "bf16" (bfloat16 autocast where the CPU has
    AVX-512 BF16 / AMX or the GPU bf16, else fp32 with one logged line; losses, weights, optimizer
    and EMA stay fp32). Stage 0 always runs fp32. Measured: docs/training.md, "Precision"."""
    seed: int = 0
    """Seed of initialisation, sampling and dropout (the run is a function of it)."""


@dataclass
class PlanningConfig:
    """How the world model serves planning (3.6, A.2.6). The CEM protocol itself (candidates, elites,
    iterations, horizon, std) is ``eval.cem.CEMConfig``, chosen by ``goinav eval --planner-preset``."""

    RETIRED: typing.ClassVar[tuple[str, ...]] = (
        "horizon",
        "candidates",
        "elites",
        "iterations",
        "init_std",
        "min_std",
    )
    """CEM fields this section held until nothing read them (``eval.cem.CEMConfig`` is the planner's
    config): a config.json written before their removal still loads, and they are dropped."""

    max_action: float = C.MAX_ACTION
    """Action bound a_max in metres (A.1.1): the predictor and corrector normalise actions by it."""
    goal_fusion: str = "online"
    """Fusion module that encodes the goal latent z_goal: "online" (A.2.6) or its "ema" copy."""
    precision: str = "fp32"
    """Forward passes while planning (observation and goal encoding, CEM rollouts): "fp32" or "bf16"
    (bfloat16 autocast where the hardware has it, else fp32 with one logged line; the CEM cost stays
    float64). A planning-time key of ``goinav eval --set``. Measured: docs/evaluation.md, "Precision"."""
    target: str = "fused"
    """The CEM ranking target (A.7, Table 23): "fused" (3.6, the paper's default), "hidden" (the aux
    head's read-out of the final latent against the goal's SSM summary) or "fused_hidden" (their
    sum). A planning-time key of ``goinav eval --set``; the last two need the aux head and the SSM."""


@dataclass
class GeoMambaConfig:
    """The whole model and its training."""

    name: str = "paper"
    """Preset the config started from ("paper", "cpu", "tiny"); recorded, not read by the model."""
    model: str = "geomamba"
    """Registered world model: "geomamba", "dino_wm" (the RGB-only baseline, A.3.3), ..."""
    dim: int = VISION_DIM
    """Latent width (384 = DINOv2-S tokens; smaller only in the tiny preset)."""
    vision: VisionConfig = field(default_factory=VisionConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    corrector: CorrectorConfig = field(default_factory=CorrectorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    aux: AuxConfig = field(default_factory=AuxConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)
    floor: FloorConfig = field(default_factory=FloorConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)

    @property
    def visual_tokens(self) -> int:
        return VISION_TOKENS // (self.vision.patch_pool**2)

    def validate(self) -> GeoMambaConfig:
        """Raise ValueError on inconsistent settings; returns self."""
        from geomamba.world_model import (  # the registry imports torch
            available_models,
            get_model_class,
            is_model_name,
        )

        if not is_model_name(self.model):
            raise ValueError(f"model={self.model!r}: expected one of {', '.join(available_models())}")
        choices = {
            "fusion.kind": (self.fusion.kind, ("cross_attention", "adaln", "concat")),
            "geometry.input": (self.geometry.input, ("local", "full_world", "full_agent")),
            "geometry.embedding": (self.geometry.embedding, ("groups", "points")),
            "geometry.queries": (self.geometry.queries, ("fps", "learned")),
            "geometry.pretrain_schedule": (self.geometry.pretrain_schedule, ("constant", "cosine")),
            "train.curriculum": (
                self.train.curriculum,
                ("two_stage", "aligned_only", "direct_variational", "ladder"),
            ),
            "vision.resize": (self.vision.resize, ("bicubic", "bilinear")),
            "planning.goal_fusion": (self.planning.goal_fusion, ("online", "ema")),
            "train.precision": (self.train.precision, PRECISIONS),
            "planning.precision": (self.planning.precision, PRECISIONS),
            "planning.target": (self.planning.target, ("fused", "fused_hidden", "hidden")),
        }
        for key, (value, allowed) in choices.items():
            if value not in allowed:
                raise ValueError(f"{key}={value!r}: expected one of {', '.join(allowed)}")
        g = self.geometry
        if g.embedding == "groups" and not (1 <= g.groups <= g.points and 1 <= g.group_size <= g.points):
            raise ValueError(f"geometry.groups={g.groups} and geometry.group_size={g.group_size} must lie in "
                             f"1..geometry.points={g.points}")  # fmt: skip
        if g.queries == "fps" and g.tokens > (g.groups if g.embedding == "groups" else g.points):
            raise ValueError(f"geometry.tokens={g.tokens} FPS-seeded queries need at least as many "
                             "groups (or points)")  # fmt: skip
        if 16 % self.vision.patch_pool:
            raise ValueError(f"vision.patch_pool={self.vision.patch_pool} must divide the 16 x 16 patch grid")
        for key, width, heads in (
            ("dim", self.dim, self.fusion.heads),
            ("predictor.dim", self.predictor.dim, self.predictor.heads),
        ):
            if width % heads:
                raise ValueError(f"{key}={width} is not divisible by {heads} heads")
        if self.target.corrected and not self.corrector.enabled:
            raise ValueError("target.corrected needs corrector.enabled (the EMA SSM corrects the target)")
        if self.aux.enabled and not self.corrector.enabled:
            raise ValueError("aux.enabled needs corrector.enabled (the aux target is the SSM hidden state)")
        if self.planning.target != "fused" and not self.aux.enabled:
            raise ValueError(f"planning.target={self.planning.target} needs aux.enabled (A.7: the aux head "
                             "reads the hidden state out of the final latent)")  # fmt: skip
        if self.predictor.window < 1 or self.train.clip_frames < 2:
            raise ValueError("predictor.window must be >= 1 and train.clip_frames >= 2")
        if self.train.average_epochs < 0:
            raise ValueError(f"train.average_epochs={self.train.average_epochs} must be >= 0")
        if not 0.0 <= self.train.reverse_fraction <= 1.0:
            raise ValueError(f"train.reverse_fraction={self.train.reverse_fraction} must be in [0, 1]")
        if self.predictor.rollout_weight < 0:
            raise ValueError("predictor.rollout_weight must be >= 0")
        f = self.floor
        if f.variance < 0 or f.covariance < 0 or f.std <= 0:
            raise ValueError(f"floor.variance={f.variance} and floor.covariance={f.covariance} must be >= 0 "
                             f"and floor.std={f.std} > 0")  # fmt: skip
        if f.active and not get_model_class(self.model).has_pooled_latent:
            raise ValueError(f"floor.* acts on a pooled fused latent (GeoMamba-WM and its ablations, "
                             f"DINO-WM + Geometry included); model={self.model} has none")  # fmt: skip
        return self

    def stages(self) -> list[dict]:
        """The curriculum as phases ``{"name", "epochs", "lr", "variational_fraction", "teacher"}`` (5.1, A.10)."""
        t = self.train

        def phase(name: str, epochs: int, lr: float, fraction: float = 0.0, teacher: bool = False) -> dict:
            return {
                "name": name,
                "epochs": epochs,
                "lr": lr,
                "variational_fraction": fraction,
                "teacher": teacher,
            }

        if t.curriculum == "two_stage":
            return [
                phase("aligned", t.stage1_epochs, t.stage1_lr),
                phase("variational", t.stage2_epochs, t.stage2_lr, t.variational_fraction, t.teacher),
            ]
        if t.curriculum == "aligned_only":
            return [phase("aligned", t.stage1_epochs, t.stage1_lr)]
        if t.curriculum == "direct_variational":
            # A.10: the variational data (the stage-2 90/10 mixture, as "variational data" means in 6.1)
            # from scratch, with the stage-1 budget and learning rate, no teacher.
            return [phase("variational", t.stage1_epochs, t.stage1_lr, t.variational_fraction)]
        return [phase(f"ladder{i}", e, t.stage1_lr, frac) for i, (e, frac) in enumerate(t.ladder)]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> GeoMambaConfig:
        """Rebuild a config from ``to_dict`` output; unknown keys raise (a config.json from a newer build),
        retired ones (a section's ``RETIRED``, from an older build) are dropped."""
        return _from_dict(cls, data).validate()


def _migrate(cls, data: dict) -> dict:
    """``data`` through the section's ``migrate`` (renamed fields of older builds), if it has one."""
    migrate = getattr(cls, "migrate", None)
    return migrate(data) if migrate is not None else data


def _from_dict(cls, data: dict):
    data = _migrate(cls, data)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names - set(getattr(cls, "RETIRED", ()))
    if unknown:
        raise ValueError(f"unknown config keys for {cls.__name__}: {sorted(unknown)}")
    kwargs = {}
    absent = getattr(cls, "ABSENT", {})
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.name in absent:
                kwargs[f.name] = absent[f.name]
            continue
        value = data[f.name]
        if dataclasses.is_dataclass(hints[f.name]):
            value = _from_dict(hints[f.name], value)
        elif f.name == "ladder":
            value = tuple(tuple(x) for x in value)
        kwargs[f.name] = value
    return cls(**kwargs)


def differing_keys(a: dict, b: dict) -> list[str]:
    """The dotted keys (``train.stage1_lr``) whose values differ between two config dicts, a key one
    of them lacks included, sorted."""

    def leaves(d: dict, prefix: str = "") -> dict:
        out: dict = {}
        for k, v in d.items():
            out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    la, lb = leaves(a), leaves(b)
    missing = object()
    return sorted(k for k in la.keys() | lb.keys() if la.get(k, missing) != lb.get(k, missing))


RUN_CONFIG = "config.json"  # a training run's config and run_info (geomamba.train writes it)
RUN_CONFIG_MAX_BYTES = 1 << 20  # a real one is a few KB; a run folder may come from another lab


def read_run_config(run_dir: str | Path) -> dict | None:
    """A training run folder's ``config.json``, checked before anything uses it (run folders travel
    between labs): a regular file (not a link), at most ``RUN_CONFIG_MAX_BYTES``, a JSON object whose
    ``config`` is an object and whose ``run_info``, when present, is one. Returns
    ``{"config": ..., "run_info": ...}`` (``run_info`` {} when absent), None when the folder has no
    config.json; raises ValueError naming the file and what is wrong."""
    path = Path(run_dir) / RUN_CONFIG
    if not path.exists() and not path.is_symlink():
        return None
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path}: not a regular file (a run folder holds its own files)")
    try:  # one bounded read: the limit holds however the file changes between a stat and a read
        with open(path, "rb") as f:
            raw = f.read(RUN_CONFIG_MAX_BYTES + 1)
        if len(raw) > RUN_CONFIG_MAX_BYTES:
            raise ValueError(f"{path}: more than {RUN_CONFIG_MAX_BYTES} bytes, more than a run config holds")
        data = json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise ValueError(f"{path}: not a goinav run config (no config object)")
    run_info = data.get("run_info", {})
    if not isinstance(run_info, dict):
        raise ValueError(f"{path}: run_info is not an object")
    return {"config": data["config"], "run_info": run_info}


def recorded_config_differences(run_dir: str | Path, cfg: GeoMambaConfig) -> list[str] | None:
    """``config_differences`` between a run folder's recorded config (``read_run_config``) and
    ``cfg``; None when the folder has no config.json. ValueError, naming the file, for one this
    build cannot read."""
    record = read_run_config(run_dir)
    if record is None:
        return None
    try:
        return config_differences(record["config"], cfg)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(
            f"{Path(run_dir) / RUN_CONFIG}: not a training config this build can read ({exc})"
        ) from None


def config_differences(saved: dict, cfg: GeoMambaConfig) -> list[str]:
    """The dotted keys where a recorded config (a run's config.json ``config``), read as this build
    reads it (``with_defaults``: fields its build did not write take their defaults), differs from
    ``cfg``; so a run written before a field existed still equals the same config today. Raises
    ValueError for a config this build cannot read (keys it does not know)."""
    read = json.loads(json.dumps(with_defaults(saved)))  # tuples as to_json writes them (lists)
    return differing_keys(read, json.loads(cfg.to_json()))


def with_defaults(data: dict) -> dict:
    """A recorded config (a checkpoint's config.json, a run.json's ``model_config``) as this build
    reads it: the fields its build did not write filled in (defaults, ``ABSENT`` values, migrations).
    Not validated, so it needs no torch (the scorer compares run parts with it). Raises ValueError
    for keys this build does not know."""
    return dataclasses.asdict(_from_dict(GeoMambaConfig, data))


def paper() -> GeoMambaConfig:
    """The paper's configuration (A.2.1-A.2.6)."""
    return GeoMambaConfig().validate()


def cpu() -> GeoMambaConfig:
    """Reduced schedule for the 2-core CPU machines.

    What it reduces, and why: the patch grid is pooled 4 x 4 -> 16 visual tokens (fusion and the
    corrector's cross-attention cost scale with the token count); the geometry encoder reads a fixed
    256 of the query's 1024 points in 32 local groups (the paper preset: 1024 in 64); the
    autoencoder's decoder is 128 wide (it is dropped after stage 0) and is pretrained for 4 epochs
    of batch 32 on all stored training queries (about 600 updates; the paper: 20 epochs) at 5e-4
    with a cosine schedule; batch 32; stage 1 runs 6 epochs and stage 2 one. The world model's
    widths, depths, heads, EMA rates and loss weights stay at the paper's values. A faster EMA
    (0.99, ``--set ema.fusion_rate=0.99 --set ema.hidden_rate=0.99``) plans better on the
    validation jobs with the ``cpu-h4`` planner for two GeoMamba-WM seeds and DINO-WM + Geometry
    and is what the README's headline rows use; it is not the default because it helps only with
    ``cpu-h4`` and rests on three runs (docs/evaluation.md, "The targets' EMA rate, by model and
    training seed"). Three times the stage-1 and twice the stage-2 epochs gives healthier h = 8
    rollouts and plans worse on the validation jobs (9.4 and 15.6 against 50.0 and 68.8), so there
    is no longer preset (docs/model.md, "A longer schedule plans worse"). Measured costs: the
    README, "Presets".
    """
    cfg = paper()
    cfg.name = "cpu"
    cfg.vision.patch_pool = 4
    cfg.geometry.points = 256
    cfg.geometry.groups = 32
    cfg.geometry.decoder_width = 128
    cfg.geometry.pretrain_epochs = 4
    cfg.geometry.pretrain_batch = 32
    cfg.geometry.pretrain_lr = 5e-4
    cfg.geometry.pretrain_schedule = "cosine"
    cfg.train.batch_size = 32
    cfg.train.stage1_epochs = 6
    cfg.train.stage2_epochs = 1
    cfg.train.ladder = ((2, 0.0), (1, 0.1), (1, 0.2), (1, 0.3))
    return cfg.validate()


def tiny() -> GeoMambaConfig:
    """Unit-test size: narrow widths, 16 visual tokens, 64 prior points, one epoch per stage."""
    cfg = paper()
    cfg.name = "tiny"
    cfg.dim = 32
    cfg.vision.patch_pool = 4
    cfg.geometry.points = 64
    cfg.geometry.groups = 16
    cfg.geometry.group_size = 8
    cfg.geometry.tokens = 4
    cfg.geometry.layers = 1
    cfg.geometry.decoder_queries = 16
    cfg.geometry.decoder_layers = 1
    cfg.geometry.pretrain_epochs = 1
    cfg.geometry.pretrain_batch = 8
    cfg.predictor.layers = 2
    cfg.predictor.dim = 32
    cfg.aux.hidden = 32
    cfg.train.batch_size = 8
    cfg.train.stage1_epochs = 1
    cfg.train.stage2_epochs = 1
    cfg.train.ladder = ((1, 0.0), (1, 0.3))
    return cfg.validate()


PRESETS: dict[str, typing.Callable[[], GeoMambaConfig]] = {"paper": paper, "cpu": cpu, "tiny": tiny}

# Each ablation row of the paper's tables as overrides on top of a preset.
ABLATIONS: dict[str, list[str]] = {
    "no_ssm": ["corrector.enabled=false", "aux.enabled=false"],  # Table 2 "No SSM" = DINO-WM + Geometry
    "ssm_no_aux": ["aux.enabled=false"],  # Table 2, Table 20 "No Aux Heads"
    "coupled_aux": ["aux.coupled=true"],  # Table 20
    "observation_only_ssm": ["corrector.observation_only=true", "aux.enabled=false"],  # Table 2
    "fusion_adaln": ["fusion.kind=adaln"],  # Table 12
    "fusion_concat": ["fusion.kind=concat"],  # Table 12
    "joint_geometry_encoder": [
        "geometry.frozen=false",
        "corrector.enabled=false",
        "aux.enabled=false",
    ],  # Table 14
    "geometry_full_world": ["geometry.input=full_world"],  # Table 16
    "geometry_full_agent": ["geometry.input=full_agent"],  # Table 16
    "no_deformability_label": ["geometry.deformable_label=false"],  # Table 18
    # the geometry encoder as read until 2026-12 (docs/model.md "Geometry encoder"): its decoder ignored Z_g
    "geometry_paper_reading": [
        "geometry.embedding=points",
        "geometry.queries=learned",
        "geometry.occupancy_weight=0",
    ],
    "noisy_inference_0.1": ["odometry.infer_radius=0.1"],  # Table 17
    "noisy_train_inference_0.1": ["odometry.train_radius=0.1", "odometry.infer_radius=0.1"],
    "noisy_inference_0.4": ["odometry.infer_radius=0.4"],
    "noisy_train_inference_0.4": ["odometry.train_radius=0.4", "odometry.infer_radius=0.4"],
    "corrected_target": ["target.corrected=true"],  # Table 28
    "aligned_only": ["train.curriculum=aligned_only"],  # Table 29
    "direct_variational": ["train.curriculum=direct_variational"],
    "from_scratch_curriculum": ["train.curriculum=ladder"],
    "reset_state_ssm": ["corrector.reset_state=true"],  # Table 25 (planning-time)
    "cem_target_fused_hidden": ["planning.target=fused_hidden"],  # Table 23 (planning-time)
    "cem_target_hidden": ["planning.target=hidden"],  # Table 23 (planning-time)
    "dino_wm": ["model=dino_wm", "corrector.enabled=false", "aux.enabled=false"],  # Table 1, A.3.3
}


def preset(name: str, overrides: typing.Sequence[str] = (), ablation: str | None = None) -> GeoMambaConfig:
    """A preset by name with an optional named ablation and ``key=value`` overrides applied in order."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]()
    if ablation is not None:
        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r}: expected one of {', '.join(ABLATIONS)}")
        cfg = apply_overrides(cfg, ABLATIONS[ablation])
    return apply_overrides(cfg, overrides)


def _parse_value(raw: str, hint, key: str):
    """``raw`` as the field's type; a ValueError names the key, the value and the type expected."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    optional = ""
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        if raw.strip().lower() in ("none", "null", ""):
            return None
        (hint,) = [a for a in args if a is not type(None)]
        optional = " or none"
    if hint is bool:
        low = raw.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{key}={raw!r}: expected a boolean (true or false){optional}")
    if hint is int or hint is float:
        try:
            return hint(raw)
        except ValueError:
            kind = "an integer" if hint is int else "a number"
            raise ValueError(f"{key}={raw!r}: expected {kind}{optional}") from None
    if hint is str:
        return raw
    try:
        value = ast.literal_eval(raw)
        return tuple(tuple(v) if isinstance(v, list | tuple) else v for v in value)
    except (ValueError, SyntaxError, TypeError) as exc:
        raise ValueError(f"{key}={raw!r}: expected a tuple such as ((5, 0.0), (5, 0.1)){optional}") from exc


def apply_overrides(cfg: GeoMambaConfig, overrides: typing.Sequence[str]) -> GeoMambaConfig:
    """Return a copy of ``cfg`` with dotted ``key=value`` overrides applied, then validated.

    Values are parsed by the type of the field: booleans accept true/false/1/0/yes/no, optional fields
    accept none. An unknown key or an unparsable value raises ValueError naming it.
    """
    cfg = GeoMambaConfig.from_dict(cfg.to_dict())  # a deep copy: the caller's config stays untouched
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"{item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        target = cfg
        for p in parts[:-1]:
            if not dataclasses.is_dataclass(target) or p not in {f.name for f in dataclasses.fields(target)}:
                raise ValueError(f"{key}: unknown config key")
            target = getattr(target, p)
        if not dataclasses.is_dataclass(target) or parts[-1] not in {
            f.name for f in dataclasses.fields(target)
        }:
            raise ValueError(f"{key}: unknown config key")
        hint = typing.get_type_hints(type(target))[parts[-1]]
        if dataclasses.is_dataclass(hint):
            raise ValueError(f"{key}: a section, not a field; set one of its fields")
        setattr(target, parts[-1], _parse_value(raw, hint, key))
    return cfg.validate()


def field_docs(cls) -> dict[str, str]:
    """Field name -> its attribute docstring (the string literal right under the field) in ``cls``."""
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def describe_fields(cls=GeoMambaConfig, prefix: str = "") -> dict[str, str]:
    """Dotted key -> help text of every field, from the fields' docstrings (for ``--set`` help)."""
    docs = field_docs(cls)
    out: dict[str, str] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out.update(describe_fields(hints[f.name], prefix + f.name + "."))
        else:
            out[prefix + f.name] = docs.get(f.name, "")
    return out
