"""The reference training step that the step's speed rewrites are checked against.

The rewrites of the training step (the deformable sampling's layout, the channels-last backbone,
the batched matching, the fused AdamW, the heap settings) change no number beyond float32 rounding.
`tests/test_step_reference.py` checks that: on a fixed batch, each case's losses, outputs and every
parameter's gradient must equal what the code before the rewrites computed, which this module
wrote into `tests/data/step_reference.json` (from that code's checkout: its `--write` run records
the commit). Each tensor is kept as a fingerprint: its sum, its sum of absolute values and its dot
product with fixed random numbers, which any change of one entry moves.

    python -m tests.step_reference --write tests/data/step_reference.json   # only when a change means
                                                                            # to move the numbers
Two cases: the toy preset's joint step, and the nuScenes preset shrunk in size but not in structure
(ResNet-50, a 3-level FPN, a 2-layer encoder of 4-anchor pillars, a 6-layer decoder with 8 experts)
in the joint stage of MapTracker's plan (the backbone's gradient from the last frame only).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

REFERENCE = REPO / "tests" / "data" / "step_reference.json"
CASES = {   # name: (preset, --set overrides, the stage of its plan (0-based))
    "toy": ("toy", ["train.stages=joint"], 0),
    "paper": ("nuscenes", ["data.source=toy", "data.clip_len=2", "data.span=0", "data.augment=false",
                           "model.image_size=(64,96)", "model.bev_h=10", "model.bev_w=20",
                           "model.seg_shape=(20,40)", "model.backbone_width=8", "model.bev_dim=32",
                           "model.encoder_ffn_dim=64", "model.dec_dim=64", "model.num_queries=12",
                           "model.max_tracks=8", "model.expert_hidden=64", "model.seg_dim=16",
                           "toy.supersample=1", "train.total_steps=10"], 2),
}


def fingerprint(t: torch.Tensor, seed: int) -> list[float]:
    """[sum, sum of |t|, dot with N(0, 1) numbers drawn from `seed`] of a tensor, in float64."""
    t = t.detach().double()
    r = torch.randn(t.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return [float(t.sum()), float(t.abs().sum()), float((t * r).sum())]


def step(case: str) -> dict:
    """One training step's forward and backward (train.clip_loss) of a case on its fixed batch:
    {"parts": Eq. 11's terms, "outputs": fingerprints of the last frame's outputs, "grads": a
    fingerprint per parameter}."""
    from config import make_config
    from datasets import make_dataset
    from mapexpert import MapExpert
    from train import clip_loss
    preset, sets, k = CASES[case]
    cfg = make_config(preset, sets)
    stage = cfg.stages[k]
    clip_len = stage.clip_len or cfg.data.clip_len
    ds = make_dataset(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, span=0)), "train",
                      clip_len=clip_len)
    batch = ds.collate([ds[i * (len(ds) // 2)] for i in range(2)])
    num_pos = torch.full((clip_len,), float(batch.gt_mask.sum(-1).float().mean()))
    torch.manual_seed(0)
    model = MapExpert(cfg.model).train()
    model.freeze(stage.frozen)
    seen = []
    model.register_forward_hook(lambda m, i, o: seen.append(o[0]))
    torch.manual_seed(1)                                # the router jitter and the track pose noise
    loss, parts = clip_loss(model, batch, num_pos, cfg.loss, stage)
    loss.backward()
    last = seen[-1]
    outputs = {"seg": last.seg, "bev": last.bev}
    for i, layer in enumerate(last.layers):
        outputs |= {f"layer{i}.{key}": layer[key] for key in ("logits", "points")}
    if last.slice is not None:
        outputs |= {f"slice.{key}": last.slice[key] for key in ("logits", "points")}
    return {"parts": parts.tolist(),
            "outputs": {n: fingerprint(t, i) for i, (n, t) in enumerate(sorted(outputs.items()))},
            "grads": {n: fingerprint(p.grad, i) for i, (n, p) in enumerate(model.named_parameters())
                      if p.grad is not None}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--write", metavar="JSON", required=True, help="where to write the reference")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    ref = {"commit": commit, "torch": torch.__version__, "cases": {c: step(c) for c in CASES}}
    Path(args.write).parent.mkdir(parents=True, exist_ok=True)
    Path(args.write).write_text(json.dumps(ref, indent=1) + "\n")
    print(f"wrote {args.write} ({', '.join(CASES)}) at commit {commit}")


if __name__ == "__main__":
    main()
