"""Configuration of a run: every setting in one place, the named presets, and how a preset and the
command line's overrides become one RunConfig.

A run has six sections, each a dataclass with a comment per field: `model` (mapexpert.ModelConfig,
which also fixes the ROI and image size every data source uses), `data` (datasets.DataConfig: which
source, clip length, real-data paths), `toy` (datasets/toy_config.ToyConfig, the toy world's own
settings), `train` (TrainConfig: optimiser, schedule, bookkeeping), `loss` (losses.LossConfig: the
weights of Eq. 11) and `stages` (a tuple of Stage: how training is split, MapTracker's three stages
or one joint stage). PRESETS holds every preset of a run in one block; `--set SECTION.FIELD=VALUE`
overrides any field (`stage2.batch_size=6` one stage's), and `python train.py --preset toy
--print-config` prints the resolved run. A checkpoint stores the whole RunConfig, so `--resume` and
eval.py rebuild exactly the run that wrote it.

Paper: "MapExpert", Appendix "Hyper-parameters" ("We follow the majority of the settings from
MapTracker"); MapTracker's configs `plugin/configs/maptracker/*/maptracker_*_stage{1,2,3}_*.py`
(docs/references.md §1).
"""
from __future__ import annotations

import ast
import dataclasses
from dataclasses import asdict, dataclass, fields

from datasets import DataConfig
from datasets.toy_config import ToyConfig
from losses import LossConfig
from mapexpert import ModelConfig

# --------------------------------------------------------------------------- the sections of a run


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping. Sources: the paper's "Hyper-parameters" appendix and
    MapTracker's configs (docs/references.md §1); "project" = this project's choice."""

    # optimiser and schedule (paper: AdamW, grad clip, cosine with a 500-step linear warm-up)
    batch_size: int = 2            # clips per process and micro-batch (MapTracker stage 3: 2 per GPU)
    accum_steps: int = 1           # micro-batches per optimiser step (the paper needs large batches)
    lr: float = 5e-4               # AdamW peak learning rate (MapTracker)
    weight_decay: float = 0.01     # AdamW weight decay (MapTracker)
    grad_clip: float = 35.0        # max L2 norm of the gradient: the paper's "norm 2.0 (max norm 35)"
    total_steps: int = 0           # steps of the whole run, split over the stages by their shares;
                                   # 0: the stages' epochs (the paper presets); --steps N sets N
    warmup_steps: int = 500        # linear warm-up steps at the start of every stage (paper, MapTracker)
    warmup_ratio: float = 1 / 3    # lr at a stage's first step as a fraction of lr (MapTracker)
    min_lr_ratio: float = 3e-3     # cosine floor, a fraction of lr, unless the stage has its own (MapTracker)
    seed: int = 0                  # seeds parameters, data order and every random draw
    amp: str = "none"              # mixed precision of the forward: none | bf16 | fp16 (torch.autocast; fp16
                                   # with a GradScaler); the losses and the matching stay float32
    init: str = ""                 # weights to start from (train.py --init: a weights file or a checkpoint,
                                   # weights only; training/weights.py); "": from scratch
    compile: str = "off"           # torch.compile of the image backbone: off | on (training/compiled.py;
                                   # it does not pay on the toy model on a CPU, docs/benchmarks.md)
    stages: str = "joint"          # the stage plan: joint (everything trains from step 0) | maptracker
                                   # (MapTracker's BEV pretraining, frozen-BEV warm-up, joint fine-tuning)
    upcycle_share: float = 0.0     # share of the vector path's steps with a dense FFN, then experts upcycled
                                   # (model.use_experts=false to start; 0: off)
    upcycle_noise: float = 0.01    # relative noise on each expert's copy of the dense FFN at the upcycling
    # bookkeeping
    log_every: int = 10            # steps between progress lines / JSONL records
    ckpt_every: int = 500          # steps between checkpoints (one is always written at the end)
    num_workers: int = 0           # DataLoader worker processes (0: load in the training process)

    def __post_init__(self):
        for name in ("batch_size", "accum_steps", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.warmup_steps < 0 or self.num_workers < 0 or self.total_steps < 0:
            raise ValueError("TrainConfig.warmup_steps, num_workers and total_steps must be >= 0")
        if self.amp not in ("none", "bf16", "fp16"):
            raise ValueError(f"TrainConfig.amp must be none, bf16 or fp16, got {self.amp!r}")
        if self.compile not in ("off", "on"):
            raise ValueError(f"TrainConfig.compile must be off or on, got {self.compile!r}")
        if not (0 < self.warmup_ratio <= 1 and 0 <= self.min_lr_ratio <= 1):
            raise ValueError("TrainConfig.warmup_ratio must be in (0, 1] and min_lr_ratio in [0, 1]")


@dataclass
class Stage:
    """One stage of training: what runs, what trains, on which clips, for how long. MapTracker
    trains in three (stage 1 BEV pretraining, 2 warm-up with the BEV frozen, 3 joint fine-tuning);
    a joint run is one stage in which everything trains. 0 and -1 mean "the train / data section's"."""

    name: str = "joint"            # printed and recorded: bev | warmup | joint
    share: float = 1.0             # this stage's part of the run's budget (--steps, --minutes, total_steps)
    epochs: float = 0.0            # > 0: the stage's length in epochs of the training clips when the run
                                   # has no --steps / --minutes (MapTracker's epochs)
    trains: str = "all"            # all | bev | vector: the path whose parameters train (the other is
                                   # frozen, its BatchNorm statistics too: MapExpert.freeze)
    vector: bool = True            # run the vector path (queries, decoder, heads); False: the BEV and its
                                   # segmentation loss alone (MapTracker's skip_vector_head)
    batch_size: int = 0            # clips per process and micro-batch (0: train.batch_size)
    clip_len: int = 0              # frames per clip (0: data.clip_len)
    span: int = -1                 # > 0: a clip's earlier frames drawn from the `span` frames before its
                                   # last (MapTracker's sampling_span); 0: consecutive frames; -1: data.span
    backbone_frames: str = "all"   # all | first_last | last: the frames whose image backbone gets a
                                   # gradient (MapTracker's backprop_backbone_ids)
    lr_mults: tuple = ()           # ((parameter-name prefix, lr multiplier), ...): MapTracker's lr_mult
    track_warmup: float = 0.0      # share of the stage's first steps decoded without track queries (the
                                   # counterpart of MapTracker's mem_warmup_iters, docs/references.md §1)
    warmup_steps: int = -1         # linear lr warm-up at the stage's start (-1: train.warmup_steps)
    min_lr_ratio: float = -1.0     # the stage's cosine floor (-1: train.min_lr_ratio)

    def __post_init__(self):
        self.lr_mults = tuple((str(k), float(v)) for k, v in self.lr_mults)   # lists after JSON
        check_stage(self)

    @property
    def frozen(self) -> str | None:
        """The path this stage freezes (MapExpert.freeze): "vector", "bev" or None."""
        return {"all": None, "bev": "vector", "vector": "bev"}[self.trains]


def check_stage(s: Stage) -> None:
    """Stage's checks (its __post_init__): a ValueError naming the field."""
    choices = {"trains": ("all", "bev", "vector"), "backbone_frames": ("all", "first_last", "last")}
    for name, allowed in choices.items():
        if getattr(s, name) not in allowed:
            raise ValueError(f"Stage.{name} must be one of {allowed}, got {getattr(s, name)!r}")
    if not s.share > 0 or s.epochs < 0 or s.batch_size < 0 or s.clip_len < 0 or s.span < -1:
        raise ValueError(f"Stage {s.name!r}: share must be > 0, epochs, batch_size and clip_len >= 0, "
                         f"span >= -1")
    if not 0 <= s.track_warmup <= 1:
        raise ValueError(f"Stage.track_warmup must be a share in [0, 1], got {s.track_warmup}")
    if s.trains == "vector" and not s.vector:
        raise ValueError(f"Stage {s.name!r}: trains='vector' needs vector=True")


# --------------------------------------------------------------------------- presets

# MapTracker's three stages at paper scale (nuScenes old split, 8 GPUs): 18 / 4 / 48 epochs at
# 1 / 6 / 2 clips per GPU, lr_mult 0.1 on the image backbone (and 0.5 on the neck, the BEV
# transformer and the seg head in stage 3), cosine floors 5e-2 / 0.95 / 3e-3, the vector memory off
# for stage 2's first 500 of ~2,330 iterations; clips of 5 frames, the 4 earlier ones from 10. Its
# lr_mult 0.1 is for an ImageNet-pretrained ResNet-50; backbone.py's starts from scratch unless a
# user loads weights into it, so a run from scratch may want --set stage1.lr_mults=() (unmeasured).
PAPER_STAGES = {
    "joint": (Stage(epochs=70),),                # everything at once, for as long as the three stages
    "maptracker": (
        Stage("bev", share=18 / 70, epochs=18, trains="bev", vector=False, batch_size=1,
              backbone_frames="first_last", lr_mults=(("backbone.resnet", 0.1),), min_lr_ratio=5e-2),
        Stage("warmup", share=4 / 70, epochs=4, trains="vector", batch_size=6, backbone_frames="last",
              track_warmup=0.21, min_lr_ratio=0.95),
        Stage("joint", share=48 / 70, epochs=48, trains="all", batch_size=2, backbone_frames="last",
              lr_mults=(("backbone.resnet", 0.1), ("backbone.fpn", 0.5), ("encoder", 0.5), ("seg_head", 0.5)),
              min_lr_ratio=3e-3)),
}

# The toy world on a CPU, in minutes: a from-scratch ResNet-10 (no ImageNet weights, so no lr_mult
# on it), a short warm-up; the shares and batches measured in docs/experiments.md ("Training stages
# against joint").
TOY_STAGES = {
    "joint": (Stage(),),
    "maptracker": (
        Stage("bev", share=0.3, trains="bev", vector=False, backbone_frames="first_last"),
        Stage("warmup", share=0.2, trains="vector", batch_size=6, backbone_frames="last", min_lr_ratio=0.5),
        Stage("joint", share=0.5, trains="all", backbone_frames="last")),
}

_PAPER_DATA = dict(clip_len=5, span=10, augment=True)
_PAPER_TRAIN = dict(stages="maptracker")

PRESETS = {
    # 2 CPU cores in minutes: the toy world's 6 cameras of 64 x 112, a ResNet-10 of 3 stages (strides
    # 4, 8, 16) with a 2-level FPN, a 25 x 50 BEV (1.2 m cells) of 64 channels, one encoder layer; the
    # toy map is flat (ground at z = 0), so each pillar is one anchor on the ground with 4 sampling
    # points; a 3-layer decoder of width 128 with 30 fresh queries and 20 track slots (the toy world
    # has ~7 elements per frame, at most ~15); LiDAR pillars of 0.6 m with 32 channels when modality is
    # lidar or fusion. Training: small batches, a short warm-up and a higher lr for a from-scratch tiny
    # model, one data worker rendering the next clips beside the training thread; 5x MapTracker's
    # segmentation weights, since the dense BEV target trains the from-scratch backbone and encoder
    # fastest (6-minute runs: mAP 0.030 -> 0.056 and 0.042 -> 0.070 over two seeds).
    "toy": dict(
        model=dict(image_size=(64, 112), bev_h=25, bev_w=50, seg_shape=(50, 100), backbone_depth=10,
                   backbone_width=16, backbone_stages=3, fpn_levels=2, bev_dim=64, encoder_layers=1,
                   encoder_heads=4, pillar_z=(-0.5, 0.5), pillar_points=1, points_per_anchor=4,
                   encoder_ffn_dim=128, dec_dim=128, decoder_layers=3, dec_heads=4, num_queries=30,
                   max_tracks=20, expert_hidden=128, seg_dim=32, lidar_dim=32),
        data=dict(clip_len=3),
        toy=dict(),
        train=dict(batch_size=2, lr=1e-3, total_steps=3000, warmup_steps=100, log_every=10, ckpt_every=200,
                   num_workers=1),
        loss=dict(seg_weight=50.0, dice_weight=5.0),
        stages=TOY_STAGES),
    # paper scale, nuScenes: MapTracker's settings (ResNet-50, FPN 3 x 256, 2-layer BEVFormer, 60 x 30 m
    # on 50 x 100, decoder 512 x 6 layers, 100 queries of 20 points), 8 experts top-2, 5-frame clips
    "nuscenes": dict(model={}, data=dict(source="nuscenes", **_PAPER_DATA), toy={}, train=_PAPER_TRAIN,
                     loss={}, stages=PAPER_STAGES),
    # paper scale, Argoverse 2: 7 ring cameras resized to 608 x 608 (datasets.argoverse2.IMAGE_SIZE:
    # img_h = img_w = 608 in StreamMapNet's and MapTracker's AV2 configs)
    "av2": dict(model=dict(num_cams=7, image_size=(608, 608)), data=dict(source="av2", **_PAPER_DATA), toy={},
                train=_PAPER_TRAIN, loss={}, stages=PAPER_STAGES),
    # the paper's 100 x 50 m range (its Tables 1 and 3), as StreamMapNet's *_100x50 configs: the same
    # 50 x 100 BEV over 100 x 50 m (1 m cells), pillars over its point-cloud range z -3..5 m
    "nuscenes_100x50": dict(model=dict(roi=(100.0, 50.0), pillar_z=(-3.0, 5.0)),
                            data=dict(source="nuscenes", **_PAPER_DATA), toy={}, train=_PAPER_TRAIN, loss={},
                            stages=PAPER_STAGES),
    "av2_100x50": dict(model=dict(num_cams=7, image_size=(608, 608), roi=(100.0, 50.0), pillar_z=(-3.0, 5.0)),
                       data=dict(source="av2", **_PAPER_DATA), toy={}, train=_PAPER_TRAIN, loss={},
                       stages=PAPER_STAGES),
}

# Variants of the toy world (its `toy` section), chosen by name where a tool offers them
TOY_WORLDS = {
    "default": {},                                                  # what training and evaluation use
    "tiny": dict(train_scenes=4, val_scenes=2, frames_per_scene=6),  # tests, smoke runs
    "clean": dict(noise=0.0, occluders=0.0),                        # no nuisance: debugging, geometry checks
}


# --------------------------------------------------------------------------- a run


@dataclass
class RunConfig:
    """Everything a run is made of: the sections of `--set SECTION.FIELD=VALUE`."""

    preset: str
    model: ModelConfig
    data: DataConfig
    toy: ToyConfig     # the toy world's settings (used when data.source == "toy")
    train: TrainConfig
    loss: LossConfig
    stages: tuple[Stage, ...]   # the resolved stage plan (train.stages), stageN overrides applied

    def sections(self) -> dict:
        return {"model": self.model, "data": self.data, "toy": self.toy, "train": self.train,
                "loss": self.loss, **{f"stage{k + 1}": s for k, s in enumerate(self.stages)}}

    def vector_trained(self, stage: int) -> bool:
        """Has the vector path trained by the end of stage `stage` (0-based; -1: before any; >= the number
        of stages: the whole run)? Before, the model has only its BEV (MapTracker's BEV pretraining)."""
        return any(s.vector for s in self.stages[:stage + 1])

    def to_dict(self) -> dict:
        sections = {k: asdict(v) for k, v in self.sections().items() if not k.startswith("stage")}
        return {"preset": self.preset, **sections, "stages": [asdict(s) for s in self.stages]}


SECTIONS = {"model": ModelConfig, "data": DataConfig, "toy": ToyConfig, "train": TrainConfig,
            "loss": LossConfig}


def model_config(preset: str, **overrides) -> ModelConfig:
    """The ModelConfig of a preset with fields replaced by `overrides` (ValueError naming a bad one)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    names = {f.name for f in fields(ModelConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown ModelConfig field(s) {unknown}; fields: {sorted(names)}")
    return ModelConfig(**{**PRESETS[preset]["model"], **overrides})


def toy_config(world: str = "default", **overrides) -> ToyConfig:
    """A named toy world of TOY_WORLDS with field overrides."""
    if world not in TOY_WORLDS:
        raise ValueError(f"unknown toy world {world!r}; toy worlds: {sorted(TOY_WORLDS)}")
    return ToyConfig(**{**TOY_WORLDS[world], **overrides})


def make_config(preset: str, sets: list[str] = (), toy_world: str = "default", **data_fields) -> RunConfig:
    """The named preset of every section (`toy_world` for the toy section), then `data_fields` (the
    --data/--dataroot/... flags), then the `--set SECTION.FIELD=VALUE` overrides (parse_sets)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    p, sets = PRESETS[preset], parse_sets(sets)
    train = TrainConfig(**{**p["train"], **sets.pop("train")})
    if train.stages not in p["stages"]:
        raise ValueError(f"train.stages={train.stages!r}: the {preset} preset's stage plans are "
                         f"{sorted(p['stages'])}")
    plan = p["stages"][train.stages]
    extra = sorted(k for k in sets if k.startswith("stage") and int(k[5:]) > len(plan))
    if extra:
        raise ValueError(f"--set {extra[0]}.*: the {train.stages!r} plan has {len(plan)} stage(s)")
    stages = tuple(dataclasses.replace(s, **sets.get(f"stage{k + 1}", {})) for k, s in enumerate(plan))
    if not train.total_steps and not all(s.epochs > 0 for s in stages):
        raise ValueError("train.total_steps=0 plans the stages by their epochs, but a stage has none: set "
                         "train.total_steps, --steps or stageN.epochs")
    model = model_config(preset, **sets["model"])
    data = DataConfig(**{**p["data"], **data_fields, **sets["data"]})
    toy = toy_config(toy_world, **{**p["toy"], **sets["toy"]})
    if data.source == "toy" and len(toy.cameras) != model.num_cams:
        raise ValueError(f"model.num_cams={model.num_cams} but the toy world has {len(toy.cameras)} cameras "
                         f"(toy.cameras={toy.cameras})")
    return RunConfig(preset, model, data, toy, train, LossConfig(**{**p["loss"], **sets["loss"]}), stages)


# --------------------------------------------------------------------------- --set and checkpoints


def parse_sets(sets: list[str]) -> dict[str, dict]:
    """`--set SECTION.FIELD=VALUE` items -> {section: {field: value}}, each value parsed to its
    field's type (SECTION may be left out when FIELD is unique; stageN is stage N of the plan);
    a bad item raises naming it."""
    values = {section: {} for section in SECTIONS}
    for item in sets:
        key, eq, text = item.partition("=")
        section, _, name = key.strip().rpartition(".")
        stage = section.startswith("stage") and section[5:].isdigit() and int(section[5:]) >= 1
        kinds = {**SECTIONS, section: Stage} if stage else SECTIONS
        owners = [s for s, c in kinds.items() if name in {f.name for f in fields(c)}]
        if not eq or not name:
            raise ValueError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. train.lr=1e-3")
        if section and section not in kinds:
            raise ValueError(f"--set {item!r}: unknown section {section!r}; sections: {sorted(SECTIONS)}, "
                             f"stage1, stage2, ...")
        if not section:
            if len(owners) != 1:
                raise ValueError(f"--set {item!r}: field {name!r} is in {owners or 'no section'}; "
                                 f"write SECTION.{name}=... with SECTION one of {sorted(SECTIONS)}")
            section = owners[0]
        if section not in owners:
            raise ValueError(f"--set {item!r}: {kinds[section].__name__} has no field {name!r}; fields: "
                             f"{sorted(f.name for f in fields(kinds[section]))}")
        field = next(f for f in fields(kinds[section]) if f.name == name)
        values.setdefault(section, {})[name] = _parse_value(item, text, field, kinds[section])
    return values


def _parse_value(item: str, text: str, f: dataclasses.Field, cls: type):
    """A --set value as a Python literal, checked against the field's default's type."""
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text                                                   # a bare word is a string
    if isinstance(default, bool):
        value = {"true": True, "false": False}.get(str(value).lower(), value)
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, tuple):
        if isinstance(value, str):                                     # cameras=CAM_FRONT,CAM_BACK
            value = tuple(v.strip() for v in text.split(","))
        ok = isinstance(value, (tuple, list))
        value = tuple(value) if ok else value
    elif isinstance(default, str):
        ok, value = True, value if isinstance(value, str) else text
    else:
        ok = True
    if not ok:
        raise ValueError(f"--set {item!r}: {cls.__name__}.{f.name} is {type(default).__name__} "
                         f"(default {default!r}), got {text!r}")
    return value


def print_config(cfg: RunConfig) -> None:
    """The resolved run (train.py --print-config), a block per section; every line is a valid --set
    argument."""
    shown = cfg.to_dict()
    print(f"# preset {shown.pop('preset')}; every line is a valid --set argument")
    stages = shown.pop("stages")
    for section, values in [*shown.items(), *((f"stage{k + 1}", s) for k, s in enumerate(stages))]:
        print(f"# {section}")
        for k, v in values.items():
            print(f"{section}.{k}=" + (v if isinstance(v, str) else repr(v).replace(", ", ",")))


def config_from_dict(d: dict) -> RunConfig:
    """Rebuild a RunConfig from a checkpoint's dictionaries (ValueError when they do not fit)."""
    try:
        return RunConfig(d["preset"], ModelConfig(**d["model"]), DataConfig(**d["data"]),
                         ToyConfig(**d["toy"]), TrainConfig(**d["train"]), LossConfig(**d["loss"]),
                         tuple(Stage(**s) for s in d["stages"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"its configuration does not fit this code ({type(e).__name__}: {e}); "
                         f"a checkpoint of an older version must be retrained") from e


def config_differences(a: RunConfig, b: RunConfig) -> list[str]:
    """'section.field: a != b' for every field where the two runs differ."""
    da, db = a.to_dict(), b.to_dict()
    out = [f"{k}: {da[k]!r} != {db[k]!r}" for k in ("preset", "stages") if da[k] != db[k]]
    for s in ("model", "data", "toy", "train", "loss"):
        out += [f"{s}.{k}: {da[s][k]!r} != {db[s].get(k)!r}" for k in da[s] if da[s][k] != db[s].get(k)]
    return out
