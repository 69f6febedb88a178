"""Ship a trained toy model: its weights files and their card, all written by this command.

    python -m tools.ship --stage runs/long_staged "python train.py ..." f0b5098 \
                         --stage runs/long_b "torchrun ... --init runs/long_staged/ckpt.pt" abc1234

    python -m tools.ship --after checkpoints \
                         --stage runs/long_c "torchrun ... --init checkpoints/toy.pt" 0123abc

The last --stage's checkpoint is the model. With --after, the stages went on from a model shipped
before (the first --stage's --init): its card's stages and its curve come first, so a later sitting
adds a stage without the run folders of the earlier ones. Writes into --out (default checkpoints/):

- `toy.pt`: the whole model (training/weights.py: weights and RunConfig, no optimiser), in float16
  when the float16 model evaluates as the float32 one within FLOAT16_MAP_TOL on the first
  FLOAT16_FRAMES val frames (else float32);
- `toy_bev.pt`: its BEV path alone (backbone, encoder, fusion, seg head), for `train.py --init`;
- `curve.jsonl` and `learning_curve.png`: the learning curves of the stages, one after the other;
- `card.json` and `README.md`, the card: how it was trained (each stage's command, commit, steps,
  processes, minutes, CPU-hours), what it scores on all the val frames (mAP, cmAP, MapTracker's
  C-mAP, AP per class and threshold, the segmentation's IoU), the figures on the first
  CHECK_FRAMES frames that tests/test_shipped.py checks again, and the sha256 of each file.

A stage is a run folder (its train.jsonl, config.json and ckpt.pt), the command that trained it and
the commit of its code. CPU-hours are training seconds x processes (one thread each).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import subprocess
import sys
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import torch

import eval as ev
from datasets import make_dataset
from figures import plot_learning_curves
from training.checkpoint import load_checkpoint, load_model
from training.weights import bev_parts, write_weights

FLOAT16_FRAMES = 150      # val frames of the float16 check
FLOAT16_MAP_TOL = 0.005   # float16 storage is kept when its mAP there is within this of float32's
CHECK_FRAMES = 30         # val frames whose figures the card records for tests/test_shipped.py
CHECK_TOL = 0.005         # their tolerance there (another CPU rounds float32 otherwise)
USE = ["python eval.py --ckpt checkpoints/toy.pt --out runs/shipped   # its scores and figures",
       "python -m tools.animate --ckpt checkpoints/toy.pt --out runs/shipped/scene.gif",
       "python train.py --preset toy --init checkpoints/toy_bev.pt --minutes 10   # from its BEV path"]


@dataclass(frozen=True)
class Shipped:
    """What a model shipped before brings to the card of one trained on from it (--after)."""
    stages: tuple = ()      # its card's stage rows, in order
    curve: tuple = ()       # its curve.jsonl records

    @staticmethod
    def read(folder: Path) -> Shipped:
        card = json.loads((folder / "card.json").read_text())
        lines = (folder / "curve.jsonl").read_text().splitlines()
        return Shipped(tuple(card["stages"]), tuple(json.loads(x) for x in lines if x.strip()))


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def scores(model, cfg, frames: int | None) -> dict:
    """eval.evaluate of a model on the first `frames` val frames (None: all), no figures."""
    source = make_dataset(cfg, "val").source
    return ev.evaluate(model, source, cfg.model, max_frames=frames, num_figures=0,
                       log=lambda line: None)


def summary(m: dict) -> dict:
    """The figures the card keeps of an evaluation."""
    keep = ("mAP", "cmAP", "C-mAP", "AP", "cAP", "C-AP", "seg_iou", "num_frames", "thresholds")
    return {k: m[k] for k in keep if k in m}


def merged_curve(stages: list[Path], path: Path, before: Shipped = Shipped()) -> list[dict]:
    """The "curve" and "stage_start" records of the stages' train.jsonl, one after the other and after
    the curve of the model shipped before: a run's training seconds go on from the end of the one
    before, its sittings and training stages numbered on."""
    out, offset = list(before.curve), sum(r["minutes"] * 60 for r in before.stages)
    number = sum("stage_start" in r for r in out)
    for k, run in enumerate(stages, len(before.stages) + 1):
        for line in (run / "train.jsonl").read_text().splitlines():
            r = json.loads(line) if line.strip() else {}
            if "stage_start" in r:
                number += 1
                r["stage_start"] = {**r["stage_start"], "stage": number}
            if "stage_start" in r or "curve" in r:
                out.append({**r, "train_s": offset + r["train_s"], "sitting": k})
        offset += load_checkpoint(run / "ckpt.pt")["train_s"]
    path.write_text("".join(json.dumps(r) + "\n" for r in out))
    return out


def stage_rows(stages: list[tuple[Path, str, str]], before: Shipped = Shipped()) -> list[dict]:
    rows = list(before.stages)
    for run, command, commit in stages:
        ck = load_checkpoint(run / "ckpt.pt")
        world = ck["world_size"]
        tc, plan = ck["config"].train, zip(ck["config"].stages, ck["plan"], strict=True)
        rows.append({"run": run.name, "command": command, "commit": commit, "steps": ck["step"],
                     "plan": [f"{s.name} {n}" for s, n in plan], "processes": world,
                     "minutes": ck["train_s"] / 60, "cpu_hours": ck["train_s"] * world / 3600,
                     "clips_per_step": tc.batch_size * tc.accum_steps * world})
    return rows


def card_text(card: dict) -> str:
    """The card, README.md, from card.json's content."""
    m, f16, chk = card["all_frames"], card["float16"], card["check"]
    thr = [str(t) for t in m["thresholds"]]
    lines = ["# The shipped toy model", "",
             "MapExpert trained on this repository's toy world (`python train.py --preset toy`), shipped so",
             "that a run, a figure or a lesson can start from a model that has learned the world. Written by",
             f"`{card['made_by']}` at commit {card['ship_commit']} on {card['date']}; nothing here is",
             "edited by hand.", "",
             "| file | what it holds | storage | bytes | sha256 |", "|---|---|---|---:|---|"]
    for f in card["files"]:
        lines.append(f"| `{f['name']}` | {f['holds']} | {f['storage']} | {f['bytes']:,} | `{f['sha256']}` |")
    lines += ["", "```bash", *USE, "```", "", "## How it was trained", "",
              "| stage | command | commit | steps | clips a step | processes | minutes | CPU-hours |",
              "|---|---|---|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(card["stages"], 1):
        lines.append(f"| {k}: `{r['run']}` ({', '.join(r['plan'])}) | `{r['command']}` | {r['commit']} | "
                     f"{r['steps']:,} | {r['clips_per_step']} | {r['processes']} | {r['minutes']:.0f} | "
                     f"{r['cpu_hours']:.1f} |")
    total = sum(r["cpu_hours"] for r in card["stages"])
    steps = sum(r["steps"] for r in card["stages"])
    lines += ["", f"In all {steps:,} steps and {total:.1f} CPU-hours (training seconds x processes, one",
              "thread each; the evaluations of the curve not counted).",
              "A stage after the first starts from the weights of the one before (`train.py --init`: a fresh",
              "optimiser, schedule and data order), as MapTracker's stages load the weights of the one",
              "before.",
              "", "![The learning curve over the stages](learning_curve.png)", "",
              f"## What it scores ({m['num_frames']} val frames, the toy world's whole val split)", "",
              f"mAP **{m['mAP']:.3f}**, cmAP {m['cmAP']:.3f}, MapTracker's C-mAP {m['C-mAP']:.3f}, the "
              f"tracks carried over whole scenes of {card['scene_frames']} frames;",
              f"segmentation mIoU {m['seg_iou']['mIoU']:.3f}.", ""]
    for key in ("AP", "cAP", "C-AP"):
        lines += [f"| {key} | " + " | ".join(f"@{t} m" for t in thr) + " | mean |",
                  "|---|" + "---:|" * (len(thr) + 1)]
        for name, row in m[key].items():
            cells = " | ".join(f"{row[t]:.3f}" for t in thr)
            lines.append(f"| {name} | {cells} | {row['mean']:.3f} |")
        lines.append("")
    lines += ["| seg IoU | " + " | ".join(m["seg_iou"]) + " |", "|---|" + "---:|" * len(m["seg_iou"]),
              "| | " + " | ".join(f"{v:.3f}" for v in m["seg_iou"].values()) + " |", "",
              "## Checks", "",
              f"- float16 storage: on the first {f16['frames']} val frames the float32 model scores mAP "
              f"{f16['float32_mAP']:.4f}, the one rebuilt from float16 {f16['float16_mAP']:.4f} (float16 is",
              f"  kept when within {f16['tolerance']}: {'kept' if f16['kept'] else 'not kept'}).",
              f"- `tests/test_shipped.py` evaluates `toy.pt` on the first {chk['frames']} val frames and",
              f"  expects mAP {chk['figures']['mAP']:.4f}, cmAP {chk['figures']['cmAP']:.4f} within "
              f"{chk['tolerance']}, and the sha256 above.", ""]
    return "\n".join(lines)


def ship(stages: list[tuple[Path, str, str]], out: Path, made_by: str, before: Shipped = Shipped()) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    final = stages[-1][0] / "ckpt.pt"
    model, ck = load_model(final)
    cfg = ck["config"]
    torch.manual_seed(0)
    base = summary(scores(model, cfg, FLOAT16_FRAMES))
    written = write_weights(out / "toy.pt", cfg, model, ["model"], True, ck["step"], ck["last_stage"])
    half, _ = load_model(out / "toy.pt")
    half_m = summary(scores(half, cfg, FLOAT16_FRAMES))
    kept = abs(half_m["mAP"] - base["mAP"]) <= FLOAT16_MAP_TOL
    if not kept:
        written = write_weights(out / "toy.pt", cfg, model, ["model"], False, ck["step"], ck["last_stage"])
    write_weights(out / "toy_bev.pt", cfg, model, bev_parts(model), kept, ck["step"], ck["last_stage"])
    shipped = half if kept else model               # what toy.pt holds (float32: the model itself)
    check = summary(scores(shipped, cfg, CHECK_FRAMES))
    everything = summary(scores(shipped, cfg, None))
    merged_curve([s[0] for s in stages], out / "curve.jsonl", before)
    plot_learning_curves({"": out / "curve.jsonl"}, out / "learning_curve.png")
    storage = "float16" if kept else "float32"
    files = [{"name": "toy.pt", "holds": "the whole model: weights, RunConfig, steps", "storage": storage},
             {"name": "toy_bev.pt", "holds": f"its BEV path ({', '.join(bev_parts(model))})",
              "storage": storage},
             {"name": "curve.jsonl", "holds": "the learning curve's evaluations, stage after stage",
              "storage": "text"},
             {"name": "learning_curve.png", "holds": "the learning curve drawn", "storage": "PNG"}]
    for f in files:
        f |= {"bytes": (out / f["name"]).stat().st_size, "sha256": sha256(out / f["name"])}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    scene_frames = sorted({n for _, n in make_dataset(cfg, "val").source.scenes()})
    card = {"made_by": made_by, "ship_commit": commit or "unknown", "date": date.today().isoformat(),
            "scene_frames": "/".join(map(str, scene_frames)), "files": files,
            "stages": stage_rows(stages, before), "all_frames": everything,
            "float16": {"frames": FLOAT16_FRAMES, "float32_mAP": base["mAP"], "float16_mAP": half_m["mAP"],
                        "tolerance": FLOAT16_MAP_TOL, "kept": kept},
            "check": {"frames": CHECK_FRAMES, "tolerance": CHECK_TOL, "figures": check},
            "parameters": sum(t.numel() for t in written["model"].values())}
    (out / "card.json").write_text(json.dumps(card, indent=1) + "\n")
    (out / "README.md").write_text(card_text(card) + "\n")
    return card


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m tools.ship", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage", nargs=3, action="append", required=True,
                   metavar=("RUN", "COMMAND", "COMMIT"),
                   help="a training stage: its run folder, the command that trained it, its code's commit "
                        "(repeat, in order; the last one's checkpoint is shipped)")
    p.add_argument("--after", type=Path, metavar="DIR",
                   help="a shipped model's folder (its card.json and curve.jsonl) that the first --stage "
                        "went on from: its stages and curve come first (may be --out: read before writing)")
    p.add_argument("--out", type=Path, default=Path("checkpoints"),
                   help="where to write (default checkpoints/)")
    args = p.parse_args(argv)
    stages = [(Path(run), command, commit) for run, command, commit in args.stage]
    for run, _, _ in stages:
        if not (run / "ckpt.pt").is_file() or not (run / "train.jsonl").is_file():
            p.error(f"--stage {run}: no ckpt.pt and train.jsonl there")
    before = Shipped()
    if args.after is not None:
        try:
            before = Shipped.read(args.after)
        except (OSError, ValueError, KeyError) as e:
            p.error(f"--after {args.after}: not a shipped model's card.json and curve.jsonl ({e})")
    torch.set_num_threads(1)
    made_by = shlex.join(["python", "-m", "tools.ship", *(sys.argv[1:] if argv is None else argv)])
    card = ship(stages, args.out, made_by, before)
    m = card["all_frames"]
    print(f"wrote {args.out}: toy.pt, toy_bev.pt, card.json, README.md; mAP {m['mAP']:.4f} on "
          f"{m['num_frames']} val frames")
    return card


if __name__ == "__main__":
    main()
