"""An animated BEV of a validation scene: a trained model's predictions with their track ids beside
the ground truth, frame after frame (a GIF, one frame per scene frame).

    python -m tools.animate --ckpt checkpoints/toy.pt --out runs/shipped/scene.gif
    python -m tools.animate --ckpt runs/toy/ckpt.pt --scene 3 --frames 12 --out scene3.gif

The model runs over the scene as eval.py runs it (evaluation/inference.py: batch 1, the State and
the tracks carried from frame to frame); figures.animate_scene draws each frame. A track that keeps
its id keeps the colour of its label, so identity switches show as a label changing colour.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from datasets import make_dataset
from evaluation.inference import run_scenes
from figures import animate_scene
from training.checkpoint import load_model


def animate(ckpt, out, scene: int = 0, frames: int | None = None, draw_thr: float = 0.4,
            fps: float = 2.0) -> str:
    """Run a checkpoint (or a whole-model weights file) over val scene number `scene` (its first
    `frames` frames, all if None) and write the GIF to `out` (its folder made); returns its path."""
    model, ck = load_model(ckpt)
    cfg = ck["config"]
    source = make_dataset(cfg, "val").source
    scenes = source.scenes()
    if not 0 <= scene < len(scenes):
        raise ValueError(f"--scene {scene}: the val split has scenes 0 .. {len(scenes) - 1}")
    name, n = scenes[scene]
    n = n if frames is None else min(n, frames)
    one = _OneScene(source, name, n)
    kept = []
    run_scenes(model, one, cfg.model, keep=kept, log=lambda line: None,
               vector=cfg.vector_trained(ck["last_stage"]))
    shown = [(name, i, preds, gts) for i, (_, _, preds, gts) in enumerate(kept)]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    return animate_scene(shown, cfg.model.roi, out, draw_thr, fps)


class _OneScene:
    """A data.FrameSource of one scene's first n frames (what run_scenes reads)."""

    def __init__(self, source, name: str, n: int):
        self.source, self.name, self.n = source, name, n

    def scenes(self):
        return [(self.name, self.n)]

    def frame(self, scene: str, i: int):
        return self.source.frame(scene, i)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(prog="python -m tools.animate", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a train.py checkpoint or a whole-model weights file")
    p.add_argument("--out", required=True, help="the GIF to write")
    p.add_argument("--scene", type=int, default=0, help="which val scene, by its order (default 0)")
    p.add_argument("--frames", type=int, default=None, help="the scene's first N frames (default all)")
    p.add_argument("--draw-thr", type=float, default=0.4, help="score threshold of the drawn predictions")
    p.add_argument("--fps", type=float, default=2.0, help="frames per second of the GIF (default 2)")
    args = p.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        p.error("--frames must be >= 1")
    torch.set_num_threads(1)
    try:
        path = animate(args.ckpt, args.out, args.scene, args.frames, args.draw_thr, args.fps)
    except (OSError, ValueError) as e:
        raise SystemExit(f"tools.animate: {e}") from None
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
