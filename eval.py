"""Evaluation: Chamfer-distance AP / mAP and a tracking-consistency AP of a model on the val scenes.

Paper: "MapExpert", section "Experiments" (metrics: AP of the three classes under Chamfer
distance thresholds, Tables 1-5). The protocol is the one of StreamMapNet and MapTracker
(`plugin/datasets/evaluation/{vector_eval,AP,distance}.py`, facts in docs/references.md §5),
rewritten here, vectorised:

1. every prediction and ground-truth polyline is resampled to 200 points evenly spaced along its
   arc length (data.resample_polylines; a closed ground-truth element is closed first: its first
   vertex is appended);
2. Chamfer distance CD(A, B) = (sum_a min_b |a - b| + sum_b min_a |a - b|) / (2 * 200), the mean
   of the two directed mean nearest distances, between a prediction and a ground truth of the
   same class in the same frame (`chamfer_distance`);
3. each prediction takes its nearest ground truth (argmin CD, never re-matched to its second
   nearest: `nearest_gt_dense`); visiting predictions by descending score, it is a true positive
   when CD <= thr and that ground truth is not covered yet, else a false positive;
4. per class and threshold, the ranking over ALL frames gives precision / recall and the VOC
   all-points AP (precision envelope, sum of delta recall x precision);
5. AP per class = mean over the thresholds; mAP = mean over the classes.

Threshold sets (`THRESHOLDS`): {0.5, 1.0, 1.5} m for the 60 x 30 m ROI (the default),
{1.0, 1.5, 2.0} m for 100 x 50 m (StreamMapNet / MapTracker), and the paper's "hard"
{0.2, 0.5, 1.0} m: Table 1's caption names it beside the 50 m range (its harder left half, by
our reading), and it appears in no public evaluation code (docs/references.md §5), so how it
was applied is this project's reading: the same protocol with these thresholds, chosen by name.

Tracking consistency (evaluation/consistency.py, with `scenes` in `chamfer_ap`): the AP of the TPs that
also keep their track identity, by this project's rule (cAP / cmAP, on the AP's own predictions and
rows) and by MapTracker's (C-AP / C-mAP by `maptracker_cmap`, comparable with its published C-mAP
figures: its input thresholds, 20-point ground truth, rows and id keying).

Choices where the reference leaves room (documented here once):
- ties in score are broken by input order (stable sort), per frame and in the global ranking;
- a class without any ground truth gets AP 0 and still counts in mAP, the mean over all
  classes (as StreamMapNet's mAP; MapTR averages over classes with GT only);
- a prediction is an open polyline of its points as given (no closed flag is predicted);
- a non-finite prediction (a NaN or inf point, or a NaN score) is kept as a false positive of its
  class, a NaN score ranked first (as +inf), and counted in "num_nonfinite": dropping it would
  raise the precision, so a model that breaks down would score better than one that errs;
- an empty frame and a class never predicted need no rule: their ground truths are misses
  (a class with GT but no prediction has AP 0); a non-finite ground-truth point is a ValueError
  naming it (a data bug, not a model output).

Speed: `nearest_gt_dense` is step 3 by definition; `chamfer_ap` uses its fast path
chamfer_search.nearest_gt, which returns the same (tested; `python -m tools.bench_eval` times it).
`evaluate` scores a model over the validation scenes (evaluation/inference.py runs it,
evaluation/diagnostics.py says what else it records and probes); `evaluate_checkpoint` and the
command line do that for a train.py checkpoint or a weights file.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch

from data import CLASSES, resample_ragged, traced
from datasets import make_dataset
from evaluation import chamfer_search, consistency
from evaluation.diagnostics import add_probe_arguments, apply_probes, check_probes, report
from evaluation.inference import run_scenes
from evaluation.scene_maps import build_scene_maps, write_scene_maps
from training.checkpoint import load_model

INTERP_NUM = 200         # points per polyline in the Chamfer distance (StreamMapNet INTERP_NUM)
THRESHOLDS = {           # Chamfer thresholds in metres, by name
    "60x30": (0.5, 1.0, 1.5),     # StreamMapNet / MapTracker, 60 x 30 m ROI
    "100x50": (1.0, 1.5, 2.0),    # StreamMapNet / MapTracker, 100 x 50 m ROI
    "hard": (0.2, 0.5, 1.0),      # the paper's Table 1, 50 m range (in no public code)
}
FRAME_BLOCK = 64         # frames resampled and matched together (memory ~ 64 x 120 x 200 x 2 x 8 B)


# ---------------------------------------------------------------------------------------------
# 1. Chamfer distance and the nearest ground truth (the dense reference)
# ---------------------------------------------------------------------------------------------

def chamfer_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """CD of polylines a (..., n, 2) and b (..., m, 2), broadcast over the leading axes -> (...):

        CD(A, B) = (mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|) / 2
    """
    d = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1)   # (..., n, m) all pairs
    return (d.min(-1).mean(-1) + d.min(-2).mean(-1)) / 2


def nearest_gt_dense(pred: np.ndarray, gt: np.ndarray, pred_group: np.ndarray,
                     gt_group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each prediction's nearest ground truth in its group (class and frame), by definition.

    pred (Np, n, 2), gt (Ng, n, 2) resampled; pred_group (Np,), gt_group (Ng,) int.
    Returns index (Np,) into gt (argmin CD, ties to the lower index) and that CD (Np,);
    (-1, inf) for a prediction whose group has no ground truth.
    """
    index, dist = np.full(len(pred), -1), np.full(len(pred), np.inf)
    for a in range(len(pred)):
        same = np.flatnonzero(gt_group == pred_group[a])
        if len(same):
            cd = chamfer_distance(pred[a], gt[same])                           # (len(same),)
            index[a], dist[a] = same[np.argmin(cd)], cd.min()
    return index, dist


# ---------------------------------------------------------------------------------------------
# 2. True / false positives and average precision
# ---------------------------------------------------------------------------------------------

def true_positives(frame: np.ndarray, score: np.ndarray, gt_index: np.ndarray, dist: np.ndarray,
                   thr: float) -> np.ndarray:
    """The greedy per-frame TP rule, vectorised: (Np,) arrays -> (Np,) bool.

    Visiting a frame's predictions by descending score, a prediction is a TP iff CD to its
    nearest ground truth <= thr and that ground truth is not covered yet. Only such predictions
    cover anything, so a prediction is a TP iff it is within thr and the highest-scored (first
    on ties) among the predictions within thr of the same nearest ground truth.
    """
    tp = np.zeros(len(score), dtype=bool)
    near = np.flatnonzero(dist <= thr)
    if len(near):
        by = near[np.lexsort((near, -score[near], gt_index[near], frame[near]))]
        head = np.ones(len(by), dtype=bool)
        head[1:] = (gt_index[by][1:] != gt_index[by][:-1]) | (frame[by][1:] != frame[by][:-1])
        tp[by[head]] = True
    return tp


def average_precision(score: np.ndarray, tp: np.ndarray, num_gts: int) -> float:
    """VOC all-points AP of one class: rank by descending score over all frames, then

        AP = sum_k (r_k - r_{k-1}) * max_{k' >= k} p_{k'}

    with recall r = cumTP / num_gts and precision p = cumTP / (cumTP + cumFP).
    """
    by = np.argsort(-score, kind="stable")
    ctp = np.cumsum(tp[by])
    recall = ctp / max(num_gts, 1)
    precision = ctp / np.arange(1, len(by) + 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]            # precision envelope
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


# ---------------------------------------------------------------------------------------------
# 3. The AP tables
# ---------------------------------------------------------------------------------------------

def _flatten_preds(preds: list[list[dict]]) -> dict:
    """Prediction dicts of all frames -> flat arrays (frame, cls, score, track) and polylines."""
    rows = [(f, p) for f, frame in enumerate(preds) for p in frame]
    polylines = [np.asarray(p["points"], dtype=np.float64) for _, p in rows]
    flat = {"frame": np.array([f for f, _ in rows], dtype=int),
            "cls": np.array([p["cls"] for _, p in rows], dtype=int),
            "score": np.array([p["score"] for _, p in rows], dtype=np.float64),
            "track": np.array([p.get("track_id", -1) for _, p in rows], dtype=int),
            "polylines": polylines}
    ok = [x.ndim == 2 and len(x) >= 2 and x.shape[1] == 2 for x in polylines]
    if not all(ok):
        n = ok.index(False)
        f = flat["frame"][n]
        raise ValueError(f"preds[{f}][{n - np.searchsorted(flat['frame'], f)}]['points'] must be "
                         f"(P>=2, 2), got shape {polylines[n].shape}")
    # a non-finite prediction (a NaN / inf point, or a NaN score) is a false positive, a NaN
    # score ranked first: the most it can cost, never a gain (module docstring)
    flat["finite"] = np.array([np.isfinite(x).all() for x in polylines], bool) & ~np.isnan(flat["score"])
    flat["score"] = np.where(np.isnan(flat["score"]), np.inf, flat["score"])
    bad = np.flatnonzero((flat["cls"] < 0) | (flat["cls"] >= len(CLASSES)))
    if len(bad):
        f = flat["frame"][bad[0]]
        raise ValueError(f"preds[{f}][{bad[0] - np.searchsorted(flat['frame'], f)}]['cls'] = "
                         f"{flat['cls'][bad[0]]} is not a class id 0..{len(CLASSES) - 1}")
    return flat


def _flatten_gts(gts: list[list]) -> dict:
    """MapElements of all frames -> flat arrays (frame, cls, instance id) and polylines."""
    rows = [(f, k, e) for f, frame in enumerate(gts) for k, e in enumerate(frame)]
    polylines = []
    for f, k, e in rows:
        pts = np.asarray(e.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError(f"gts[{f}][{k}].points must be (P>=2, 2), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"gts[{f}][{k}].points must be finite, got {pts.tolist()}")
        polylines.append(traced(e))                    # a closed element back to its start
    return {"frame": np.array([f for f, _, _ in rows], dtype=int),
            "cls": np.array([int(e.cls) for _, _, e in rows], dtype=int),
            "inst": np.array([int(e.instance_id) for _, _, e in rows], dtype=int),
            "polylines": polylines}


def _match(preds: list[list[dict]], gts: list[list], max_dist: float, dense: bool) -> tuple[dict, dict]:
    """Flattened predictions P and ground truths G (with their group: frame and class); P also gets
    each prediction's nearest ground truth: "gt" (index into G, -1: none), its CD "dist" (inf: none)
    and its "gt_key" (class, instance_id) (None: none), (Np,) each."""
    P, G = _flatten_preds(preds), _flatten_gts(gts)
    for X in (P, G):                  # a prediction's candidates: the GTs of its class in its frame
        X["group"] = X["frame"] * len(CLASSES) + X["cls"]
    nearest = nearest_gt_dense if dense else partial(chamfer_search.nearest_gt, max_dist=max_dist)
    P["gt"], P["dist"] = np.full(len(P["score"]), -1), np.full(len(P["score"]), np.inf)
    for start in range(0, len(preds), FRAME_BLOCK):     # blocks of frames bound the memory
        pi = np.flatnonzero((P["frame"] >= start) & (P["frame"] < start + FRAME_BLOCK) & P["finite"])
        gi = np.flatnonzero((G["frame"] >= start) & (G["frame"] < start + FRAME_BLOCK))
        j, d = nearest(resample_ragged([P["polylines"][k] for k in pi], INTERP_NUM),
                       resample_ragged([G["polylines"][k] for k in gi], INTERP_NUM),
                       P["group"][pi], G["group"][gi])
        P["gt"][pi[j >= 0]] = gi[j[j >= 0]]
        P["dist"][pi] = d
    P["gt_key"] = [(int(G["cls"][g]), int(G["inst"][g])) if g >= 0 else None for g in P["gt"]]
    return P, G


def _table(P: dict, G: dict, thresholds: tuple, tps: dict, rows=True):
    """{class: {str(thr): AP, "mean": AP}} and mAP from a TP flag per prediction and threshold
    (tps: thr -> (Np,) bool), ranking the predictions of `rows` ((Np,) bool; True: all)."""
    ap = {name: {} for name in CLASSES}
    for thr in thresholds:
        for c, name in enumerate(CLASSES):
            m = (P["cls"] == c) & rows
            ap[name][str(thr)] = average_precision(P["score"][m], tps[thr][m], int((G["cls"] == c).sum()))
    for name in CLASSES:
        ap[name]["mean"] = float(np.mean([ap[name][str(t)] for t in thresholds]))
    return ap, float(np.mean([ap[name]["mean"] for name in CLASSES]))


def chamfer_ap(preds: list[list[dict]], gts: list[list], thresholds=THRESHOLDS["60x30"],
               scenes: list[str] | None = None, dense: bool = False) -> dict:
    """Chamfer AP per class and threshold, AP per class, mAP; with `scenes`, also the
    consistency-aware cAP / cmAP and MapTracker's C-AP / C-mAP (evaluation/consistency.py).
    dense: match with the reference nearest_gt_dense instead of its fast path
    chamfer_search.nearest_gt (same result).

    preds: per frame, dicts {"cls": int, "points": (P, 2) ego metres, "score": float,
        "track_id": int (optional, -1 = none)}; gts: per frame, MapElements (cls, points,
        closed, instance_id); scenes: the scene of each frame, frames in time order per scene.
    Returns {"thresholds", "classes", "AP": {class: {str(thr): AP, "mean": AP}}, "mAP", "num_gts",
    "num_preds", "num_nonfinite", "num_frames"} (+ "cAP", "cmAP", "C-AP", "C-mAP", "consistency":
    {str(thr): share of the TPs consistent by this project's rule}).
    """
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or min(thresholds) <= 0:
        raise ValueError(f"thresholds must be positive metres, got {thresholds}")
    if len(preds) != len(gts):
        raise ValueError(f"preds has {len(preds)} frames but gts has {len(gts)}")
    if scenes is not None and len(scenes) != len(preds):
        raise ValueError(f"scenes has {len(scenes)} entries for {len(preds)} frames")
    P, G = _match(preds, gts, max(thresholds), dense)
    tps = {thr: true_positives(P["frame"], P["score"], P["gt"], P["dist"], thr) for thr in thresholds}
    ap, m_ap = _table(P, G, thresholds, tps)
    out = {"thresholds": list(thresholds), "classes": list(CLASSES), "AP": ap, "mAP": m_ap,
           "num_gts": {name: int((G["cls"] == c).sum()) for c, name in enumerate(CLASSES)},
           "num_preds": {name: int((P["cls"] == c).sum()) for c, name in enumerate(CLASSES)},
           "num_nonfinite": {name: int((~P["finite"] & (P["cls"] == c)).sum())
                             for c, name in enumerate(CLASSES)},
           "num_frames": len(preds)}
    if scenes is not None:
        scenes = list(scenes)
        kept = {t: consistency.consistent_tp(tps[t], P["frame"], P["score"], P["track"], P["gt_key"], scenes)
                for t in thresholds}
        out["cAP"], out["cmAP"] = _table(P, G, thresholds, kept)
        out["consistency"] = {str(t): float(kept[t].sum() / max(tps[t].sum(), 1)) for t in thresholds}
        # MapTracker's C-mAP: its inputs (rules 1-2), the protocol's TPs, its rows and id keying (3-4)
        P, G = _match(*consistency.maptracker_inputs(preds, gts, scenes), max(thresholds), dense)
        rows = np.isin(P["group"], G["group"])          # frames with ground truth of the class
        kept = {t: consistency.maptracker_tp(true_positives(P["frame"], P["score"], P["gt"], P["dist"], t),
                                             P["frame"], P["cls"], P["track"], P["gt_key"], rows, scenes)
                for t in thresholds}
        out["C-AP"], out["C-mAP"] = _table(P, G, thresholds, kept, rows)
    return out


# ---------------------------------------------------------------------------------------------
# 4. A model over the validation scenes, scored
# ---------------------------------------------------------------------------------------------

def default_thresholds(roi) -> str:
    """The standard threshold set of an ROI: "100x50" for 100 x 50 m, else "60x30"."""
    return "100x50" if tuple(float(r) for r in roi) == (100.0, 50.0) else "60x30"


def evaluate(model, source, model_cfg, thresholds=None, max_frames: int | None = None,
             figures_dir=None, num_figures: int = 4, draw_thr: float = 0.4,
             log=print, reset_every: int | None = None, keep: list | None = None,
             vector: bool = True) -> dict:
    """Run `model` over the scenes of `source` (a data.FrameSource) in order and score it.

    The run itself is evaluation/inference.py's (batch 1, the State carried from frame to frame,
    the ground truth clipped to the ROI; max_frames, reset_every, keep, vector and the figures as
    there); thresholds: metres or None (the ROI's standard set). Returns chamfer_ap's dict with
    the consistency keys, "scenes", "seg_iou" (the segmentation head's IoU per class, always),
    and what evaluation.diagnostics.RunRecord writes ("seconds", "figures", "routing" of Fig. 4).
    vector=False (a model whose vector path has not trained yet: MapTracker's BEV pretraining)
    scores the BEV path alone (mAP, cmAP None).
    """
    roi = tuple(model_cfg.roi)
    thresholds = THRESHOLDS[default_thresholds(roi)] if thresholds is None else tuple(thresholds)
    run = run_scenes(model, source, model_cfg, max_frames, figures_dir, num_figures, draw_thr, log,
                     reset_every, keep, vector)
    metrics = (chamfer_ap(run.preds, run.gts, thresholds, run.scenes) if vector else
               {"thresholds": list(thresholds), "mAP": None, "cmAP": None, "num_frames": len(run.preds)})
    metrics.update(scenes=len(dict.fromkeys(run.scenes)), seg_iou=run.seg.result(), vector=vector)
    return {**metrics, **run.record.write(roi)}


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------

def evaluate_checkpoint(ckpt_path, out, device="auto", data: str | None = None, dataroot: str | None = None,
                        thresholds: str | None = None, frames: int | None = None, figures: int = 4,
                        draw_thr: float = 0.4, jitter: float | None = None,
                        reset_every: int | None = None, track_thr: float | None = None,
                        scene_maps: int = 2, threads: int | None = None) -> dict:
    """Evaluate a train.py checkpoint on the validation scenes of its data source (or of `data` /
    `dataroot`), print the AP table, write OUT/metrics.json and the figures; returns the metrics.

    thresholds: a THRESHOLDS name (default: the model ROI's standard set). jitter, reset_every,
    track_thr: the probes of evaluation/diagnostics.py (None: off). scene_maps: write the maps of the
    first K scenes evaluated (evaluation/scene_maps.py, predictions >= draw_thr; 0: none).
    threads: torch CPU threads (None: 1 on CPU, as train.py: batch-1 inference is small ops, and a
    second thread stalls when another process takes a core).
    FileNotFoundError / ValueError name the path or the setting that is wrong; nothing is
    written before the checkpoint and the data source are known to be good.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    if thresholds is not None and thresholds not in THRESHOLDS:
        raise ValueError(f"thresholds: unknown set {thresholds!r}; sets: {sorted(THRESHOLDS)}")
    if (frames is not None and frames < 1) or scene_maps < 0:
        raise ValueError(f"--frames must be >= 1 and --scene-maps >= 0, got {frames}, {scene_maps}")
    check_probes(jitter, reset_every, track_thr)
    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if str(device) == "cpu":
        torch.set_num_threads(threads or 1)
    model, ckpt = load_model(ckpt_path, device)
    cfg = apply_probes(model, ckpt["config"], jitter, track_thr, ckpt_path)
    vector = cfg.vector_trained(ckpt["last_stage"])
    if data or dataroot:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(
            cfg.data, source=data or cfg.data.source, dataroot=dataroot or cfg.data.dataroot))
    source = make_dataset(cfg, "val").source
    kept = [] if scene_maps else None
    name = thresholds or default_thresholds(cfg.model.roi)
    print(f"eval: {ckpt_path} (step {ckpt['step']}) on {cfg.data.source} val, thresholds {name} "
          f"{THRESHOLDS[name]} m, on {device}", flush=True)
    if not vector:
        print(f"eval: no vector head was trained yet (the checkpoint is of stage {ckpt['last_stage'] + 1}, "
              f"{cfg.stages[max(ckpt['last_stage'], 0)].name}): the BEV segmentation alone is scored",
              flush=True)
    metrics = evaluate(model, source, cfg.model, THRESHOLDS[name], frames, out, figures, draw_thr,
                       log=lambda line: print(line, flush=True), reset_every=reset_every, keep=kept,
                       vector=vector)
    metrics.update(checkpoint=str(ckpt_path), step=ckpt["step"], data=cfg.data.source, threshold_set=name,
                   jitter_at_eval=jitter, reset_every=reset_every, track_score_thr=cfg.model.track_score_thr)
    out.mkdir(parents=True, exist_ok=True)
    if scene_maps:
        first = {scene for scene, _ in source.scenes()[:scene_maps]}
        sm = metrics["scene_maps"] = write_scene_maps(build_scene_maps([k for k in kept if k[0] in first],
                                                                       draw_thr), out,
                                                      partial(chamfer_ap, thresholds=THRESHOLDS[name]))
        print(f"scene maps of {len(sm['figures'])} scenes: mAP merged by track id {sm['merged']['mAP']:.4f}, "
              f"accumulated {sm['accumulated']['mAP']:.4f}")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(report(metrics, out), flush=True)
    return metrics


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="Evaluate a mapexpert checkpoint on the validation scenes: Chamfer AP per class and "
                    "threshold, mAP, the tracking-consistency cAP / cmAP and MapTracker's C-mAP, figures "
                    "and (--scene-maps) Fig. 7's scene maps merged by track id",
        epilog="Threshold sets (metres): " + ", ".join(f"{k} {v}" for k, v in THRESHOLDS.items())
               + ". Example: python eval.py --ckpt runs/toy/ckpt.pt --out runs/toy/eval")
    parser.add_argument("--ckpt", required=True, help="checkpoint written by train.py")
    parser.add_argument("--data", choices=("toy", "nuscenes", "av2"),
                        help="data source (default: the checkpoint's)")
    parser.add_argument("--dataroot", help="folder of --data nuscenes | av2 (default: the checkpoint's)")
    parser.add_argument("--out", required=True, help="output folder: metrics.json and the figures")
    parser.add_argument("--thresholds", choices=sorted(THRESHOLDS),
                        help="Chamfer threshold set (default: the standard one of the model's ROI)")
    parser.add_argument("--frames", type=int, help="evaluate at most N frames, scenes in order (default all)")
    parser.add_argument("--figures", type=int, default=4, help="frames to draw (default 4)")
    parser.add_argument("--draw-thr", type=float, default=0.4,
                        help="score threshold of the drawn predictions (default 0.4, MapTracker's thr_det)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="auto: CUDA when available")
    parser.add_argument("--scene-maps", type=int, default=2, metavar="K",
                        help="Fig. 7: OUT/scene_NAME.png of the first K val scenes evaluated (default 2; "
                             "predictions >= --draw-thr merged by track id, beside the accumulated ones and "
                             "the ground-truth map) and OUT/scene_maps.json (their Chamfer AP); 0: none")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default 1: see train.py --help)")
    add_probe_arguments(parser)                 # --jitter, --reset-every, --track-thr
    args = parser.parse_args(argv)
    try:
        evaluate_checkpoint(args.ckpt, args.out, args.device, args.data, args.dataroot, args.thresholds,
                            args.frames, args.figures, args.draw_thr, args.jitter, args.reset_every,
                            args.track_thr, args.scene_maps, args.threads)
    except (OSError, ValueError) as e:          # missing / corrupt checkpoint, bad data path, ...
        raise SystemExit(f"eval.py: {e}") from None
    except KeyboardInterrupt:                   # Ctrl-C: nothing of this evaluation is written
        print("\neval.py: interrupted; metrics.json was not written", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
