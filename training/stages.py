"""A training stage set up (config.Stage; MapTracker's three stages, or one joint stage): what
trains and what is frozen, the AdamW of the stage with MapTracker's lr multipliers as parameter
groups and its own warm-up and cosine (each MapTracker stage loads the weights only, `load_from`),
and the stage's own stream of clips; and the upcycling lever, which rebuilds a stage's optimizer.
"""
from __future__ import annotations

import dataclasses

import torch

import levers
from config import Stage
from mapexpert import MapExpert
from training.data_order import stage_loader
from training.run import Run
from training.schedule import WarmupCosine


def param_groups(model: MapExpert, stage: Stage, lr: float) -> list[dict]:
    """The trainable parameters, grouped by their lr multiplier (the first of stage.lr_mults whose
    name prefix matches; 1 otherwise): MapTracker's paramwise lr_mult."""
    groups: dict[float, list] = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            mult = next((m for prefix, m in stage.lr_mults if name.startswith(prefix)), 1.0)
            groups.setdefault(mult, []).append(p)
    return [{"params": ps, "lr": lr * mult, "lr_mult": mult} for mult, ps in groups.items()]


def adamw(model: MapExpert, stage: Stage, tc) -> torch.optim.AdamW:
    """The stage's AdamW over its trainable parameters (train section tc: lr, weight decay). The fused
    kernel updates every parameter in one call: the same update as the loop over parameters, a few
    times faster on the toy model's 200 small tensors (docs/benchmarks.md, "The training step"). It
    reads each gradient in its parameter's memory layout, as autograd writes it."""
    return torch.optim.AdamW(param_groups(model, stage, tc.lr), lr=tc.lr, weight_decay=tc.weight_decay,
                             fused=True)


def start_stage(run: Run, k: int, ck: dict | None = None) -> None:
    """Stage k: what trains (the rest frozen), a fresh AdamW with the stage's lr groups and schedule
    (the checkpoint's states when resuming inside the stage), and its own stream of clips. The
    caller wraps the model for the step afterwards (its trainable parameters are known then)."""
    tc, stage = run.cfg.train, run.cfg.stages[k]
    run.stage = k
    run.model.freeze(stage.frozen)
    run.optimizer = adamw(run.model, stage, tc)
    run.schedule = WarmupCosine(tc.warmup_steps if stage.warmup_steps < 0 else stage.warmup_steps,
                                run.plan[k], tc.warmup_ratio,
                                tc.min_lr_ratio if stage.min_lr_ratio < 0 else stage.min_lr_ratio)
    run.scheduler = torch.optim.lr_scheduler.LambdaLR(run.optimizer, run.schedule)
    if ck is not None and ck["stage"] == k and ck["step"] > run.first(k):
        run.optimizer.load_state_dict(ck["optimizer"])
        run.scheduler.load_state_dict(ck["scheduler"])            # into `schedule`, its total included
    run.loader = stage_loader(run.dataset(stage), stage.batch_size or tc.batch_size, tc.accum_steps, run.rank,
                              run.world, tc.seed, run.step - run.first(k), k, tc.num_workers)


def upcycle_due(run: Run) -> bool:
    """Has the dense decoder trained for train.upcycle_share of the vector path's steps (those of the
    stages that run it: MapTracker's BEV pretraining trains no FFN)?"""
    share, vector = run.cfg.train.upcycle_share, [k for k, s in enumerate(run.cfg.stages) if s.vector]
    if not share or not vector or run.model.cfg.use_experts:
        return False
    start = run.first(vector[0])
    return share * (sum(run.plan) - start) <= run.step - start


def upcycle(run: Run, k: int) -> None:
    """Sparse upcycling (train.upcycle_share, levers/upcycling.py), in stage k: every dense FFN becomes
    experts that copy it; the stage's optimizer is rebuilt over the new parameters, each copy
    starting from its dense parameter's AdamW state (the routers afresh), the schedule where it was."""
    old, schedule = run.optimizer, run.scheduler.state_dict()
    sources = levers.upcycle(run.model, run.cfg.train.upcycle_noise)
    run.cfg = dataclasses.replace(run.cfg, model=run.model.cfg)      # checkpoints say use_experts=True
    start_stage(run, k)                                              # the caller wraps the model again
    run.scheduler.load_state_dict(schedule)
    for g, lr in zip(run.optimizer.param_groups, run.scheduler.get_last_lr(), strict=True):
        g["lr"] = lr
        for p in g["params"]:
            if sources.get(p, p) in old.state:
                run.optimizer.state[p] = {n: v.clone() for n, v in old.state[sources.get(p, p)].items()}
    if run.rank == 0:
        print(f"step {run.step}: the decoder's dense FFNs upcycled, {run.cfg.model.num_experts} experts each",
              flush=True)
