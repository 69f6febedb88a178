"""evaluation/consistency.py through eval.chamfer_ap: this project's cAP and MapTracker's C-mAP.

Oracles: AP values worked out by hand (exact fractions) on hand-made track sequences, one case per
rule of MapTracker's calculate_cmap.py (docs/references.md §5), and that script's procedure written
out loop by loop (frame by frame, class by class, its dictionaries keyed as it keys them, shapely's
interpolation) on random tracked scenes.
"""
from fractions import Fraction

import numpy as np
import pytest
from conftest import DIV, gt, pred
from shapely.geometry import LineString

import eval as ev
from data import CLASSES, MapElement, resample_polylines
from evaluation import consistency

THR = ev.THRESHOLDS["60x30"]
CROSSING = 0


def table(want):
    """A C-AP / cAP row with the same AP at every threshold."""
    return {**{str(t): pytest.approx(float(want)) for t in THR}, "mean": pytest.approx(float(want))}


def test_consistency_on_a_hand_made_track_sequence():
    """Scene s1, GTs A (id 7, y 0) and B (id 8, y 5) in 4 frames; scene s2, A in 1 frame.
    (track -> GT): f0 t1->A c, t2->B c | f1 t1->A c, t3->B i (B was t2's) | f2 t1->B i (t1 was
    on A), t2->A i | f3 t1->A i (t1 also went to B), none->B i (B had others) | s2 t1->A c
    (new scene). 9 TPs, 4 consistent. Ranked c i c i c i c i i over 9 GTs ->
    cAP = (1 + 2/3 + 3/5 + 4/7) / 9."""
    A, B = 0.0, 5.0
    frames = [[(1, A, 0.95, "c"), (2, B, 0.85, "c")],
              [(1, A, 0.75, "c"), (3, B, 0.90, "i")],
              [(1, B, 0.80, "i"), (2, A, 0.70, "i")],
              [(1, A, 0.60, "i"), (-1, B, 0.55, "i")],
              [(1, A, 0.65, "c")]]
    preds = [[pred(y + 0.05, s, t) for t, y, s, _ in f] for f in frames]
    gts = [[gt(A, 7), gt(B, 8)]] * 4 + [[gt(A, 7)]]
    scenes = ["s1"] * 4 + ["s2"]
    m = ev.chamfer_ap(preds, gts, THR, scenes)
    assert m["AP"]["divider"]["mean"] == 1.0                          # all 9 are plain TPs
    assert m["consistency"] == {str(t): pytest.approx(4 / 9) for t in THR}
    assert m["cAP"]["divider"] == table((1 + Fraction(2, 3) + Fraction(3, 5) + Fraction(4, 7)) / 9)
    # the flags themselves, in input order
    flat = [p for f in preds for p in f]
    tp = np.ones(len(flat), bool)
    frame = np.repeat(np.arange(len(frames)), [len(f) for f in frames])
    keys = [(DIV, 7 if p["points"][0, 1] < 2.5 else 8) for p in flat]
    ok = consistency.consistent_tp(tp, frame, np.array([p["score"] for p in flat]),
                                   np.array([p["track_id"] for p in flat]), keys, scenes)
    assert ok.tolist() == [c == "c" for f in frames for *_, c in f]
    # MapTracker's C-mAP on the same sequence: A's first track is t1, B's is t2 (in s1), so the TPs
    # t3->B, t1->B, t2->A are FPs; t1->A in f3 stays (only the GT side counts); the prediction
    # without an id is not scored (rule 1). Ranked .95 c, .90 i, .85 c, .80 i, .75 c, .70 i, .65 c,
    # .60 c: precisions 1, 2/3, 3/5, 4/7, 5/8 at the 5 TPs, envelope 1, 2/3, 5/8, 5/8, 5/8
    want = (1 + Fraction(2, 3) + 3 * Fraction(5, 8)) / 9
    assert m["C-AP"]["divider"] == table(want)
    assert m["C-mAP"] == pytest.approx(float(want) / 3)               # the other classes have no GT


@pytest.mark.parametrize("ids, kept", [((1, 1, 1, 1), 4),            # a steady track keeps every TP
                                       ((1, 1, 2, 2), 2),            # an id switch: the later TPs are FPs
                                       ((1, 2, 1, 1), 1),            # the first id back: dropped in f1, so
                                                                     # a new id in MapTracker's tracker
                                       ((-1, -1, -1, -1), 0)])       # no track id: MapTracker scores none
def test_cmap_of_one_element_over_four_frames(ids, kept):
    """One divider in 4 frames, one TP per frame, scores 0.9 .. 0.6 (every one above MapTracker's
    thresholds); the TPs of the first track id stay. C-AP by hand: 1,1,2,2 -> TP TP FP FP:
    (1 + 1) / 4; 1,2,1,1 -> id 1 is not kept in f1, so in f2 it is a newborn under a new id (rule 1):
    TP FP FP FP, 1/4; no ids -> no row: 0. Our cAP is 1/4 where the first id comes back too (its
    element was taken over) and without ids (a fresh track every frame)."""
    preds = [[pred(0.05, 0.9 - 0.1 * k, i)] for k, i in enumerate(ids)]
    m = ev.chamfer_ap(preds, [[gt(0.0, 7)]] * 4, THR, ["s"] * 4)
    assert m["AP"]["divider"]["mean"] == 1.0
    want = {4: 1, 2: Fraction(2, 4), 1: Fraction(1, 4), 0: 0}[kept]
    assert m["C-AP"]["divider"] == table(want)
    assert m["cAP"]["divider"]["mean"] == pytest.approx(float(want) if kept in (4, 2) else 1 / 4)


def test_rule_1_only_the_trackers_outputs_are_scored():
    """MapTracker's tracker outputs: on a scene's first frame score > 0.4, later > 0.5 for an id kept
    in the previous frame (a track) and > 0.6 for any other; no id, never. By hand, frame by frame
    (ids kept): s1 f0: 1 at .45 yes, 2 at .40 no (not above), none at .99 no -> [1];
    s1 f1: 1 at .55 yes (track), 3 at .55 no (newborn), 4 at .61 yes, 2 at .45 no (a newborn: id 2
    was not output in f0) -> [1, 4]; s2 f0: 1 at .41 yes (a new scene's first frame) -> [1]."""
    frames = [[(1, 0.45), (2, 0.40), (-1, 0.99)], [(1, 0.55), (3, 0.55), (4, 0.61), (2, 0.45)], [(1, 0.41)]]
    preds = [[pred(0.0, s, i) for i, s in f] for f in frames]
    kept, _ = consistency.maptracker_inputs(preds, [[]] * 3, ["s1", "s1", "s2"])
    assert [[p["track_id"] for p in f] for f in kept] == [[1], [1, 4], [1]]
    assert kept[1][1] is preds[1][2]                                  # the dicts themselves, in order


def test_rule_1_an_id_lives_on_only_through_kept_predictions():
    """MapTracker's tracker passes an id on only through a kept prediction (MapDetectorHead's
    prepare_temporal_propagation), so a track dropped in one frame is a newborn when it comes back,
    under a new id. One id over 5 frames, by hand: .7 kept (first frame: > .4); .45 dropped (a
    track needs > .5); .55 dropped (a newborn again: needs > .6; the reading "seen before" kept it);
    .65 kept as a new element, a new id; .55 kept (a track again, under the new id). Beside it, a
    scene whose first frame has .45 (kept: > .4 there) and two ids in one frame."""
    scores = [0.7, 0.45, 0.55, 0.65, 0.55]
    preds = [[pred(0.0, s, 5)] for s in scores] + [[pred(0.0, 0.45, 2), pred(3.0, 0.38, 3)],
                                                   [pred(0.0, 0.52, 2), pred(3.0, 0.55, 3)]]
    kept, _ = consistency.maptracker_inputs(preds, [[]] * 7, ["a"] * 5 + ["b"] * 2)
    ids = [[p["track_id"] for p in f] for f in kept]
    assert [len(f) for f in ids] == [1, 0, 0, 1, 1, 1, 1]
    assert ids[0] == [5] and ids[3][0] not in (5, -1) and ids[4] == ids[3]     # back as a new id, kept on
    assert [p["score"] for f in kept[:5] for p in f] == [0.7, 0.65, 0.55]
    assert ids[5:] == [[2], [2]]                       # id 3 at .38 not kept, so at .55 a newborn: no

    # the C-AP of the 5 frames of scene a (one divider in each): the first id owns the divider, so
    # the returning track's two TPs are FPs. Ranked .7 TP, .65 FP, .55 FP over 5 ground truths: 1/5.
    m = ev.chamfer_ap(preds[:5], [[gt(0.0, 7)]] * 5, THR, ["a"] * 5)
    assert m["C-AP"]["divider"] == table(Fraction(1, 5))


def square(x0, y0, side=4.0):
    """A closed square ring, (5, 2), first point repeated."""
    return np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side], [x0, y0]])


def test_rule_3_a_frame_without_ground_truth_of_a_class_gives_no_rows():
    """Frame 0 has a crossing and a TP on it (id 1, .7); frame 1 has no crossing but a crossing
    prediction (id 1, .9, a track). The AP (and cAP) counts the latter as an FP ranked first:
    precision 1/2 at the TP, AP 1/2 over the one crossing. MapTracker's C-AP scores no row in
    frame 1: the TP alone, C-AP 1; C-mAP 1/3 (no dividers or boundaries)."""
    crossing = MapElement(CROSSING, square(5.0, -2.0), True, 5)
    ring = {"cls": CROSSING, "points": square(5.0, -2.0), "track_id": 1}
    preds = [[{**ring, "score": 0.7}], [{**ring, "score": 0.9}]]
    m = ev.chamfer_ap(preds, [[crossing], []], THR, ["s", "s"])
    assert m["AP"]["ped_crossing"] == m["cAP"]["ped_crossing"] == table(Fraction(1, 2))
    assert m["C-AP"]["ped_crossing"] == table(1)
    assert m["C-mAP"] == pytest.approx(1 / 3) and m["mAP"] == pytest.approx(1 / 6)


@pytest.mark.parametrize("order, want", [
    ((0, 1), Fraction(3, 4)),   # p2 (on B) comes last: id 1 is keyed to B, A is free for id 2
    ((1, 0), Fraction(1, 2)),   # p1 (on A) comes last: id 1 is keyed to A, so id 2 on A is an FP
])
def test_rule_4_two_predictions_with_one_id_share_the_later_ones_instance(order, want):
    """Frame 0: GTs A (y 0) and B (y 5), predictions p1 (id 1, .9) on A and p2 (id 1, .8) on B, both
    TPs; frame 1: A and B, q (id 2, .7) on A, a TP. 4 GTs, the AP 3/4. MapTracker keys a frame's
    instance by track id, the later prediction overwriting: with p2 last both rows look up B, B
    is id 1's and A becomes id 2's: C-AP 3/4; with p1 last both look up A, A is id 1's and q turns
    FP: precisions 1, 1 at recall 1/4, 2/4: C-AP 1/2. (Keyed per prediction it would be 1/2 both
    ways.) Our cAP: id 1 pairs with two GTs in f0, so only p1 is consistent: 1/4."""
    p1, p2 = pred(0.05, 0.9, 1), pred(5.05, 0.8, 1)
    preds = [[(p1, p2)[k] for k in order], [pred(0.05, 0.7, 2)]]
    m = ev.chamfer_ap(preds, [[gt(0.0, 7), gt(5.0, 8)]] * 2, THR, ["s", "s"])
    assert m["AP"]["divider"] == table(Fraction(3, 4)) and m["cAP"]["divider"] == table(Fraction(1, 4))
    assert m["C-AP"]["divider"] == table(want)


@pytest.mark.parametrize("twin_last, want", [(True, 0), (False, Fraction(1, 2))])
def test_rule_4_a_tp_keyed_to_none_by_its_twin_turns_fp(twin_last, want):
    """Frame 0: GT A, an FP r (id 3, .5, far away) that makes id 3 the owner of "none". Frame 1:
    GT A, p (id 1, .9) on A, a TP, and its twin p' (id 1, .65, far away), an FP. 2 GTs; AP: .9 TP,
    .65 FP, .5 FP -> 1/2. With p' last in the frame id 1 looks up "none", owned by id 3: p turns
    FP, C-AP 0; with p last id 1 looks up A: C-AP 1/2."""
    p, twin = pred(0.05, 0.9, 1), pred(10.0, 0.65, 1)
    preds = [[pred(10.0, 0.5, 3)], [p, twin] if twin_last else [twin, p]]
    m = ev.chamfer_ap(preds, [[gt(0.0, 7)]] * 2, THR, ["s", "s"])
    assert m["AP"]["divider"] == table(Fraction(1, 2))
    assert m["C-AP"]["divider"] == table(want)


def test_rule_2_the_ground_truth_is_first_resampled_to_20_points():
    """An unevenly spaced ground-truth L, (0, 0) (0.5, 0) (19, 0) (19, 19), 38 m long: its 20 points
    lie every 2 m, (0, 0) ... (18, 0), then (19, 1) (19, 3) ... (19, 19): the corner is cut. A
    prediction along those 20 points is at CD ~0 from them and a TP at a 1 mm threshold for
    MapTracker's C-AP (1); against the L itself it is an FP (AP 0): the L's 200-point sample at
    s = 99 * 38 / 199 = 18.905 m, (18.905, 0), lies 0.905 / sqrt(2) = 0.64 m from the cut corner's
    diagonal and farther from the rest, so CD >= 0.64 / 200 / 2 = 0.0016 m > 0.001 m."""
    corner = np.array([[0.0, 0.0], [0.5, 0.0], [19.0, 0.0], [19.0, 19.0]])
    twenty = np.array([[2.0 * k, 0.0] for k in range(10)] + [[19.0, 2.0 * k - 19.0] for k in range(10, 20)])
    _, (frame,) = consistency.maptracker_inputs([[]], [[MapElement(DIV, corner, False, 7)]], ["s"])
    np.testing.assert_allclose(frame[0].points, twenty, atol=1e-12)
    assert (frame[0].cls, frame[0].closed, frame[0].instance_id) == (DIV, False, 7)
    m = ev.chamfer_ap([[{"cls": DIV, "points": twenty, "score": 0.9, "track_id": 1}]],
                      [[MapElement(DIV, corner, False, 7)]], (0.001,), ["s"])
    assert m["AP"]["divider"]["mean"] == 0.0 and m["C-AP"]["divider"]["mean"] == 1.0
    assert ev.chamfer_distance(*(resample_polylines(x[None], 200)[0] for x in (twenty, corner))) > 0.0016


def test_rule_2_keeps_a_closed_ground_truth_closed():
    """A crossing stored open (its ring not repeated) is closed before the 20 points, so they run
    round all four sides (shapely's interpolation of the closed ring) and end where they start."""
    stored_open = MapElement(CROSSING, square(0.0, 0.0)[:-1], True, 5)
    _, (frame,) = consistency.maptracker_inputs([[]], [[stored_open]], ["s"])
    np.testing.assert_allclose(frame[0].points, interp(square(0.0, 0.0), 20), atol=1e-12)
    assert np.array_equal(frame[0].points[0], frame[0].points[-1]) and frame[0].closed


# --------------------------------------------------------------------------- the script, loop by loop

def interp(points, n):
    """shapely's LineString.interpolate at n distances evenly spaced from 0 to the length."""
    line = LineString(points)
    return np.array([line.interpolate(d).coords[0] for d in np.linspace(0.0, line.length, n)])


def reference_cmap(preds, gts, scenes, thresholds):
    """MapTracker's C-AP {class: {thr: AP}} written out as its pipeline runs, from the rules of
    docs/references.md §5: the tracker's outputs (score thresholds, ids), ground truth at 20 then
    200 points, per scene (any order) and frame and class: rows only where both sides exist, the
    greedy TP rule by np.argsort(-score), predicted id -> matched instance (-1 unmatched) in a dict
    filled in the frame's order, gt_flag per scene and class over every row; then per class the
    area AP of all rows by score, recall over all ground truths."""
    prop, kept, newborn = {}, [], iter(range(1000, 10**6))
    for f, frame in enumerate(preds):          # the tracker's outputs, as prepare_temporal_propagation
        is_first = scenes[f] not in prop       # makes them: only the kept pass their global id on, and
        tracks = prop.get(scenes[f], {})       # every newborn gets the next global id
        now, keep = {}, []
        for p in frame:
            i = p["track_id"]
            thr = 0.5 if i in tracks else 0.4 if is_first else 0.6
            if i >= 0 and p["score"] > thr:
                now.setdefault(i, tracks[i] if i in tracks else next(newborn))   # twins: one query
                keep.append({**p, "track_id": now[i]})
        prop[scenes[f]] = now
        kept.append(keep)
    gts200 = [[(e.cls, e.instance_id, interp(interp(e.points, 20), 200)) for e in frame] for frame in gts]
    num_gts = {c: sum(e.cls == c for frame in gts for e in frame) for c in range(len(CLASSES))}
    out = {name: {} for name in CLASSES}
    for thr in thresholds:
        rows = {c: [] for c in range(len(CLASSES))}              # (tp, score)
        for scene in sorted(set(scenes)):
            gt_flag = {c: {} for c in range(len(CLASSES))}
            for f in [f for f, s in enumerate(scenes) if s == scene]:
                for c in range(len(CLASSES)):
                    P = [p for p in kept[f] if p["cls"] == c]
                    G = [g for g in gts200[f] if g[0] == c]
                    if not P or not G:
                        continue
                    lines = [interp(p["points"], 200) for p in P]
                    d = [[np.linalg.norm(a[:, None] - g[2][None], axis=-1) for g in G] for a in lines]
                    cd = np.array([[(x.min(1).mean() + x.min(0).mean()) / 2 for x in row] for row in d])
                    tp, match, covered = [False] * len(P), [-1] * len(P), set()
                    for i in np.argsort(-np.array([p["score"] for p in P])):
                        j = int(cd[i].argmin())
                        if cd[i, j] <= thr and j not in covered:
                            covered.add(j)
                            tp[i], match[i] = True, j
                    instance_of = {}
                    for i, p in enumerate(P):
                        instance_of[p["track_id"]] = G[match[i]][1] if match[i] >= 0 else -1
                    for i, p in enumerate(P):
                        g = instance_of[p["track_id"]]
                        if g not in gt_flag[c]:
                            gt_flag[c][g] = p["track_id"]
                        elif gt_flag[c][g] != p["track_id"]:
                            tp[i] = False
                        rows[c].append((tp[i], p["score"]))
        for c, name in enumerate(CLASSES):
            ranked = sorted(rows[c], key=lambda r: -r[1])
            hits = np.cumsum([t for t, _ in ranked])
            recall = np.concatenate([[0.0], hits / max(num_gts[c], 1), [1.0]])
            precision = np.concatenate([[0.0], hits / np.arange(1, len(ranked) + 1), [0.0]])
            for k in range(len(precision) - 2, -1, -1):
                precision[k] = max(precision[k], precision[k + 1])
            out[name][thr] = sum((recall[k + 1] - recall[k]) * precision[k + 1]
                                 for k in range(len(recall) - 1) if recall[k + 1] != recall[k])
    return out


def tracked_scenes(seed):
    """Two scenes of 4 frames: per class 1-3 ground-truth elements per scene, zigzag lines of 8
    vertices (so the 20 points cut their corners) that drift a little from frame to frame, each in
    half the frames (so frames lack a class); per frame up to 7 predictions, most near an element
    of their class whether it is there or not (noise 0.2-0.9 m), some far, track ids from a pool
    of 3 (so ids repeat within a frame and switch) or none, scores uniform in 0.3-1 (so all of
    MapTracker's thresholds matter)."""
    rng = np.random.default_rng(seed)
    preds, gts, scenes = [], [], []
    for scene in ("s2", "s1"):
        shapes = {(c, k): np.column_stack([np.linspace(-20, 20, 8),
                                           rng.uniform(-12, 12) + rng.normal(0, 2.5, 8)])
                  for c in range(len(CLASSES)) for k in range(rng.integers(1, 4))}
        for f in range(4):
            gts.append([MapElement(c, pts + [0.1 * f, 0.0], False, 10 * c + k)
                        for (c, k), pts in shapes.items() if rng.random() < 0.5])
            frame_preds = []
            for _ in range(rng.integers(0, 8)):
                c, k = list(shapes)[rng.integers(len(shapes))]
                far = [0.0, 6.0] if rng.random() < 0.2 else 0.0
                pts = shapes[c, k] + rng.normal(0, rng.uniform(0.2, 0.9), (8, 2)) + far
                frame_preds.append({"cls": c, "points": pts, "score": float(rng.uniform(0.3, 1.0)),
                                    "track_id": int(rng.integers(-1, 3))})
            preds.append(frame_preds)
            scenes.append(scene)
    return preds, gts, scenes


@pytest.mark.parametrize("seed", range(10))
def test_maptracker_cmap_equals_the_script_written_out(seed):
    preds, gts, scenes = tracked_scenes(seed)
    m = ev.chamfer_ap(preds, gts, THR, scenes)
    want = reference_cmap(preds, gts, scenes, THR)
    for name in CLASSES:
        for t in THR:
            assert m["C-AP"][name][str(t)] == pytest.approx(want[name][t], abs=1e-12), (name, t)
    assert m["C-mAP"] == pytest.approx(np.mean([np.mean(list(want[n].values())) for n in CLASSES]), abs=1e-12)
