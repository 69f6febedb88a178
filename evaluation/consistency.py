"""Temporal consistency of tracked map elements: which true positives also keep their identity.

The AP protocol (eval.py) scores every frame on its own; a tracker is also meant to keep one
track id on one map element over a scene. eval.chamfer_ap reports two consistency-aware APs beside
the AP, each the AP of the TPs that stay TPs under its rule (ranked as the AP, recall over all the
ground truths):

- cAP / cmAP, this project's rule (`consistent_tp`): a TP is consistent iff its track was never
  paired with another ground truth AND its ground truth was never paired with another track
  earlier in the scene (both directions; a switch taints everything after it). It scores exactly
  the predictions and rows the AP scores.
- C-AP / C-mAP, MapTracker's consistency-aware mAP, comparable with its published figures: the
  rules of its tools/tracking/calculate_cmap.py, with those of data_utils.py and of its tracker
  that make calculate_cmap.py's inputs (facts in docs/references.md §5), one by one:
  1. the input thresholds (`maptracker_inputs`): only the predictions MapTracker's tracker outputs
     (its "pos_results") are scored: each has a track id, and a score > MT_TRACK_THR = 0.5 if
     its id was kept in the scene's previous frame (a track query: thr_track), else
     > MT_FIRST_THR = 0.4 on the scene's first frame and > MT_NEWBORN_THR = 0.6 after it (a
     newborn: thr_det). An id lives on only through kept predictions, as in MapTracker's tracker:
     a track dropped in one frame is a newborn if it comes back, under a new id. A prediction
     without a track id is not scored (MapTracker gives a detector's outputs ids with its
     prepare_pred_tracks.py first; not done here);
  2. the 20-point ground truth (`maptracker_inputs`): every ground-truth element is resampled to
     MT_GT_POINTS = 20 points evenly spaced in arc length (data_utils.get_gts) before both sides
     are resampled to the protocol's 200, so its corners between those points are cut;
  3. frames without ground truth of a class (the rows of `maptracker_tp`): a frame's predictions
     of a class are scored only if the frame has ground truth of that class (calculate_cmap's
     _evaluate_single returns no rows otherwise): they are neither TPs nor FPs, where the AP and
     cAP count them as FPs; every ground truth still counts for the recall;
  4. the id keying (`maptracker_tp`): the second matching pass (the greedy rule again, the same
     pairs as the TPs) maps each prediction to its TP's ground-truth instance, or to a shared "none"
     when it is no TP, stored per frame and class under its track id (pred2gt_global_matching):
     of two predictions with one id in a frame, the later one in the frame's order sets the
     instance that both look up. Per scene and class, the rows in order (frames in time order, a
     frame's predictions in their order, TPs and FPs alike) let the first track id seen on an
     instance own it (gt_flag), and a later row on it with another id becomes an FP. So only the
     ground truth's side is checked, the first track keeps its TPs after a switch and back, and a
     TP looked up as "none" (through a twin of its id) turns FP once another id owns "none".
  The TPs and the ranking are the AP protocol's (eval.py). Ties in score are broken by input
  order, where MapTracker's np.argsort (quicksort, not stable) leaves their order to the sort:
  only exactly equal scores can rank differently.

Both read the predictions in time order: scenes as given (each scene's frames in order), a frame's
predictions in their order. In cAP a prediction with track id -1 (no track) is a track of its own.
Pieces of one clipped element share its instance id, so two tracks on two pieces count as a switch
(rare; a limitation of both).
"""
from __future__ import annotations

from itertools import count

import numpy as np

from data import MapElement, resample_ragged, traced

# MapTracker's tracker outputs (MapTracker.forward_test -> MapDetectorHead.prepare_temporal_propagation)
MT_TRACK_THR = 0.5        # a track query is kept with score > this (thr_track)
MT_FIRST_THR = 0.4        # a newborn on the scene's first frame (thr_det there)
MT_NEWBORN_THR = 0.6      # a newborn on a later frame (thr_det)
MT_GT_POINTS = 20         # calculate_cmap's ground truth: interp_fixed_num(vec, 20) (data_utils.get_gts)


def _visit(tp: np.ndarray, frame: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices of the TPs in time order: by frame, then descending score, then input order."""
    order = np.lexsort((np.arange(len(tp)), -score, frame))
    return order[tp[order]]


def _track_key(track: np.ndarray, n: int):
    """The track of prediction n: its id, or a key of its own when it has none (-1)."""
    return int(track[n]) if track[n] >= 0 else ("fresh", int(n))


def consistent_tp(tp: np.ndarray, frame: np.ndarray, score: np.ndarray, track: np.ndarray,
                  gt_key: list, scenes: list[str]) -> np.ndarray:
    """This project's rule (cAP): (Np,) arrays of ALL classes -> (Np,) bool, True for the
    consistent TPs.

    tp, frame (index into scenes), score, track (-1: none) per prediction; gt_key: the
    (class, instance_id) of each prediction's nearest ground truth (None where none).
    A TP that pairs track k with ground truth g is consistent iff every earlier TP of track k in
    the scene was paired with g AND every earlier TP of g in the scene was made by track k: an
    identity switch, or the element being taken over by another track (also a fresh id every
    frame), makes it and every later TP of that track / element inconsistent.
    """
    ok = np.zeros(len(tp), dtype=bool)
    partners: dict = {}                  # ("track" | "gt", scene, key) -> set of partners so far
    for n in _visit(tp, frame, score):
        scene = scenes[frame[n]]
        k, g = ("track", scene, _track_key(track, n)), ("gt", scene, gt_key[n])
        of_k, of_g = partners.setdefault(k, set()), partners.setdefault(g, set())
        ok[n] = of_k <= {g} and of_g <= {k}
        of_k.add(g)
        of_g.add(k)
    return ok


def maptracker_inputs(preds: list[list[dict]], gts: list[list[MapElement]], scenes: list[str],
                      track_thr: float = MT_TRACK_THR, first_thr: float = MT_FIRST_THR,
                      newborn_thr: float = MT_NEWBORN_THR) -> tuple[list[list[dict]], list[list[MapElement]]]:
    """Rules 1 and 2: what MapTracker's calculate_cmap.py is given, from eval.chamfer_ap's inputs
    (preds: per frame, dicts with "score" and "track_id"; gts: per frame, MapElements; scenes: the
    scene of each frame, each scene's frames in time order).

    Returns (preds, gts): per frame the predictions MapTracker's tracker outputs, in their order,
    and the ground truth resampled to MT_GT_POINTS points (a closed element closed first, so it stays
    a closed ring). As in MapTracker's tracker, an id lives on only through kept predictions: an id
    kept in the scene's previous frame is a track query, kept with score > track_thr; any other id
    is a newborn, kept with score > first_thr on the scene's first frame and > newborn_thr after it,
    under a new id if its own was given out before in the scene (a track that was dropped and comes
    back is a new element there, MapTracker's ids never return); no id, never. Two predictions with
    one id in a frame share its fate and its output id.
    """
    top: dict[str, int] = {}                # scene -> its largest id: new output ids start above it
    for f, frame in enumerate(preds):
        top[scenes[f]] = max([top.get(scenes[f], -1), *(int(p.get("track_id", -1)) for p in frame)])
    fresh = {scene: count(t + 1) for scene, t in top.items()}
    alive: dict[str, dict[int, int]] = {}   # scene -> {id kept in its previous frame: its output id}
    given: dict[str, set] = {}              # scene -> the output ids given out so far
    kept = []
    for f, frame in enumerate(preds):
        scene = scenes[f]
        first, tracks, issued = scene not in alive, alive.get(scene, {}), given.setdefault(scene, set())
        now, out = {}, []
        for p in frame:
            i = int(p.get("track_id", -1))
            thr = track_thr if i in tracks else first_thr if first else newborn_thr
            if i < 0 or not p["score"] > thr:
                continue
            if i not in now:                # a track keeps its id, a newborn its own unless given out before
                now[i] = tracks[i] if i in tracks else i if i not in issued else next(fresh[scene])
                issued.add(now[i])
            out.append(p if now[i] == i else {**p, "track_id": now[i]})
        alive[scene] = now
        kept.append(out)

    twenty = iter(resample_ragged([traced(e) for frame in gts for e in frame], MT_GT_POINTS))
    return kept, [[MapElement(e.cls, next(twenty), e.closed, e.instance_id) for e in frame] for frame in gts]


def maptracker_tp(tp: np.ndarray, frame: np.ndarray, cls: np.ndarray, track: np.ndarray,
                  gt_key: list, rows: np.ndarray, scenes: list[str]) -> np.ndarray:
    """Rules 3 and 4 on the TPs of one threshold: (Np,) arrays of ALL classes -> (Np,) bool, True for
    the TPs that stay TPs.

    tp, frame (index into scenes), cls, track per prediction of maptracker_inputs (every one with an
    id), frames in time order per scene; gt_key: the (class, instance_id) of each prediction's
    nearest ground truth (None where none); rows (Np,) bool: the predictions whose frame has ground
    truth of their class, the only ones scored (rule 3).
    """
    instance = {}                        # (frame, class, track id) -> the TP instance of its last prediction
    for n in np.flatnonzero(rows):
        instance[frame[n], cls[n], track[n]] = gt_key[n] if tp[n] else None
    keep = tp.copy()
    owner: dict = {}                     # (scene, class, instance or None) -> the first track id on it
    for n in np.flatnonzero(rows):
        key = (scenes[frame[n]], cls[n], instance[frame[n], cls[n], track[n]])
        keep[n] &= owner.setdefault(key, track[n]) == track[n]
    return keep


TABLES = (("cAP", "cmAP"), ("C-AP", "C-mAP"))   # the consistency tables of eval.chamfer_ap: (per class, mean)
