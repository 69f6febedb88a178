"""Training-step benchmark: steps per second of a configuration, of variants and of training stages,
side by side.

    python -m tools.bench_train                                   # the toy preset, one thread
    python -m tools.bench_train --variant base="model.use_experts=false model.fusion=none"
    python -m tools.bench_train --stages maptracker               # each of MapTracker's stages
    python -m tools.bench_train --threads 2 --steps 20

A step is what train.py does per optimiser step: the clips' forward (train.clip_loss), backward,
gradient clipping and AdamW, on the preset's batch. A stage's step is that stage's (config.Stage:
its batch, its frozen path, no vector path in BEV pretraining, the backbone's gradient from some
frames only). The clips are rendered once before timing, so the figure is the model's and not the
toy renderer's. Variants run round-robin, a few steps each per round, so a machine whose speed
drifts (other jobs) slows every variant alike; the figure is steps per second of process CPU time
(which waiting for a core does not inflate) beside wall time, and clips per CPU second.
"""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import time

import torch

from config import make_config
from datasets import make_dataset
from mapexpert import MapExpert
from train import clip_loss
from training.compiled import compile_parts
from training.memory import keep_freed_memory
from training.stages import adamw


class Variant:
    """One configuration's model in one of its stages (0-based), its optimiser and timings."""

    def __init__(self, name: str, sets: list[str], preset: str, stage: int = 0):
        self.name, self.cfg = name, make_config(preset, sets)
        self.stage = self.cfg.stages[stage]
        torch.manual_seed(self.cfg.train.seed)
        self.model = MapExpert(self.cfg.model).train()
        if self.cfg.train.compile == "on":               # compiled in the warm-up round
            compile_parts(self.model, "cpu")
        self.model.freeze(self.stage.frozen)
        self.optimizer = adamw(self.model, self.stage, self.cfg.train)
        self.batch = self.stage.batch_size or self.cfg.train.batch_size
        self.clip_len = self.stage.clip_len or self.cfg.data.clip_len
        self.cpu = self.wall = 0.0
        self.steps = 0

    def step(self, batch, num_pos: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss, _ = clip_loss(self.model, batch, num_pos, self.cfg.loss, self.stage)
        loss.backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, self.cfg.train.grad_clip)
        self.optimizer.step()


def batches(v: Variant, count: int) -> list:
    """`count` training batches of a variant's clips (its batch size and clip length), rendered and
    collated up front; the same clips for every variant of the same shape."""
    ds = make_dataset(dataclasses.replace(v.cfg, data=dataclasses.replace(v.cfg.data, span=0)), "train",
                      clip_len=v.clip_len)
    b, stride = v.batch, max(1, len(ds) // (count * v.batch))
    return [ds.collate([ds[(k * b + j) * stride % len(ds)] for j in range(b)]) for k in range(count)]


def run(variants: list[Variant], data: dict, rounds: int, log=print) -> None:
    """Round-robin: every round, each variant runs one step per batch of its shape; round 0 warms up.
    data: {(batch, clip_len): batches}."""
    for r in range(rounds + 1):
        for v in variants:
            shaped = data[v.batch, v.clip_len]
            num_pos = torch.full((v.clip_len,), float(shaped[0].gt_mask.sum(-1).float().mean()))
            c0, w0 = time.process_time(), time.perf_counter()
            for b in shaped:
                v.step(b, num_pos)
            if r:
                v.cpu += time.process_time() - c0
                v.wall += time.perf_counter() - w0
                v.steps += len(shaped)
        if r:
            log(f"  round {r}/{rounds}: " + ", ".join(f"{v.name} {v.steps / v.cpu:.3f}" for v in variants)
                + " steps/CPU-s")


def main(argv=None) -> list[Variant]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="toy", help="configuration preset (default toy)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a field for every variant (repeatable), as train.py's --set")
    p.add_argument("--variant", action="append", default=[], metavar='NAME="SETS"',
                   help="a variant beside the configuration itself: a name and space-separated "
                        "SECTION.FIELD=VALUE overrides (repeatable)")
    p.add_argument("--stages", metavar="PLAN", default=None,
                   help="also time every stage of the stage plan PLAN (e.g. maptracker), one variant each")
    p.add_argument("--steps", type=int, default=4, help="batches per round (default 4)")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds after one warm-up round (default 3)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1 or args.threads < 1:
        p.error("--steps, --rounds and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    keep_freed_memory()                      # as train.py does
    try:
        specs = [("config", [], 0)]
        for item in args.variant:
            name, eq, sets = item.partition("=")
            if not eq or not name:
                raise ValueError(f"--variant {item!r}: expected NAME=\"SECTION.FIELD=VALUE ...\"")
            specs.append((name, shlex.split(sets), 0))
        if args.stages:
            plan = make_config(args.preset, [*args.sets, f"train.stages={args.stages}"]).stages
            specs += [(f"{k + 1}:{s.name}", [f"train.stages={args.stages}"], k) for k, s in enumerate(plan)]
        variants = [Variant(name, args.sets + sets, args.preset, k) for name, sets, k in specs]
    except ValueError as e:
        p.error(str(e))
    data = {}
    for v in variants:
        if (v.batch, v.clip_len) not in data:
            data[v.batch, v.clip_len] = batches(v, args.steps)
    print(f"{args.preset}: {args.steps} batches per round, {args.threads} thread(s), {args.rounds} rounds")
    run(variants, data, args.rounds)
    base = variants[0].steps / variants[0].cpu
    for v in variants:
        rate = v.steps / v.cpu
        print(f"{v.name:12s} {rate:.3f} steps/CPU-s  {v.steps / v.wall:.3f} steps/s wall  "
              f"{1e3 * v.cpu / v.steps:7.1f} ms/step  {rate * v.batch:.2f} clips/CPU-s of {v.batch} x "
              f"{v.clip_len} frames  x{rate / base:.2f}")
    return variants


if __name__ == "__main__":
    main()
