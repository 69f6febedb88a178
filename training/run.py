"""A run on this process: the model, the stage plan and the stage in progress, built fresh or
restored exactly from a checkpoint, and saved.
"""
from __future__ import annotations

import math
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from config import RunConfig, Stage
from datasets import make_dataset
from mapexpert import MapExpert
from training.checkpoint import save_checkpoint, set_rng_state, stage_checkpoint
from training.compiled import compile_parts
from training.schedule import WarmupCosine
from training.weights import load_into


@dataclass
class Run:
    """A run on this process: the model, the stage plan, and the stage in progress (start_stage)."""

    cfg: RunConfig
    model: MapExpert
    plan: list[int]            # the steps of every stage (a --minutes run refits the one in progress)
    step: int                  # optimiser steps done, over all stages
    saved: int | None          # the step of the checkpoint on disk (None: none yet)
    ckpt: Path                 # where the checkpoint is written
    rank: int
    world: int
    dev: torch.device
    stage: int = -1            # the stage in progress (-1: none started yet)
    engine: nn.Module = None   # ClipLoss of the model, in DistributedDataParallel when world > 1
    optimizer: torch.optim.Optimizer = None
    scheduler: torch.optim.lr_scheduler.LambdaLR = None
    schedule: WarmupCosine = None   # the scheduler's lr factor, whose end the --minutes fit moves
    loader: object = None      # iterator over this process's micro-batches of the stage (None stops it)
    clips: dict = None         # the training clips built so far, by (clip_len, span): a stage's dataset
    scaler: torch.amp.GradScaler = None   # fp16's loss scaling (train.amp); disabled otherwise
    train_s0: float = 0.0      # training seconds of the invocations before this one (a resumed run's)

    def first(self, k: int) -> int:
        """The global step at which stage k starts."""
        return sum(self.plan[:k])

    def dataset(self, stage: Stage):
        """The training clips of a stage (its clip length and span, or the data section's), built once."""
        key = (stage.clip_len or self.cfg.data.clip_len, self.cfg.data.span if stage.span < 0 else stage.span)
        if key not in self.clips:
            self.clips[key] = make_dataset(self.cfg, "train", *key)
        return self.clips[key]

    def last_good(self) -> str:
        return (f"the last good checkpoint is {self.ckpt} (step {self.saved})" if self.saved is not None
                else "no checkpoint was written yet")


def plan_stages(stages: tuple[Stage, ...], total: int | None, clips: int, batch: int,
                copies: int) -> list[int]:
    """The steps of every stage: their shares of `total` steps, or (total None) their epochs of
    `clips` training clips (MapTracker's lengths), each stage's batch (0: `batch`) x `copies`
    (micro-batches x processes) clips a step."""
    if total is None:
        return [max(1, math.ceil(s.epochs * clips / ((s.batch_size or batch) * copies))) for s in stages]
    return [max(1, round(total * s.share / sum(s.share for s in stages))) for s in stages]


def build_run(cfg: RunConfig, ck: dict | None, ckpt: Path, rank: int, world: int, dev: torch.device,
              total: int | None) -> Run:
    """The model, the training clips and the stage plan of a run (steps of every stage: `total` split
    by the shares, or the stages' epochs of the data section's clips when total is None); with a
    checkpoint `ck`, its weights, plan, step and this process's random generators, so that the run
    continues exactly. The clips are built first: a bad data source fails before anything is written."""
    tc = cfg.train
    data = make_dataset(cfg, "train")
    clips = {(data.clip_len, data.span): data}
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed)
    random.seed(tc.seed)
    model = MapExpert(cfg.model).to(dev)
    if ck is None and tc.init:                                  # --init: the file's parts, the rest fresh
        load_into(model, tc.init)
    if tc.compile == "on":
        compile_parts(model, dev.type, log=print if rank == 0 else lambda s: None)
    scaler = torch.amp.GradScaler(dev.type, enabled=tc.amp == "fp16")
    if ck is None:
        plan = plan_stages(cfg.stages, total, len(data), tc.batch_size, tc.accum_steps * world)
        torch.manual_seed(tc.seed + 1 + rank)                   # per-process draws (router jitter)
        return Run(cfg, model, plan, 0, None, ckpt, rank, world, dev, clips=clips, scaler=scaler)
    model.load_state_dict(ck["model"])
    if ck["world_size"] != world and rank == 0:
        print(f"note: the checkpoint was written by {ck['world_size']} processes, this run has "
              f"{world}: the data order and random draws differ from an uninterrupted run")
    set_rng_state(ck["rng"][rank % len(ck["rng"])])
    scaler.load_state_dict(ck["scaler"])
    return Run(cfg, model, list(ck["plan"]), ck["step"], ck["step"], ckpt, rank, world, dev, clips=clips,
               scaler=scaler, train_s0=ck["train_s"])


def save(run: Run, trained: float, keep: bool) -> None:
    """The checkpoint after `trained` seconds of this invocation's training (keep: also a copy named
    after the stage just finished, ckpt_stageK_NAME.pt)."""
    try:
        save_checkpoint(run.ckpt, run.cfg, run.model, run.optimizer, run.scheduler, run.scaler, run.step,
                        run.plan, run.rank, run.world, run.train_s0 + trained)
        if keep and run.rank == 0:
            shutil.copyfile(run.ckpt, stage_checkpoint(run.ckpt, run.stage, run.cfg.stages[run.stage].name))
    except OSError as e:
        raise OSError(e.errno, f"{e.strerror} at step {run.step}: {run.last_good()}; "
                               f"make room, then continue with --resume") from e
    run.saved = run.step
