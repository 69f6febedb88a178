"""losses.py: matcher vs brute force, cost table and losses vs their formulas, ordering invariance."""
import itertools
import math

import numpy as np
import pytest
import torch

import levers
import losses
from config import model_config
from losses import BACKGROUND, FRESH, LossConfig

torch.set_num_threads(1)


# --------------------------------------------------------------------------- independent oracles


def oracle_orderings(points: np.ndarray, closed: bool) -> list[np.ndarray]:
    """All equivalent orderings written out with Python lists (open: 2; closed: 19 shifts x 2)."""
    pts = [tuple(p) for p in points]
    if not closed:
        return [np.array(pts), np.array(pts[::-1])]
    ring = pts[:-1]                                     # the last point repeats the first
    out = []
    for direction in (ring, ring[::-1]):
        for s in range(len(ring)):
            seq = direction[s:] + direction[:s]
            out.append(np.array(seq + [seq[0]]))
    return out


def oracle_reg(pred: np.ndarray, target: np.ndarray, closed: bool, beta: float) -> float:
    """Min over the orderings of the mean over points of the summed smooth-L1 over x and y."""
    def sl1(x):
        x = abs(x)
        return 0.5 * x * x / beta if x < beta else x - 0.5 * beta
    return min(sum(sl1(d) for d in (pred - o).ravel()) / len(pred) for o in oracle_orderings(target, closed))


def oracle_cost(logit: np.ndarray, label: int, pred: np.ndarray, target: np.ndarray, closed: bool,
                cfg: LossConfig) -> float:
    """cost_cls * (focal(positive) - focal(negative)) + cost_reg * oracle_reg."""
    p = 1 / (1 + math.exp(-logit[label]))
    a, g = cfg.focal_alpha, cfg.focal_gamma
    cls = -math.log(p) * a * (1 - p) ** g - (-math.log(1 - p) * (1 - a) * p ** g)
    return cfg.cost_cls * cls + cfg.cost_reg * oracle_reg(pred, target, closed, cfg.reg_beta)


def random_element(rng, closed: bool, P: int = 20) -> np.ndarray:
    if closed:
        ring = rng.uniform(0.2, 0.8, (P - 1, 2))
        return np.concatenate([ring, ring[:1]])
    return rng.uniform(0.0, 1.0, (P, 2))


def small_problem(seed: int, Q: int = 5, closed=(False, True, False)):
    rng = np.random.default_rng(seed)
    E = len(closed)
    gts = np.stack([random_element(rng, c) for c in closed])                 # (E, 20, 2)
    pred = rng.uniform(0, 1, (Q, 20, 2))
    pred[1] = oracle_orderings(gts[1], True)[7] + rng.normal(0, 0.01, (20, 2))   # near a shifted copy
    logits = rng.normal(0, 1.5, (Q, 3))
    labels = rng.integers(0, 3, E)
    return logits, pred, labels, gts, np.array(closed)


# --------------------------------------------------------------------------- matching


def test_permuted_targets_are_exactly_the_equivalent_orderings():
    rng = np.random.default_rng(0)
    for closed in (False, True):
        pts = random_element(rng, closed)
        perms, valid = losses.permuted_targets(torch.tensor(pts)[None], torch.tensor([closed]))
        got = sorted(p.tobytes() for p in perms[0][valid[0]].numpy())
        want = sorted(o.tobytes() for o in oracle_orderings(pts, closed))
        assert len(got) == (38 if closed else 2)
        assert got == want


def test_cost_table_equals_its_formula():
    cfg = LossConfig()
    logits, pred, labels, gts, closed = small_problem(1)
    perms, valid = losses.permuted_targets(torch.tensor(gts), torch.tensor(closed))
    cost = losses.match_costs(torch.tensor(logits), torch.tensor(pred), torch.tensor(labels), perms, valid,
                              cfg)
    want = [[oracle_cost(logits[q], labels[e], pred[q], gts[e], closed[e], cfg) for e in range(len(gts))]
            for q in range(len(pred))]
    np.testing.assert_allclose(cost.numpy(), np.array(want), rtol=1e-10, atol=1e-10)


def brute_force(cost: np.ndarray, allowed) -> float:
    """Min total cost over all assignments of every element to a distinct allowed query."""
    Q, E = cost.shape
    best = math.inf
    for qs in itertools.permutations(range(Q), E):
        if all(allowed(q, e) for e, q in enumerate(qs)):
            best = min(best, sum(cost[q, e] for e, q in enumerate(qs)))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_matcher_equals_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    Q, E = 6, 4
    cost = rng.normal(0, 1, (Q, E))
    ids = np.array([10, 11, 12, 13])
    q, e = losses.hungarian(cost, np.full(Q, FRESH), ids)
    assert sorted(e) == list(range(E)) and len(set(q)) == E
    assert cost[q, e].sum() == pytest.approx(brute_force(cost, lambda q, e: True), abs=1e-12)
    # track-aware: query 0 follows id 12, query 1 follows a vanished id, query 2 is a dead track
    follow = np.array([12, 99, BACKGROUND, FRESH, FRESH, FRESH])
    q, e = losses.hungarian(cost, follow, ids)
    assert dict(zip(q, e, strict=True))[0] == 2 and 1 not in q and 2 not in q
    allowed = lambda q, e: follow[q] == ids[e] or (follow[q] == FRESH and ids[e] != 12)  # noqa: E731
    assert cost[q, e].sum() == pytest.approx(brute_force(cost, allowed), abs=1e-12)


def test_track_query_takes_the_cheaper_piece_of_its_element():
    # elements 0 and 2 are two ROI pieces of instance 5; the track query takes one, a fresh one the other
    cost = np.array([[3.0, 0.0, 1.0],      # track query following 5: piece 2 is cheaper for it
                     [0.0, 9.0, 0.0],      # fresh
                     [9.0, 0.0, 9.0]])     # fresh
    q, e = losses.hungarian(cost, np.array([5, FRESH, FRESH]), np.array([5, 6, 5]))
    assert dict(zip(q, e, strict=True)) == {0: 2, 1: 0, 2: 1}


def test_matching_every_set_at_once_equals_matching_each_set_and_sample_alone():
    """losses.match (one batched cost table per sample, one transfer) against the per-sample loop it
    replaced: match_costs then hungarian for each prediction set and sample, on a batch with padded
    queries, padded elements and track queries."""
    cfg = LossConfig()
    rng = np.random.default_rng(11)
    B, Q, E = 2, 6, 4
    gts = np.stack([[random_element(rng, c) for c in (False, True, False, True)] for _ in range(B)])
    perms, valid = losses.permuted_targets(torch.tensor(gts).reshape(B * E, 20, 2),
                                           torch.tensor([False, True, False, True] * B))
    tg = losses.FrameTargets(torch.tensor(rng.integers(0, 3, (B, E))), perms.view(B, E, 38, 20, 2),
                             valid.view(B, E, -1), torch.tensor([[7, 8, 9, 7], [3, 4, 5, 6]]),
                             torch.tensor([[True, True, True, True], [True, False, True, True]]),
                             torch.zeros(B, 3, 4, 4))
    query_mask = torch.tensor([[True] * 6, [True, True, False, True, True, True]])
    follow = torch.tensor([[7, FRESH, FRESH, BACKGROUND, FRESH, FRESH],
                           [5, 4, BACKGROUND, FRESH, FRESH, FRESH]])
    sets = [{"logits": torch.tensor(rng.normal(0, 1, (B, Q, 3))),
             "points": torch.tensor(rng.uniform(0, 1, (B, Q, 20, 2)))} for _ in range(3)]
    got = losses.match(sets, query_mask, follow, tg, cfg)
    for pred, (b, q, e) in zip(sets, got, strict=True):
        want = []
        for i in range(B):
            qr, er = query_mask[i].nonzero().squeeze(1), tg.mask[i].nonzero().squeeze(1)
            cost = losses.match_costs(pred["logits"][i, qr], pred["points"][i, qr], tg.labels[i, er],
                                      tg.perms[i, er], tg.valid[i, er], cfg)
            qi, ei = losses.hungarian(cost.numpy(), follow[i, qr].numpy(), tg.ids[i, er].numpy())
            want += [(i, int(qr[a]), int(er[c])) for a, c in zip(qi, ei, strict=True)]
        assert sorted(zip(b.tolist(), q.tolist(), e.tolist(), strict=True)) == sorted(want)
    one = (tg.labels[0], tg.perms[0], tg.valid[0], cfg)
    batched = losses.match_costs(torch.stack([p["logits"][0] for p in sets]),
                                 torch.stack([p["points"][0] for p in sets]), *one)    # (S, Q, E)
    for k, pred in enumerate(sets):
        torch.testing.assert_close(batched[k], losses.match_costs(pred["logits"][0], pred["points"][0], *one),
                                   rtol=0, atol=0)


def test_follow_ids_from_previous_assignment():
    prev_assigned = torch.tensor([[7, -1, 3]])              # previous frame: q0 -> id 7, q1 bg, q2 -> id 3
    prev_index = torch.tensor([[2, 1, 0, -1, -1]])          # two tracks of matched sources, one of bg
    mask = torch.tensor([[True, True, True, True, False]])  # the last query is padding
    f = losses.follow_ids(prev_index, mask, prev_assigned)
    assert f.tolist() == [[3, BACKGROUND, 7, FRESH, BACKGROUND]]
    assert losses.follow_ids(torch.full((1, 3), -1), torch.ones(1, 3, dtype=torch.bool), None).tolist() \
        == [[FRESH] * 3]


# --------------------------------------------------------------------------- losses


def test_focal_loss_equals_its_formula():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 2, 50)
    t = rng.integers(0, 2, 50).astype(float)
    a, g = 0.25, 2.0
    got = losses.sigmoid_focal(torch.tensor(x), torch.tensor(t), a, g).numpy()
    want = []
    for xi, ti in zip(x, t, strict=True):
        p = 1 / (1 + math.exp(-xi))
        want.append(-a * (1 - p) ** g * math.log(p) if ti == 1 else -(1 - a) * p ** g * math.log(1 - p))
    np.testing.assert_allclose(got, want, rtol=1e-10)


def dice_oracle(logits: np.ndarray, target: np.ndarray) -> float:
    vals = []
    for b in range(logits.shape[0]):
        for c in range(logits.shape[1]):
            p = 1 / (1 + np.exp(-logits[b, c]))
            vals.append(1 - (2 * (p * target[b, c]).sum() + 1) / (p.sum() + target[b, c].sum() + 1))
    return float(np.mean(vals))


def test_dice_loss_equals_its_formula():
    rng = np.random.default_rng(4)
    x, t = rng.normal(0, 1, (2, 3, 4, 5)), (rng.uniform(size=(2, 3, 4, 5)) > 0.7).astype(float)
    got = losses.dice_loss(torch.tensor(x), torch.tensor(t)).item()
    assert got == pytest.approx(dice_oracle(x, t), rel=1e-12)


def targets_of(gts: np.ndarray, closed: np.ndarray, labels: np.ndarray) -> losses.FrameTargets:
    perms, valid = losses.permuted_targets(torch.tensor(gts), torch.tensor(closed))
    E = len(gts)
    return losses.FrameTargets(torch.tensor(labels)[None], perms[None], valid[None],
                               torch.arange(E)[None] + 100, torch.ones(1, E, dtype=torch.bool),
                               torch.zeros(1, 3, 4, 4))


def test_regression_loss_is_invariant_to_the_targets_ordering():
    cfg = LossConfig()
    logits, pred, labels, gts, closed = small_problem(5)
    out = {"logits": torch.tensor(logits)[None], "points": torch.tensor(pred)[None]}
    qmask = torch.ones(1, len(pred), dtype=torch.bool)
    follow = torch.full((1, len(pred)), FRESH)
    cls0, reg0, assigned0, _ = losses.detection_loss(out, qmask, follow, targets_of(gts, closed, labels),
                                                     3.0, cfg)
    rng = np.random.default_rng(6)
    for _ in range(4):
        orderings = [oracle_orderings(g, c) for g, c in zip(gts, closed, strict=True)]
        moved = np.stack([o[rng.integers(len(o))] for o in orderings])
        tg = targets_of(moved, closed, labels)
        cls, reg, assigned, _ = losses.detection_loss(out, qmask, follow, tg, 3.0, cfg)
        assert reg.item() == pytest.approx(reg0.item(), rel=1e-12)
        assert cls.item() == pytest.approx(cls0.item(), rel=1e-12)
        assert torch.equal(assigned, assigned0)
    # and it is the regression of each matched pair in its best ordering, divided by num_pos
    query_of = {int(i) - 100: k for k, i in enumerate(assigned0[0]) if i >= 0}
    want = sum(oracle_reg(pred[query_of[e]], gts[e], closed[e], cfg.reg_beta) for e in range(3)) / 3.0
    assert reg0.item() == pytest.approx(want, rel=1e-9)


def test_detection_loss_is_zero_regression_for_a_perfect_prediction():
    cfg = LossConfig()
    _, _, labels, gts, closed = small_problem(7, Q=3)
    pred = np.stack([oracle_orderings(g, c)[-1] for g, c in zip(gts, closed, strict=True)])[[2, 0, 1]]
    logits = np.full((3, 3), -8.0)
    logits[[0, 1, 2], labels[[2, 0, 1]]] = 8.0
    out = {"logits": torch.tensor(logits)[None], "points": torch.tensor(pred)[None]}
    everything = torch.ones(1, 3, dtype=torch.bool)
    cls, reg, assigned, _ = losses.detection_loss(out, everything, torch.full((1, 3), FRESH),
                                                  targets_of(gts, closed, labels), 3.0, cfg)
    assert reg.item() == 0.0 and cls.item() < 1e-6
    assert assigned.tolist() == [[102, 100, 101]]


def test_frame_without_elements_makes_every_query_background():
    cfg = LossConfig()
    tg = targets_of(np.zeros((0, 20, 2)), np.zeros(0, bool), np.zeros(0, np.int64))
    logits = torch.tensor([[[-1.0, 0.5, 2.0], [0.0, -3.0, 1.0]]], dtype=torch.float64)
    out = {"logits": logits, "points": torch.rand(1, 2, 20, 2, dtype=torch.float64)}
    follow = torch.tensor([[FRESH, 7]])                    # a fresh query and a track of a vanished element
    cls, reg, assigned, _ = losses.detection_loss(out, torch.ones(1, 2, dtype=torch.bool), follow, tg, 1.0,
                                                  cfg)
    p = torch.sigmoid(logits)
    assert cls.item() == pytest.approx(float((-(1 - 0.25) * p ** 2 * torch.log(1 - p)).sum()), rel=1e-12)
    assert reg.item() == 0.0 and assigned.tolist() == [[-1, -1]]


# --------------------------------------------------------------------------- Eq. 11, the total of a frame


def focal_oracle(x: float, t: float, a: float = 0.25, g: float = 2.0) -> float:
    p = 1 / (1 + math.exp(-x))
    return -a * (1 - p) ** g * math.log(p) if t == 1 else -(1 - a) * p ** g * math.log(1 - p)


def balance_oracle(logits: np.ndarray, topk: np.ndarray, mask: np.ndarray, alpha: float) -> float:
    """Eq. 8-10 written out: alpha N sum_i f_i P_i over the real tokens of one layer."""
    real = [t for t in range(len(mask)) if mask[t]]
    N = logits.shape[1]
    f = [sum(i in topk[t] for t in real) / len(real) for i in range(N)]
    probs = [np.exp(logits[t]) / np.exp(logits[t]).sum() for t in real]
    P = [sum(p[i] for p in probs) / len(real) for i in range(N)]
    return alpha * N * sum(fi * pi for fi, pi in zip(f, P, strict=True))


def test_frame_loss_is_eq11_weighted_sum_with_balance_summed_over_layers_and_the_slice_weighted():
    from experts import RouterOutput
    from mapexpert import FrameOutput
    cfg = LossConfig(cls_weight=2.0, reg_weight=3.0, seg_weight=5.0, dice_weight=7.0, balance_weight=11.0,
                      balance_alpha=0.1, slice_weight=0.5)
    rng = np.random.default_rng(8)
    gt = np.stack([np.linspace(0.2, 0.8, 20), np.full(20, 0.3)], 1)          # one open element, class 1
    label, num_pos = 1, 2.0

    def head(offset: float) -> tuple[dict, np.ndarray, np.ndarray]:
        """Query 0 near the element (so it is matched), query 1 far away."""
        logits = rng.normal(0, 1, (2, 3))
        logits[0, label] = 3.0
        points = np.stack([gt + offset, rng.uniform(0.0, 1.0, (20, 2)) * [1, 0.1] + [0, 0.9]])
        return {"logits": torch.tensor(logits)[None], "points": torch.tensor(points)[None]}, logits, points

    def cls_reg_oracle(logits: np.ndarray, points: np.ndarray) -> tuple[float, float]:
        cls = sum(focal_oracle(logits[q, c], float(q == 0 and c == label))
                  for q in range(2) for c in range(3))
        return cls / num_pos, oracle_reg(points[0], gt, False, cfg.reg_beta) / num_pos

    layers = [head(0.004), head(-0.02)]
    slice_head = head(0.03)
    seg_logits, seg_target = rng.normal(0, 1, (1, 3, 2, 2)), (rng.uniform(size=(1, 3, 2, 2)) > 0.5) * 1.0
    routers, balance = [], 0.0
    for _ in range(2):                               # 3 tokens (the last one padding), 4 experts, top-2
        r_logits = rng.normal(0, 1, (3, 4))
        topk = np.argsort(-r_logits, 1)[:, :2]
        topk[2] = -1
        mask = np.array([True, True, False])
        weights = torch.full((1, 3, 2), 0.5, dtype=torch.float64)             # not read by the loss
        routers.append(RouterOutput(torch.tensor(r_logits)[None], torch.tensor(topk)[None], weights,
                                    torch.tensor(mask)[None]))
        balance += balance_oracle(r_logits, topk, mask, cfg.balance_alpha)   # summed over the layers
    out = FrameOutput(layers=[h for h, _, _ in layers], slice=slice_head[0],
                      query_mask=torch.ones(1, 2, dtype=torch.bool), prev_index=torch.full((1, 2), -1),
                      track_ids=torch.full((1, 2), -1), seg=torch.tensor(seg_logits), router=routers,
                      bev=torch.zeros(1, 1, 1, 1))
    tg = targets_of(gt[None], np.array([False]), np.array([label]))
    tg.seg = torch.tensor(seg_target)

    per_layer = [cls_reg_oracle(lg, pt) for _, lg, pt in layers]
    s_cls, s_reg = cls_reg_oracle(*slice_head[1:])
    cls = sum(c for c, _ in per_layer) + cfg.slice_weight * s_cls
    reg = sum(r for _, r in per_layer) + cfg.slice_weight * s_reg
    seg = np.mean([focal_oracle(x, t) for x, t in zip(seg_logits.ravel(), seg_target.ravel(), strict=True)])
    want = [cfg.cls_weight * cls, cfg.reg_weight * reg, cfg.seg_weight * seg,
            cfg.dice_weight * dice_oracle(seg_logits, seg_target), cfg.balance_weight * balance,
            0.0, 0.0]                                 # the levers' terms: off
    loss, parts, assigned = losses.frame_loss(out, tg, torch.full((1, 2), FRESH), torch.tensor(num_pos), cfg)
    np.testing.assert_allclose(parts.numpy(), want, rtol=1e-10)
    assert loss.item() == pytest.approx(sum(want), rel=1e-10)
    assert assigned.tolist() == [[100, -1]]          # the last layer's matching: query 0 to the element


def test_denoising_loss_is_each_querys_loss_against_its_own_element_averaged_over_groups():
    """Two samples, E = 2 element slots (sample 1's second is padding), G = 2 groups, 2 layers:
    query g * E + e is supervised by element e of its sample, without matching, even when a closer
    element exists; padding queries count nowhere. Written out with the focal and smooth-L1 oracles,
    then frame_loss adds exactly these into its cls and reg parts; levers.targets hands the model
    each element's own ordering."""
    import dataclasses

    from mapexpert import FrameOutput
    cfg = LossConfig(cls_weight=2.0, reg_weight=3.0)
    rng = np.random.default_rng(9)
    G, E, num_pos = 2, 2, 3.0
    gts = np.stack([random_element(rng, c) for c in (False, True, False, False)]).reshape(2, E, 20, 2)
    closed = np.array([[False, True], [False, False]])
    labels = np.array([[2, 0], [1, 1]])
    real = np.array([[True, True], [True, False]])
    perms, valid = losses.permuted_targets(torch.tensor(gts.reshape(4, 20, 2)), torch.tensor(closed.ravel()))
    tg = losses.FrameTargets(torch.tensor(labels), perms.reshape(2, E, *perms.shape[1:]),
                             valid.reshape(2, E, -1), torch.tensor([[5, 6], [7, -1]]), torch.tensor(real),
                             torch.zeros(2, 3, 4, 4))
    layers, want_cls, want_reg = [], 0.0, 0.0
    for _ in range(2):
        logits, points = rng.normal(0, 2, (2, G * E, 3)), rng.uniform(0, 1, (2, G * E, 20, 2))
        points[0, 0] = gts[0, 1]                    # query 0 sits on element 1, is still trained to element 0
        layers.append({"logits": torch.tensor(logits), "points": torch.tensor(points)})
        for b, k in itertools.product(range(2), range(G * E)):
            e = k % E
            if not real[b, e]:
                continue
            want_cls += sum(focal_oracle(logits[b, k, c], float(c == labels[b, e])) for c in range(3)) / G
            want_reg += oracle_reg(points[b, k], gts[b, e], closed[b, e], cfg.reg_beta) / G
    dn = levers.targets(tg, model_config("toy", dn_groups=G))
    torch.testing.assert_close(dn.points, torch.tensor(gts), rtol=0, atol=0)
    assert levers.targets(tg, model_config("toy")) is None

    matched = {"logits": torch.tensor(rng.normal(0, 1, (2, 3, 3))),
               "points": torch.tensor(rng.uniform(0, 1, (2, 3, 20, 2)))}
    out = FrameOutput(layers=[matched], slice=None, query_mask=torch.ones(2, 3, dtype=torch.bool),
                      prev_index=torch.full((2, 3), -1), track_ids=torch.full((2, 3), -1),
                      seg=torch.zeros(2, 3, 4, 4, dtype=torch.float64), router=[], bev=torch.zeros(1))
    follow = torch.full((2, 3), FRESH)
    n = torch.tensor(num_pos)
    _, without, _ = losses.frame_loss(out, tg, follow, n, cfg)
    _, with_dn, _ = losses.frame_loss(dataclasses.replace(out, levers={"dn": layers}), tg, follow, n, cfg)
    added = [cfg.cls_weight * want_cls / num_pos, cfg.reg_weight * want_reg / num_pos, 0, 0, 0, 0, 0]
    np.testing.assert_allclose((with_dn - without).numpy(), added, rtol=1e-9, atol=1e-12)


def test_a_batch_without_any_element_trains():
    """A batch whose frames hold no map element at all (E = 0 after padding) is all background:
    finite loss, zero regression, and gradients."""
    import dataclasses

    from config import Stage, model_config, toy_config
    from data import collate_clips
    from datasets.toy_world import ToyWorld
    from mapexpert import MapExpert
    from train import clip_loss
    cfg = model_config("toy", image_size=(32, 56), decoder_layers=1)
    world = ToyWorld(toy_config("tiny"), "train", roi=cfg.roi, image_size=cfg.image_size)
    name = world.scenes()[0][0]
    clip = [dataclasses.replace(world.frame(name, i), elements=[]) for i in range(2)]
    batch = collate_clips([clip], cfg.roi, cfg.seg_shape)
    assert batch.gt_points.shape[2] == 0
    torch.manual_seed(0)
    model = MapExpert(cfg)
    loss, parts = clip_loss(model, batch, torch.ones(2), LossConfig(), Stage())
    loss.backward()
    assert torch.isfinite(loss) and parts[losses.PARTS.index("reg")] == 0
    assert all(p.grad is not None for p in model.decoder.cls_head.parameters())
