"""Checkpoints: what a run saves, and how train.py (--resume) and eval.py read it back.

A checkpoint holds the model's weights, the whole run configuration (config.RunConfig), the step,
the stage plan (the steps of every training stage, as fitted so far), the optimiser and schedule
states of the stage in progress and every process's random generators, so `--resume` continues
exactly where a run stopped, across a stage boundary too. It is written atomically: a crash while
saving leaves the previous checkpoint whole. (What else makes a stopped run resumable: the data
order, training/data_order.py; the stop signals, training/signals.py.)
"""
from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from config import RunConfig, config_differences, config_from_dict
from mapexpert import MapExpert


def rng_state() -> dict:
    """This process's random generators (torch, CUDA, numpy, Python), as plain tensors and tuples."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss),
            "python": random.getstate()}


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    if s["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    kind, keys, pos, has_gauss, gauss = s["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(s["python"])


CKPT_FORMAT = "mapexpert-train-2"
CKPT_KEYS = ("format", "config", "model", "optimizer", "scheduler", "scaler", "step", "train_s", "plan",
             "rng", "world_size")


def stage_of(step: int, plan: list[int]) -> int:
    """The stage that step `step + 1` belongs to (len(plan) once every stage is done), for a plan of
    steps per stage: the steps done so far decide where a run is."""
    done = 0
    for k, n in enumerate(plan):
        done += n
        if step < done:
            return k
    return len(plan)


def stage_checkpoint(path: Path, stage: int, name: str) -> Path:
    """The copy of the checkpoint kept at the end of stage `stage` (0-based), beside `path`."""
    return path.with_name(f"{path.stem}_stage{stage + 1}_{name}{path.suffix}")


def check_out_dir(out: Path) -> None:
    """A run folder must be (or be creatable as) a folder this process can write: checked before any
    work, creating nothing (root passes os.access everywhere but a read-only file system)."""
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir():
        raise NotADirectoryError(f"--out {out}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(f"--out {out}: cannot write in {existing} (permission denied or read-only)")


def save_checkpoint(path: Path, cfg: RunConfig, model: nn.Module, optimizer, scheduler, scaler, step: int,
                    plan: list[int], rank: int, world: int, train_s: float) -> None:
    """Every process's RNG state to rank 0, which writes atomically: a temporary file beside `path`,
    flushed to disk, then renamed over it (a crash leaves the previous checkpoint whole). A failed
    write (disk full, ...) removes the temporary file and raises OSError naming `path`.
    plan: the steps of every stage; optimizer, scheduler: the stage in progress; scaler: fp16's
    GradScaler (train.amp; its state is empty when disabled); train_s: the seconds of training up
    to `step`, over every invocation (the learning curve's time axis goes on from it)."""
    rngs = [None] * world
    if world > 1:
        dist.all_gather_object(rngs, rng_state())
    else:
        rngs = [rng_state()]
    if rank != 0:
        return
    ckpt = {"format": CKPT_FORMAT, "config": cfg.to_dict(), "model": model.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict(), "step": step, "train_s": train_s,
            "plan": list(plan), "rng": rngs, "world_size": world}
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(ckpt, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:                  # disk full, folder gone or read-only, a second Ctrl-C
        tmp.unlink(missing_ok=True)
        if not isinstance(e, (OSError, RuntimeError)):
            raise
        cause = e if isinstance(e, OSError) else e.__context__     # torch.save wraps a failed write
        why = cause.strerror if isinstance(cause, OSError) and cause.strerror else str(e).splitlines()[0]
        raise OSError(getattr(cause, "errno", None), f"cannot write checkpoint {path} ({why}); "
                                                     f"{path.name} on disk is unchanged") from e


def load_checkpoint(path, expect: RunConfig | None = None) -> dict:
    """Read and check a checkpoint written by train.py; nothing on disk is changed.

    Returns the checkpoint dict (keys CKPT_KEYS) with "config" as the RunConfig it was trained with,
    "stage", the index of the stage in progress (stage_of; len(plan) when training is over), and
    "last_stage", the stage of the last step done (-1 before the first).
    expect: when given, a run configuration the checkpoint must equal (resuming), else ValueError
    listing the differing fields. FileNotFoundError / ValueError name the path and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                      # truncated, not a torch file, unpickling refused, ...
        raise ValueError(f"checkpoint {path}: cannot be read, the file is corrupt or not a checkpoint "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        older = isinstance(ckpt, dict) and str(ckpt.get("format", "")).startswith("mapexpert-train-")
        why = f" (it is {ckpt['format']}, of an older version: retrain with this code)" if older else ""
        raise ValueError(f"checkpoint {path}: not a {CKPT_FORMAT} checkpoint written by train.py{why}")
    missing = [k for k in CKPT_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {path}: incomplete, missing {missing}")
    try:
        ckpt["config"] = config_from_dict(ckpt["config"])
    except ValueError as e:
        raise ValueError(f"checkpoint {path}: {e}") from e
    ckpt["stage"] = stage_of(ckpt["step"], ckpt["plan"])
    ckpt["last_stage"] = stage_of(ckpt["step"] - 1, ckpt["plan"]) if ckpt["step"] else -1
    if expect is not None:
        diff = config_differences(ckpt["config"], expect)
        if ckpt["config"].train.upcycle_share:        # the run itself switched its decoder to experts
            diff = [d for d in diff if not d.startswith("model.use_experts:")]
        if diff:
            raise ValueError(f"checkpoint {path} is from another configuration (checkpoint != requested): "
                             + "; ".join(diff))
    return ckpt


WEIGHTS_FORMAT = "mapexpert-weights-1"   # a model's weights alone (training/weights.py writes them)


def read_weights(path) -> dict:
    """The weights of a weights file (training/weights.py) or of a train.py checkpoint, without any
    optimiser state: {"config": RunConfig, "parts": the parts it holds ("model": all), "model": the
    tensors in float32, "step": the steps trained, "last_stage": the stage of the last one (as
    load_checkpoint's)}. FileNotFoundError / ValueError name the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        f = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                      # truncated, not a torch file, unpickling refused, ...
        raise ValueError(f"{path}: cannot be read, the file is corrupt or not a checkpoint "
                         f"({type(e).__name__})") from e
    kind = f.get("format") if isinstance(f, dict) else None
    if kind == CKPT_FORMAT:
        ck = load_checkpoint(path)
        return {"config": ck["config"], "parts": ["model"], "model": ck["model"], "step": ck["step"],
                "last_stage": ck["last_stage"]}
    if kind != WEIGHTS_FORMAT or any(k not in f for k in ("config", "parts", "model", "step", "last_stage")):
        raise ValueError(f"{path}: neither a train.py checkpoint ({CKPT_FORMAT}) nor a weights file "
                         f"({WEIGHTS_FORMAT})")
    try:
        cfg = config_from_dict(f["config"])
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    state = {k: v.float() if v.is_floating_point() else v for k, v in f["model"].items()}
    return {"config": cfg, "parts": list(f["parts"]), "model": state, "step": f["step"],
            "last_stage": f["last_stage"]}


def load_model(path, device="cpu") -> tuple[nn.Module, dict]:
    """The MapExpert of a train.py checkpoint or of a whole-model weights file, in eval mode on
    `device`, and what describes it: {"config", "step", "last_stage"} (load_checkpoint's keys)."""
    w = read_weights(path)
    if "model" not in w["parts"]:
        raise ValueError(f"{path}: holds only {w['parts']}, not a whole model (start a run from it with "
                         f"train.py --init)")
    model = MapExpert(w["config"].model)
    try:
        model.load_state_dict(w["model"])
    except RuntimeError as e:
        raise ValueError(f"checkpoint {path}: its weights do not fit the model of its own configuration "
                         f"({str(e).splitlines()[0]})") from e
    return model.to(device).eval(), {k: w[k] for k in ("config", "step", "last_stage")}
