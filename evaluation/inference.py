"""A model over the validation scenes, frame by frame, as at test time: what eval.evaluate scores.

Batch 1, the scenes in order and each scene's frames in order; the model's State is carried from
frame to frame and the model resets it at each scene change (or every `reset_every` frames: the
tracking-horizon probe of evaluation/diagnostics.py). The ground truth of a frame is its elements
clipped to the ROI; a model with bev_source="oracle" (the diagnostic) also gets the frame's
ground-truth raster. Each frame adds to the segmentation's IoU (evaluation/segmentation.py) and to
the run's record (evaluation/diagnostics.RunRecord: progress, figures, routing).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from data import clip_elements, ego2img, rasterize, stack_sweeps
from evaluation.diagnostics import RunRecord, scene_piece
from evaluation.segmentation import SegmentationIoU


@dataclass
class SceneRun:
    """What a run over the validation scenes collected, frame by frame."""

    preds: list[list[dict]]     # per frame the prediction dicts (FrameOutput.predictions; [] without vector)
    gts: list[list]             # per frame the ground-truth MapElements, clipped to the ROI
    scenes: list[str]           # per frame its scene (or piece of a scene, with reset_every)
    seg: SegmentationIoU        # the segmentation head's IoU per class, accumulated
    record: RunRecord           # progress, figures and routing statistics


def run_scenes(model, source, model_cfg, max_frames: int | None = None, figures_dir=None,
               num_figures: int = 4, draw_thr: float = 0.4, log=print, reset_every: int | None = None,
               keep: list | None = None, vector: bool = True) -> SceneRun:
    """Run `model` over the scenes of `source` (a data.FrameSource; max_frames: stop after that
    many, the last scene cut). figures_dir, num_figures, draw_thr: RunRecord's frames drawn;
    log: progress lines. keep: a list that gets every frame's (scene, ego2global (4, 4), prediction
    dicts, ground truth), for evaluation/scene_maps.py. vector=False runs the BEV path alone."""
    roi = tuple(model_cfg.roi)
    if reset_every is not None and reset_every < 1:
        raise ValueError(f"evaluate: reset_every must be >= 1, got {reset_every}")
    plan = [(name, i) for name, n in source.scenes() for i in range(n)][:max_frames]
    if not plan:
        raise ValueError("evaluate: the source has no frames to evaluate")
    run = SceneRun([], [], [], SegmentationIoU(model_cfg.num_classes),
                   RunRecord(len(plan), figures_dir, num_figures, draw_thr, log))
    device = next(model.parameters()).device
    model.eval()
    state = None
    with torch.no_grad():
        for k, (name, i) in enumerate(plan):
            frame = source.frame(name, i)
            if frame.images.shape[0] != model_cfg.num_cams or \
                    tuple(frame.images.shape[-2:]) != tuple(model_cfg.image_size):
                raise ValueError(f"evaluate: frame {i} of scene {name!r} has images "
                                 f"{tuple(frame.images.shape)}, the model reads "
                                 f"{model_cfg.num_cams} x 3 x {tuple(model_cfg.image_size)}")
            run.gts.append(clip_elements(frame.elements, roi))
            raster = rasterize(run.gts[-1], roi, model_cfg.seg_shape)
            truth = (torch.from_numpy(raster)[None].to(device)
                     if model_cfg.bev_source == "oracle" else None)     # the diagnostic's input
            run.scenes.append(scene_piece(frame.scene, i, reset_every))
            sweep = stack_sweeps([frame])                                   # (1, P, 4), (1, P) or None
            out, state = model(frame.images[None].to(device),
                               ego2img(frame.intrinsics, frame.cam2ego)[None].float().to(device),
                               frame.ego2global[None].double().to(device), run.scenes[-1:], state, truth,
                               lidar=None if sweep is None else tuple(x.to(device) for x in sweep),
                               vector=vector)
            run.seg.add(out.seg[0], raster)
            run.preds.append(out.predictions(roi) if vector else [])
            if keep is not None:
                keep.append((frame.scene, frame.ego2global.numpy(), run.preds[-1], run.gts[-1]))
            run.record.add(k, frame, out, run.preds[-1], run.gts[-1])
    return run
