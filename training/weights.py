"""Weights files: a trained model's parameters without its optimiser, to start a new run from
(`train.py --init PATH`) or to evaluate (`eval.py --ckpt PATH`).

MapTracker's stages load the weights of the stage before (its `load_from`), and its stage 1 starts
from an ImageNet ResNet-50; the toy world has no ImageNet, so this repository ships a toy model of
its own (checkpoints/README.md): `toy.pt`, the whole model, and `toy_bev.pt`, its BEV path alone
(backbone, encoder, fusion, seg head: MapExpert.paths()["bev"]). A weights file holds the run's
configuration, the names of the parts it carries and their tensors (float16 where that evaluates
the same: checkpoints/README.md states the tolerance), the steps trained and the last stage.
training/checkpoint.py reads it back (read_weights, load_model).

`--init` loads weights only: the run is new (its own optimiser, schedule and data order, its own
configuration), the parts in the file take the file's tensors, every other parameter starts as a
fresh model of the run's seed would. A file whose tensor names or shapes do not fit the model is
refused, naming the first tensor that does not fit. A train.py checkpoint (with an optimiser state)
is read the same way, for its weights alone. A run whose BEV path comes trained from the file skips
the leading stages that would train the BEV path alone (MapTracker's BEV pretraining).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from config import RunConfig
from mapexpert import MapExpert
from training.checkpoint import WEIGHTS_FORMAT, read_weights


def part_of(name: str, parts: list[str]) -> bool:
    """Does the tensor `name` (a state_dict key) belong to one of the parts (module names; "model": all)?"""
    return "model" in parts or any(name == p or name.startswith(p + ".") for p in parts)


def bev_parts(model: MapExpert) -> list[str]:
    """The attribute names of the model's BEV path (MapExpert.paths()["bev"])."""
    modules = {id(m) for m in model.paths()["bev"]}
    return [name for name, m in model.named_children() if id(m) in modules]


def write_weights(path, cfg: RunConfig, model: MapExpert, parts: list[str], half: bool, step: int,
                  last_stage: int) -> dict:
    """Write the parts' tensors of a model ("model": all of it) with its configuration, the steps it
    trained and the stage of the last one; half: floating tensors stored as float16. Returns the
    file's dict."""
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().clone()
             for k, v in model.state_dict().items() if part_of(k, parts)}
    out = {"format": WEIGHTS_FORMAT, "config": cfg.to_dict(), "parts": list(parts), "model": state,
           "step": step, "last_stage": last_stage}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, path)
    return out


def load_into(model: MapExpert, path) -> list[str]:
    """--init: the file's tensors into the model (the rest of the model untouched); returns the file's
    parts. ValueError naming the first tensor whose name or shape does not fit the model."""
    w = read_weights(path)
    own = model.state_dict()
    for name, t in w["model"].items():
        if name not in own:
            raise ValueError(f"--init {path}: the file's tensor {name} {tuple(t.shape)} is not in this model")
        if own[name].shape != t.shape:
            raise ValueError(f"--init {path}: tensor {name} is {tuple(t.shape)} in the file, "
                             f"{tuple(own[name].shape)} in this model (another model configuration?)")
    missing = [k for k in own if part_of(k, w["parts"]) and k not in w["model"]]
    if missing:
        raise ValueError(f"--init {path}: the file names the parts {w['parts']} but lacks their tensor "
                         f"{missing[0]}")
    with torch.no_grad():
        for name, t in w["model"].items():
            own[name].copy_(t)
    return w["parts"]


def without_trained_stages(cfg: RunConfig, path) -> tuple[RunConfig, list[str]]:
    """The run's stage plan less its leading stages that train the BEV path alone, when the file
    brings that path trained; returns (the configuration, the names of the stages dropped)."""
    parts = read_weights(path)["parts"]
    trained = "model" in parts or set(bev_parts(MapExpert(cfg.model))) <= set(parts)
    k = 0
    while trained and k < len(cfg.stages) - 1 and not cfg.stages[k].vector:
        k += 1
    return dataclasses.replace(cfg, stages=cfg.stages[k:]), [s.name for s in cfg.stages[:k]]


def init_from(cfg: RunConfig, path, resume) -> RunConfig:
    """train.py --init PATH: the run's configuration records the file and drops the stages its BEV
    path makes needless (said on the console). ValueError with --resume (which brings its own)."""
    if resume:
        raise ValueError("--init starts a new run from weights, --resume continues one: give one of them")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init=str(path)))
    cfg, skipped = without_trained_stages(cfg, path)
    if skipped:
        print(f"--init {path}: the BEV path comes trained, so stage(s) {skipped} are skipped")
    return cfg
