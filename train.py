"""Training MapExpert the way MapTracker trains it: in stages, on clips, one optimiser step at a time.

Paper: "MapExpert", Appendix "Hyper-parameters" ("We follow the majority of the settings from
MapTracker"): AdamW, gradient clipping (the paper's "norm 2.0 (maximum norm is 35)" read as an L2
norm clipped at 35, mmcv's norm_type=2, max_norm=35), cosine annealing after a linear warm-up.
MapTracker's configs and `MapTracker.forward_train` give the rest (docs/references.md §1). Read
top to bottom:

1. **The stages** (config.Stage, `--set train.stages=maptracker|joint`). MapTracker trains in three:
   BEV pretraining (the vector path is not run at all; the segmentation losses train the backbone,
   the encoder and the fusion; a clip's first and last frames backpropagate into the image
   backbone), a warm-up of the vector path on the frozen BEV with a larger batch (its first steps
   without track queries), and joint fine-tuning with lr multipliers on the BEV path; in the last
   two only a clip's last frame backpropagates into the image backbone. `joint` trains everything
   from step 0 in one stage. Each stage has its own AdamW (MapTracker's stages load the weights
   only), warm-up and cosine, and its own clips (frames, span, batch).
2. **The clip** (`clip_loss`): the T frames in order, the model's State carried from frame to frame
   and detached in between (no backpropagation through time: MapTracker / StreamMapNet), Eq. 11 on
   every frame (losses.frame_loss), the clip's loss the mean over its frames.
3. **One optimiser step** (`train_step`): forward over the clips, Eq. 11's weighted sum, backward,
   clip the gradient, step.

Beside the method, read after it (training/): checkpoints, the resumable data order, stop signals,
the --minutes budget, the learning curve, DDP and the progress line, each called in one line.

Run `python train.py --help`: its first example is the main command, the README's quick start.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import math
import signal
import sys
import time
from functools import partial
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor, nn

import eval as ev
import levers
from config import PRESETS, RunConfig, Stage, make_config, print_config
from datasets import DATA_SOURCES, make_dataset
from figures import plot_curves
from losses import PARTS, LossConfig, follow_ids, frame_loss, frame_targets
from mapexpert import MapExpert
from training.checkpoint import check_out_dir, load_checkpoint, stage_of
from training.distributed import all_max, all_sum, init_distributed, wrap
from training.learning_curve import LearningCurve
from training.memory import keep_freed_memory
from training.progress import Progress, describe_plan, stage_label, trim_log
from training.run import Run, build_run, save
from training.schedule import Budget, refit
from training.signals import Interrupt, StopSignals, stop_signal
from training.stages import start_stage, upcycle, upcycle_due
from training.weights import init_from

# --------------------------------------------------------------------------- the clip


def backbone_frames(rule: str, T: int) -> set[int]:
    """The frames of a T-frame clip whose image backbone gets a gradient (MapTracker's
    backprop_backbone_ids: [0, T - 1] in BEV pretraining, [T - 1] after it); the others run it
    without building its graph, and still train everything after it through their own losses."""
    return {"all": set(range(T)), "first_last": {0, T - 1}, "last": {T - 1}}[rule]


AMP = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}   # train.amp: the forward's dtype


def clip_loss(model: MapExpert, batch, num_pos: Tensor, loss_cfg: LossConfig, stage: Stage,
              tracks: bool = True, amp: str = "none") -> tuple[Tensor, Tensor]:
    """The loss of B clips (data.Batch of T frames): the frames in order, the State carried and
    detached, Eq. 11 per frame (its cls / reg normaliser num_pos (T,)), the mean over the frames.
    stage: what runs (its vector path) and which frames train the backbone; tracks: False decodes
    every frame from the fresh queries alone (a stage's track warm-up); amp: the model's forward
    under torch.autocast in that dtype, its outputs cast back, so that the losses and the matching
    run in float32. Returns (loss, parts (PARTS,))."""
    T = batch.images.shape[1]
    grads = backbone_frames(stage.backbone_frames, T)
    state, assigned, loss, parts = None, None, 0.0, 0.0               # a clip starts without memory
    for t in range(T):
        tg = frame_targets(batch, t, model.cfg.roi)
        truth = batch.gt_seg[:, t] if model.cfg.bev_source == "oracle" else None
        extra = levers.targets(tg, model.cfg)                         # what switched-on levers read
        with torch.autocast(batch.images.device.type, dtype=AMP[amp], enabled=amp != "none"):
            out, state = model(batch.images[:, t], batch.ego2img[:, t], batch.ego2global[:, t],
                               batch.scenes, state, truth, extra, batch.sweeps(t), vector=stage.vector,
                               backbone_grad=t in grads, tracks=tracks)
        out = tree_map(lambda x: x.float() if x.is_floating_point() else x, out)
        follow = follow_ids(out.prev_index, out.query_mask, assigned)
        loss_t, parts_t, assigned = frame_loss(out, tg, follow, num_pos[t], loss_cfg)      # Eq. 11
        loss, parts = loss + loss_t / T, parts + parts_t / T
        state = detached(state)
    return loss, parts


def detached(state):
    """A copy of the model's opaque frame-to-frame State with every tensor detached, so no gradient
    flows back into earlier frames (MapTracker / StreamMapNet keep their memories detached)."""
    return tree_map(Tensor.detach, state)


def tree_map(fn, obj):
    """A copy of obj (a tensor, or dataclasses, lists, tuples and dicts of them) with fn applied to
    every tensor."""
    if isinstance(obj, Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        new = copy.copy(obj)
        for f in dataclasses.fields(obj):
            object.__setattr__(new, f.name, tree_map(fn, getattr(obj, f.name)))
        return new
    if isinstance(obj, (list, tuple)):
        return type(obj)(tree_map(fn, x) for x in obj)
    if isinstance(obj, dict):
        return {k: tree_map(fn, v) for k, v in obj.items()}
    return obj


class ClipLoss(nn.Module):
    """clip_loss as one module: DistributedDataParallel synchronises the gradients of one forward
    call per backward, so the whole clip is one forward of this wrapper."""

    def __init__(self, model: MapExpert, loss_cfg: LossConfig, amp: str = "none"):
        super().__init__()
        self.model, self.loss_cfg, self.amp = model, loss_cfg, amp

    def forward(self, batch, num_pos: Tensor, stage: Stage, tracks: bool) -> tuple[Tensor, Tensor]:
        return clip_loss(self.model, batch, num_pos, self.loss_cfg, stage, tracks, self.amp)


# --------------------------------------------------------------------------- one optimiser step


def train_step(run: Run, micro: list, stage: Stage, tracks: bool) -> tuple[Tensor, float]:
    """One optimiser step over its micro-batches (data.Batch list; DDP synchronises on the last).
    The cls / reg normaliser of each frame is the mean number of ground-truth elements per
    micro-batch over all processes, so any split of a global batch into processes and micro-batches
    gives the gradient of the whole batch (DETR's num_boxes). Returns (the loss parts (PARTS,), their
    mean over the processes; the gradient norm before clipping). A non-finite loss or gradient
    raises FloatingPointError before anything is stepped, except a gradient under fp16, whose
    GradScaler skips the step and lowers its scale (train.amp; the scaler is a no-op otherwise)."""
    counts = all_sum(torch.stack([b.gt_mask.sum((0, 2)) for b in micro]).sum(0).double().to(run.dev))
    num_pos = (counts / (run.world * len(micro))).clamp_min(1.0).float()          # (T,)
    run.optimizer.zero_grad(set_to_none=True)
    parts = torch.zeros(len(PARTS), device=run.dev)
    for m, b in enumerate(micro):
        with run.engine.no_sync() if run.world > 1 and m < len(micro) - 1 else contextlib.nullcontext():
            loss, p = run.engine(b.to(run.dev), num_pos, stage, tracks)           # forward over the clips
            run.scaler.scale(loss / len(micro)).backward()
        parts += p / len(micro)
    run.scaler.unscale_(run.optimizer)
    trained = [p for g in run.optimizer.param_groups for p in g["params"]]
    grad_norm = float(torch.nn.utils.clip_grad_norm_(trained, run.cfg.train.grad_clip))
    parts = all_sum(parts) / run.world
    if not (torch.isfinite(parts).all() and (math.isfinite(grad_norm) or run.scaler.is_enabled())):
        terms = ", ".join(f"{k}={v:.4g}" for k, v in zip(PARTS, parts.tolist(), strict=True))
        raise FloatingPointError(f"non-finite loss or gradient at step {run.step + 1} ({terms}; gradient "
                                 f"norm {grad_norm:.4g}); stopped without saving, {run.last_good()}. "
                                 f"Try a lower --set train.lr=...")
    run.scaler.step(run.optimizer)                   # optimizer.step(), unless fp16's gradient overflowed
    run.scaler.update()
    run.scheduler.step()
    return parts, grad_norm


# --------------------------------------------------------------------------- the loop


def train_loop(run: Run, limit: int | None, budget: Budget, progress: Progress, curve: LearningCurve | None,
               ck: dict | None) -> tuple[str | None, int]:
    """Optimiser steps, stage after stage, until the plan is done, the step `limit` (--steps of a
    resumed run), the deadline or a stop signal (Interrupt: Ctrl-C, SIGTERM, SIGHUP on any process
    stops every process after the same step). Checkpoints every ckpt_every steps, at each stage's
    end (kept as ckpt_stageK_NAME.pt as well) and at a stop; the learning curve when it is due.
    Returns (why it stopped before the plan's end or None, the stop signal's number or 0)."""
    tc, stages, n = run.cfg.train, run.cfg.stages, 0
    with Interrupt() as interrupt:
        while run.step < min(sum(run.plan), limit or math.inf):
            k = stage_of(run.step, run.plan)
            if k != run.stage:                                       # a stage begins (or resumes)
                start_stage(run, k, ck)
                run.engine = wrap(ClipLoss(run.model, run.cfg.loss, tc.amp), run.world)   # DDP if several
                budget.stage(k)
                progress.start_stage(k)
                if curve is not None and run.rank == 0 and run.step == run.first(k):   # begins, not resumes
                    curve.mark_stage(run.step, budget.trained(), k, stages[k].name)
                n = 0
            stage, local = stages[k], run.step - run.first(k)
            tracks = local >= stage.track_warmup * run.plan[k]
            progress.label = stage_label(k, len(stages), stage, tracks)
            micro = [next(run.loader) for _ in range(tc.accum_steps)]
            t_step = time.perf_counter()
            parts, grad_norm = train_step(run, micro, stage, tracks)
            if n == 0 and tc.compile == "on" and run.rank == 0:        # torch.compile runs in this step
                print(f"train.compile=on: step {run.step + 1} took {time.perf_counter() - t_step:.1f} s, "
                      f"compilation included", flush=True)
            run.step, n = run.step + 1, n + 1
            if upcycle_due(run):                                     # a lever: off unless train.upcycle_share
                upcycle(run, k)
                run.engine = wrap(ClipLoss(run.model, run.cfg.loss, tc.amp), run.world)
            fit = budget.new_total(local + 1, n - 1)
            if fit is not None:
                refit(run.plan, k, run.schedule, *fit, n - 1, budget, run.rank)
            flags = torch.tensor([interrupt.signum > 0, run.rank == 0 and budget.left() == 0.0,
                                  run.rank == 0 and budget.stage_left() == 0.0], device=run.dev)
            interrupted, timeout, stage_over = (bool(f) for f in all_sum(flags.float()))
            if stage_over and not timeout:                           # the stage's minutes are used up
                run.plan[k] = local + 1
            progress.add(parts, grad_norm)
            if run.step % tc.log_every == 0 or run.step in (sum(run.plan), run.first(k + 1)) or n == 1:
                progress.record(run.step, sum(run.plan), budget.left(), run.scheduler.get_last_lr()[0])
            if curve is not None:
                curve.after_step(run.model, run.step, budget, k, run.cfg.vector_trained(k), run.rank)
            stage_end = run.step == run.first(k + 1)
            if run.step % tc.ckpt_every == 0 or stage_end or interrupted or timeout or run.step == limit:
                save(run, budget.trained(), keep=stage_end and len(stages) > 1)
            if interrupted:                 # the same signal number on every process (the exit status)
                signum = int(all_max(torch.tensor([interrupt.signum], device=run.dev)))
                return f"stopped by {signal.Signals(signum).name}", signum
            if timeout:
                return f"--minutes {budget.minutes:g} used", 0
    return None, 0


def train(cfg: RunConfig, out_dir, *, steps: int | None = None, minutes: float | None = None,
          resume=None, device: str = "auto", evaluate: bool = True, fit_schedule: bool = False,
          threads: int | None = None, eval_every: str | None = None, eval_frames: int = 150,
          clock=time.perf_counter) -> dict:
    """Train (or resume) stage after stage, then evaluate on the validation scenes (rank 0).

    steps / minutes: budgets of this invocation (stop after that many more steps / minutes). A fresh
    run plans its stages over `steps`, else cfg.train.total_steps, else (paper presets without an
    explicit total) the stages' epochs; fit_schedule: fit each stage's length to its share of
    `minutes` from the speed of its steps (Budget). resume: a checkpoint to continue from exactly;
    its configuration is used, and `cfg` (when not None) must equal it. threads: torch CPU threads
    per process (None: 1 on CPU, where a second thread does not pay: docs/experiments.md, "Threads
    and processes"). eval_every: the learning curve's period, steps ("500") or minutes ("2m"), on
    `eval_frames` val frames. clock: seconds. A stop signal (training.signals.Interrupt) ends the run
    after the current step and its checkpoint, without evaluation; a second one, or one during the
    evaluation, raises KeyboardInterrupt (signals.Stopped for SIGTERM / SIGHUP) after saying what is
    on disk. Returns {"step", "loss", "checkpoint", "eval", "stopped": the stop signal's number or 0}.
    """
    out = Path(out_dir)
    ckpt_path = out / "ckpt.pt"
    check_out_dir(out)
    ck = None
    if resume is not None:                                          # every check before any write
        ck = load_checkpoint(resume, expect=cfg)
        cfg, fit_schedule = ck["config"], False
    if ckpt_path.exists() and not (resume is not None and ckpt_path.samefile(resume)):
        raise FileExistsError(f"{ckpt_path} exists: continue with --resume {ckpt_path} or use another --out")
    if (steps is not None and steps < 1) or (minutes is not None and not minutes > 0):
        raise ValueError(f"--steps must be >= 1 and --minutes > 0, got steps={steps}, minutes={minutes}")
    tc = cfg.train
    rank, world, dev = init_distributed(device)
    keep_freed_memory()                                             # training/memory.py
    torch.set_num_threads(threads or (1 if dev.type == "cpu" else torch.get_num_threads()))
    run, evaluating = None, False
    eval_cmd = f"python eval.py --ckpt {ckpt_path} --out {out / 'eval'}"
    try:
        val = make_dataset(cfg, "val").source if eval_every and rank == 0 else None
        curve = (LearningCurve(eval_every, eval_frames, partial(ev.evaluate, source=val, model_cfg=cfg.model,
                                                                log=lambda s: None), out, clock,
                                ck["train_s"] if ck else 0.0)
                 if eval_every else None)
        run = build_run(cfg, ck, ckpt_path, rank, world, dev, tc.total_steps or None)
        if rank == 0:
            out.mkdir(parents=True, exist_ok=True)
            if ck is not None:
                trim_log(out / "train.jsonl", ck["step"])
            (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
            print(f"training {cfg.preset}: {sum(p.numel() for p in run.model.parameters()):,} parameters, "
                  f"{world} process(es) on {dev}; {describe_plan(cfg, run.plan, world)}; from step {run.step}"
                  + (f", --steps {steps}" if steps else "") + (f", --minutes {minutes:g}" if minutes else ""))
        run.model.train()
        t_start = clock()
        budget = Budget(minutes, fit_schedule, clock, [s.share for s in cfg.stages])
        progress = Progress(out, rank, clock)
        why, signum = train_loop(run, run.step + steps if steps else None, budget, progress, curve, ck)
        run.loader = None                                           # stops the DataLoader workers
        if rank == 0 and curve is not None and not signum and curve.last and curve.last[0] < run.step:
            curve(run.model, run.step, budget.trained(), run.stage,       # the curve ends where training did
                  cfg.vector_trained(run.stage))
        if rank == 0:
            if why:
                print(f"{why} at step {run.step}; checkpoint {ckpt_path}; continue with: "
                      f"python train.py --resume {ckpt_path}")
            plot_curves(out / "train.jsonl", out / "loss.png", PARTS)
            print(f"trained to step {run.step} in {clock() - t_start:.0f} s; checkpoint {ckpt_path}, "
                  f"log {out / 'train.jsonl'}, curves {out / 'loss.png'}")
            if signum:
                print(f"no evaluation after a stop; evaluate it with: {eval_cmd}", flush=True)
        result = {"step": run.step, "loss": progress.last_loss, "checkpoint": str(ckpt_path), "eval": None,
                  "stopped": signum}
        if evaluate and rank == 0 and not signum:
            evaluating = True
            result["eval"] = ev.evaluate_checkpoint(ckpt_path, out / "eval", device=str(dev))
        return result
    except KeyboardInterrupt as e:                                  # Ctrl-C, signals.Stopped
        if rank == 0:
            what = (f"evaluation stopped; checkpoint {ckpt_path} is saved, evaluate it with: {eval_cmd}"
                    if evaluating else "stopped before a step ended; " + (
                        run.last_good() if run else "no checkpoint was written"))
            print(f"\n{signal.Signals(stop_signal(e)).name}: {what}", flush=True)
        raise
    finally:
        if run is not None:
            run.loader = None       # ends the DataLoader workers now, even while a traceback holds `run`
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()


# --------------------------------------------------------------------------- command line

EXIT_STOPPED = 128       # + the signal's number: stopped by it (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP)


def main(argv=None, clock=time.perf_counter) -> dict | None:
    """The command line; clock: the time source of --minutes (tests drive a fake one). Exits with
    status 1 after an error (its message names the file or setting; argparse's usage errors: 2),
    EXIT_STOPPED + N after stop signal N (SIGTERM and SIGHUP act as Ctrl-C does:
    signals.Interrupt), else returns train()'s result (docs/faults.md: every case)."""
    p = argparse.ArgumentParser(
        description="Train MapExpert on clips, in MapTracker's stages or jointly (Eq. 11 losses, track-aware "
                    "matching), then evaluate it on the validation scenes and draw the figures.",
        epilog="examples:\n"
               "  python train.py --preset toy --minutes 10 --eval-every 2.5m --init checkpoints/toy_bev.pt "
               "--out runs/toy   # the main job (CPU), from the shipped BEV\n"
               "  python train.py --preset toy --minutes 20 --out runs/scratch   # every weight fresh\n"
               "  python train.py --preset toy --minutes 20 --set train.stages=joint --out runs/joint\n"
               "  python train.py --preset toy --steps 200 --set model.use_experts=false "
               "--set model.fusion=none  # baseline\n"
               "  python train.py --resume runs/toy/ckpt.pt --steps 500          # continue exactly\n"
               "  python train.py --preset toy --print-config                    # every setting of the run\n"
               "  torchrun --nproc_per_node 2 train.py --preset toy --steps 500 --out runs/ddp\n"
               "  python train.py --preset nuscenes --data nuscenes --dataroot /data/nuscenes "
               "--version v1.0-mini\n\n"
               "Ctrl-C, SIGTERM and SIGHUP finish the step, save a checkpoint and stop (no evaluation).\n"
               "exit status: 0 done, 1 error, 128 + N stopped by signal N (130 Ctrl-C, 143 SIGTERM, "
               "129 SIGHUP); docs/faults.md",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=None, help="the preset of every section of the run (config.PRESETS): "
                   f"{sorted(PRESETS)} (default toy; on --resume the checkpoint's)")
    p.add_argument("--data", default=None, choices=DATA_SOURCES, help="data source (default: the preset's)")
    p.add_argument("--dataroot", default=None, help="dataset folder for nuscenes / av2")
    p.add_argument("--version", default=None,
                   help="nuScenes version folder, e.g. v1.0-mini (default v1.0-trainval)")
    p.add_argument("--split", default=None, choices=("original", "geo"),
                   help="real data: official scene lists or StreamMapNet's geographic split")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a field of a section (model, data, toy, train, loss, stage1, stage2, ...), "
                        "repeatable, e.g. --set train.lr=1e-3 --set stage2.batch_size=4 (--print-config "
                        "lists them)")
    p.add_argument("--steps", type=int, default=None,
                   help="train at most this many more steps (a fresh run's stages then share this many)")
    p.add_argument("--minutes", type=float, default=None,
                   help="train at most this many minutes (a fresh run fits each stage to its share of them)")
    p.add_argument("--out", default=None,
                   help="run folder (default runs/<preset>; on --resume the checkpoint's folder)")
    p.add_argument("--resume", default=None, metavar="CKPT",
                   help="continue exactly from a checkpoint (bit for bit with the same --threads)")
    p.add_argument("--init", default=None, metavar="WEIGHTS",
                   help="a new run from trained weights (checkpoints/toy_bev.pt, or a checkpoint's): the "
                        "file's parts, the rest fresh; a stage training only a BEV path it brings is skipped")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="default: auto (CUDA when there is one)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per process (default 1 on CPU: the toy model gains nothing from a "
                        "second thread, and loses 4x when another process takes a core; use both cores "
                        "with torchrun --nproc_per_node 2)")
    p.add_argument("--eval-every", default=None, metavar="N|Mm",
                   help="the learning curve: evaluate every N steps (e.g. 500) or M minutes of training "
                        "(e.g. 2m) on the first --eval-frames val frames; recorded in train.jsonl, drawn in "
                        "learning_curve.png; evaluation time is not counted in --minutes")
    p.add_argument("--eval-frames", type=int, default=150,
                   help="val frames of each learning-curve evaluation (default 150: the first 5 toy scenes)")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    p.add_argument("--print-config", action="store_true", help="print every setting of the run and exit")
    args = p.parse_args(argv)
    try:
        with StopSignals():
            result = _run(args, clock)
    except (ValueError, OSError, FloatingPointError) as e:     # OSError: FileNotFound, FileExists, ENOSPC
        sys.exit(f"error: {e}")                                # exit status 1
    except KeyboardInterrupt as e:                             # train() printed what is on disk
        sys.exit(EXIT_STOPPED + stop_signal(e))
    if result and result["stopped"]:
        sys.exit(EXIT_STOPPED + result["stopped"])
    return result


def _run(args, clock) -> dict | None:
    """main() after parsing: resolve the configuration, then train."""
    data_flags = {k: v for k, v in (("source", args.data), ("dataroot", args.dataroot),
                                    ("version", args.version), ("split", args.split)) if v is not None}
    customised = args.preset is not None or data_flags or args.sets
    explicit_total = any(s.split("=")[0].strip() in ("train.total_steps", "total_steps") for s in args.sets)
    cfg = None                                      # on --resume alone: the checkpoint's configuration
    if customised or not args.resume:
        cfg = make_config(args.preset or "toy", args.sets, **data_flags)
        if args.resume and not explicit_total:      # compared with the checkpoint's, which fixes it
            cfg.train.total_steps = load_checkpoint(args.resume)["config"].train.total_steps
        elif not args.resume and not explicit_total and args.steps:
            cfg.train.total_steps = args.steps      # a fresh --steps N run: its stages share N steps
    if args.init:                                   # a new run from trained weights (training/weights.py)
        cfg = init_from(cfg, args.init, args.resume)
    if args.print_config:
        print_config(cfg or load_checkpoint(args.resume)["config"])
        return None
    out = args.out or (str(Path(args.resume).parent) if args.resume else f"runs/{cfg.preset}")
    fit = bool(not args.resume and args.minutes and not args.steps and not explicit_total)
    return train(cfg, out, steps=args.steps, minutes=args.minutes, resume=args.resume, device=args.device,
                 evaluate=not args.no_eval, fit_schedule=fit, threads=args.threads,
                 eval_every=args.eval_every, eval_frames=args.eval_frames, clock=clock)


if __name__ == "__main__":
    main()
