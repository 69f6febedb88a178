"""The losses of Eq. 11 and the track-aware matching they are computed after, over a clip.

Paper: "MapExpert", Appendix "Loss" (Eq. 11); the matching and the loss hyper-parameters follow
MapTracker, whose settings the paper says it adopts ("We follow the majority of the settings from
MapTracker"); facts in docs/references.md §1 and §4. The weights and the hyper-parameters are
`LossConfig`'s (the run's `loss` section: `--set loss.seg_weight=50`).

    L_total = beta_1 L_cls + beta_2 L_reg + beta_3 L_seg + beta_4 L_expert-balance     (Eq. 11)

- L_cls: sigmoid focal loss (gamma 2, alpha 0.25) over the 3 classes, no background class.
- L_reg: smooth-L1 (beta 0.01) between the predicted 20-point polyline and the ground truth in
  its best equivalent ordering (both directions; every cyclic shift too for closed elements).
- L_seg: focal loss on the BEV segmentation head (the paper), plus MapTracker's dice term (the
  paper says it follows MapTracker, whose seg head has both; dice_weight=0 is the paper's text).
- L_expert-balance: experts.balance_loss (Eq. 8-10) per decoder layer, summed over the layers.
Cls and reg are applied to every decoder layer (deep supervision) and to the slice branch, and
normalised by the number of ground-truth elements (DETR's num_boxes, averaged over processes).
The levers of other papers (levers/, off in every preset) reach the loss through one seam: the
prediction sets whose matching they know (levers.prematched: the denoising queries, added into
L_cls and L_reg) and their own weighted terms (levers.loss_terms, PARTS after Eq. 11's).

Matching (MapTracker's assigner, track-aware): a track query follows the ground-truth element
its source query was matched to in the previous frame (by instance id) and is background once
that element is gone; fresh queries are Hungarian-matched to the remaining elements with the
cost 5 * focal + 50 * smooth-L1 (min over the orderings), on points normalised to [0, 1].

A frame whose model ran without its vector path (MapTracker's BEV pretraining: no decoder
layers) has only the segmentation terms; the clip loop that calls `frame_loss` frame by frame is
train.py's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

import levers
from data import to_uv
from experts import balance_loss

FRESH, BACKGROUND = -1, -2     # `follow` codes of a query: free to match / must be background


@dataclass
class LossConfig:
    """The weights of Eq. 11 and the hyper-parameters of the losses and the matching. Sources: the
    paper's "Loss" appendix and MapTracker's head and seg configs (docs/references.md §1, §4);
    "project" = this project's choice."""

    cls_weight: float = 5.0        # beta_1, focal classification (MapTracker FocalLoss 5.0)
    reg_weight: float = 50.0       # beta_2, smooth-L1 polyline regression (MapTracker LinesL1Loss 50.0)
    seg_weight: float = 10.0       # beta_3, focal BEV segmentation (MapTracker MaskFocalLoss 10.0)
    dice_weight: float = 1.0       # dice BEV segmentation beside the focal one (MapTracker MaskDiceLoss 1.0)
    balance_weight: float = 1.0    # beta_4, expert balance loss (project; alpha below sets its scale)
    balance_alpha: float = 0.01    # alpha of Eq. 8 (the paper gives none; Switch Transformer's 0.01)
    slice_weight: float = 1.0      # factor on the slice branch's cls + reg loss (project)
    focal_alpha: float = 0.25      # focal loss alpha (MapTracker)
    focal_gamma: float = 2.0       # focal loss gamma (MapTracker)
    reg_beta: float = 0.01         # smooth-L1 beta on normalised points (MapTracker LinesL1Loss)
    cost_cls: float = 5.0          # matching cost weight of the focal term (MapTracker FocalLossCost)
    cost_reg: float = 50.0         # matching cost weight of the smooth-L1 term (MapTracker LinesL1Cost)
    # the convergence levers (this project's departures; their ModelConfig switches are off by default)
    mask_weight: float = 5.0       # BCE of the instance masks, model.mask_aux (Mask2Map / Mask2Former 5.0)
    mask_dice_weight: float = 5.0  # dice of the instance masks (Mask2Map / Mask2Former 5.0)
    pv_seg_weight: float = 2.0     # BCE of the perspective-view segmentation, model.pv_seg (MapTRv2 2.0)
    pv_dice_weight: float = 1.0    # dice beside it (project; MapTRv2 has the BCE only)


# --------------------------------------------------------------------------- matching


def permuted_targets(points: Tensor, closed: Tensor) -> tuple[Tensor, Tensor]:
    """Every equivalent ordering of each ground-truth polyline (docs/conventions.md, "Map elements").

    points: (E, P, 2) sampled evenly in arc length with linspace(0, L, P), so a closed element
    repeats its first point at the end; closed: (E,) bool.
    Returns perms (E, 2(P-1), P, 2) and valid (E, 2(P-1)) bool. An open element has 2 orderings
    (slots 0, 1: forward, reversed); a closed one shifts its P-1 distinct points cyclically, in
    both directions, and closes each again: 2(P-1) orderings (38 for P = 20, as MapTracker).
    """
    E, P, _ = points.shape
    S = P - 1
    k = torch.arange(S, device=points.device)
    shift = (k[:, None] + k[None, :]) % S                                   # (S, S) cyclic shifts
    ring = points[:, :S]                                                    # (E, S, 2) distinct points
    rings = torch.cat([ring[:, shift], ring.flip(1)[:, shift]], 1)          # (E, 2S, S, 2)
    closed_perms = torch.cat([rings, rings[:, :, :1]], 2)                   # re-closed: (E, 2S, P, 2)
    open_perms = torch.stack([points, points.flip(1)], 1)                   # (E, 2, P, 2)
    open_perms = torch.cat([open_perms, points[:, None].expand(E, 2 * S - 2, P, 2)], 1)  # pad slots
    perms = torch.where(closed[:, None, None, None], closed_perms, open_perms)
    valid = closed[:, None] | (torch.arange(2 * S, device=points.device) < 2)[None]
    return perms, valid


def polyline_distance(pred: Tensor, perms: Tensor, valid: Tensor, beta: float) -> Tensor:
    """Smooth-L1 distance of a prediction to a target in the target's best ordering:

        d = min_k sum_{p, xy} smoothL1_beta(pred - perms[k]) / P

    pred: (..., P, 2) normalised points; perms: (..., n, P, 2); valid: (..., n) bool; the leading
    dims broadcast, so (Q, 1, P, 2) against (1, E, n, P, 2) gives the (Q, E) cost table.
    """
    x, y = torch.broadcast_tensors(pred[..., None, :, :], perms)            # (..., n, P, 2)
    d = F.smooth_l1_loss(x, y, reduction="none", beta=beta).sum((-1, -2)) / pred.shape[-2]   # (..., n)
    return d.masked_fill(~valid, math.inf).min(-1).values


def focal_cost(logits: Tensor, labels: Tensor, alpha: float, gamma: float) -> Tensor:
    """MapTracker's FocalLossCost: the focal loss of "query q is of class c_e" minus that of
    "q is not of class c_e". logits: (..., Q, C); labels: (E,) long. Returns (..., Q, E)."""
    p = logits.sigmoid()
    pos = F.softplus(-logits) * alpha * (1 - p) ** gamma         # -log(p) alpha (1-p)^gamma
    neg = F.softplus(logits) * (1 - alpha) * p ** gamma          # -log(1-p) (1-alpha) p^gamma
    return (pos - neg)[..., labels]


def match_costs(logits: Tensor, points: Tensor, labels: Tensor, perms: Tensor, valid: Tensor,
                cfg: LossConfig) -> Tensor:
    """The Hungarian cost table (..., Q, E) = cost_cls * focal + cost_reg * smooth-L1 (best ordering).

    logits: (..., Q, C); points: (..., Q, P, 2) normalised; labels: (E,); perms, valid: from
    permuted_targets. Leading dimensions (several prediction sets) are batched.
    """
    cls = focal_cost(logits, labels, cfg.focal_alpha, cfg.focal_gamma)
    reg = polyline_distance(points[..., None, :, :], perms, valid, cfg.reg_beta)
    return cfg.cost_cls * cls + cfg.cost_reg * reg


def hungarian(cost: np.ndarray, follow: np.ndarray, gt_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Track-aware one-to-one assignment of queries to ground-truth elements.

    cost: (Q, E); follow: (Q,) the instance id a track query must follow, FRESH (free) or
    BACKGROUND (a track query whose element is gone, or padding); gt_ids: (E,) instance ids.
    Track queries are matched first, each only among the elements of its id (an element clipped
    into pieces keeps its id, so this is a small assignment problem per id); a track query left
    without an element is background. Fresh queries are then matched to the remaining elements.
    Returns (query indices, element indices), both (M,) int64.
    """
    qs, es = [], []
    taken = np.zeros(len(gt_ids), bool)
    for k in np.unique(follow[follow >= 0]):
        tq, te = np.flatnonzero(follow == k), np.flatnonzero(gt_ids == k)
        if len(te):
            r, c = linear_sum_assignment(cost[np.ix_(tq, te)])
            qs.append(tq[r])
            es.append(te[c])
            taken[te[c]] = True
    fq, fe = np.flatnonzero(follow == FRESH), np.flatnonzero(~taken)
    r, c = linear_sum_assignment(cost[np.ix_(fq, fe)])
    qs.append(fq[r])
    es.append(fe[c])
    return np.concatenate(qs).astype(np.int64), np.concatenate(es).astype(np.int64)


def follow_ids(prev_index: Tensor, query_mask: Tensor, prev_assigned: Tensor | None) -> Tensor:
    """What each query must be matched to, from where it came from.

    prev_index: (B, Q) long, the previous frame's query a track query was propagated from, -1
    for fresh queries; query_mask: (B, Q) bool; prev_assigned: (B, Q') long, the instance id the
    previous frame's queries were matched to (-1 = background), None on a clip's first frame.
    Returns (B, Q) long: an instance id, FRESH or BACKGROUND (padding, or a track query whose
    source was background: MapTracker's false-positive tracks).
    """
    follow = torch.full_like(prev_index, FRESH)
    is_track = prev_index >= 0
    if is_track.any():
        if prev_assigned is None:
            raise ValueError("follow_ids: track queries (prev_index >= 0) on a clip's first frame")
        src = prev_assigned.gather(1, prev_index.clamp_min(0))
        follow = torch.where(is_track, torch.where(src >= 0, src, BACKGROUND), follow)
    return follow.masked_fill(~query_mask, BACKGROUND)


# --------------------------------------------------------------------------- losses (Eq. 11)


def sigmoid_focal(logits: Tensor, target: Tensor, alpha: float, gamma: float) -> Tensor:
    """Elementwise focal loss, FL = -alpha_t (1 - p_t)^gamma log(p_t), p = sigmoid(logits).

    logits, target: same shape (target in [0, 1]). Returns the same shape.
    """
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")   # -log(p_t)
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return alpha_t * (1 - p_t) ** gamma * ce


def dice_loss(logits: Tensor, target: Tensor) -> Tensor:
    """1 - (2 |X n Y| + 1) / (|X| + |Y| + 1) per sample and class, averaged.

    logits, target: (B, C, H, W)."""
    p = logits.sigmoid().flatten(2)
    t = target.flatten(2)
    return (1 - (2 * (p * t).sum(-1) + 1) / (p.sum(-1) + t.sum(-1) + 1)).mean()


@dataclass
class FrameTargets:
    """Ground truth of one frame of a batch, in the form the losses use."""

    labels: Tensor     # (B, E) long
    perms: Tensor      # (B, E, n, P, 2) every equivalent ordering, normalised to [0, 1]
    valid: Tensor      # (B, E, n) bool, which orderings are real
    ids: Tensor        # (B, E) long instance ids
    mask: Tensor       # (B, E) bool, True for real elements
    seg: Tensor        # (B, 3, Hs, Ws) float
    closed: Tensor | None = None      # (B, E) bool, closed rings (the instance masks fill ped crossings)
    roi: tuple | None = None          # (rx, ry) metres of the normalised points
    ego2img: Tensor | None = None     # (B, N, 4, 4) the frame's cameras (perspective-view segmentation)
    image_hw: tuple | None = None     # (H, W) of the images ego2img projects into


def frame_targets(batch, t: int, roi: tuple[float, float]) -> FrameTargets:
    """Frame t of a Batch (data.py): metres -> normalised (u, v) (docs/conventions.md), orderings built."""
    norm = to_uv(batch.gt_points[:, t], roi)                              # (B, E, P, 2) from metres
    B, E, P, _ = norm.shape
    perms, valid = permuted_targets(norm.reshape(B * E, P, 2), batch.gt_closed[:, t].reshape(-1))
    return FrameTargets(batch.gt_labels[:, t], perms.reshape(B, E, *perms.shape[1:]),
                        valid.reshape(B, E, valid.shape[-1]), batch.gt_ids[:, t], batch.gt_mask[:, t],
                        batch.gt_seg[:, t], batch.gt_closed[:, t], roi, batch.ego2img[:, t],
                        tuple(batch.images.shape[-2:]))


def pair_loss(logits: Tensor, points: Tensor, query_mask: Tensor, b: Tensor, q: Tensor, e: Tensor,
              tg: FrameTargets, num_pos: float, cfg: LossConfig) -> tuple[Tensor, Tensor]:
    """L_cls and L_reg of queries paired with their ground-truth elements (every other query is
    background): logits (B, Q, C), points (B, Q, P, 2), query_mask (B, Q); b, q, e (M,) long, query
    q of sample b paired with its element e. Both sums divided by num_pos."""
    target = torch.zeros_like(logits)
    target[b, q, tg.labels[b, e]] = 1.0
    cls = (sigmoid_focal(logits, target, cfg.focal_alpha, cfg.focal_gamma)
           * query_mask[..., None]).sum() / num_pos
    reg = polyline_distance(points[b, q], tg.perms[b, e], tg.valid[b, e], cfg.reg_beta).sum() / num_pos
    return cls, reg


def match(sets: list[dict], query_mask: Tensor, follow: Tensor, tg: FrameTargets,
          cfg: LossConfig) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The track-aware Hungarian matching of each prediction set of a frame (every decoder layer, the
    slice branch): {"logits": (B, Q, C), "points": (B, Q, P, 2)} each; query_mask, follow (B, Q).

    All sets share the frame's queries and ground truth, so each sample's cost tables of every set
    are built in one batched computation (S, Q_b, E_b), and all of the frame's tables reach the CPU
    in one transfer for scipy. Padding is never matched. Returns per set (b, q, e), (M,) long each:
    query q of sample b matched to its element e."""
    with torch.no_grad():
        logits = torch.stack([p["logits"] for p in sets]).float()                  # (S, B, Q, C)
        points = torch.stack([p["points"] for p in sets]).float()                  # (S, B, Q, P, 2)
        rows = [query_mask[b].nonzero().squeeze(1) for b in range(len(query_mask))]   # (Q_b,) real queries
        cols = [tg.mask[b].nonzero().squeeze(1) for b in range(len(query_mask))]      # (E_b,) real elements
        costs = [match_costs(logits[:, b, qr], points[:, b, qr], tg.labels[b, er], tg.perms[b, er],
                             tg.valid[b, er], cfg) for b, (qr, er) in enumerate(zip(rows, cols, strict=True))]
        flat = torch.cat([c.flatten() for c in costs]).cpu().numpy()            # one transfer to the CPU
        follow_np, ids_np = follow.cpu().numpy(), tg.ids.cpu().numpy()
        rows_np, cols_np = [r.cpu().numpy() for r in rows], [c.cpu().numpy() for c in cols]
        found, start = [[] for _ in sets], 0
        for b, (qr, er) in enumerate(zip(rows_np, cols_np, strict=True)):
            tables = flat[start:start + len(sets) * len(qr) * len(er)].reshape(len(sets), len(qr), len(er))
            start += tables.size
            for k, table in enumerate(tables):
                q, e = hungarian(table, follow_np[b, qr], ids_np[b, er])
                found[k].append((np.full(len(q), b), qr[q], er[e]))
    dev = query_mask.device
    return [tuple(torch.from_numpy(np.concatenate(x)).long().to(dev) for x in zip(*per_b, strict=True))
            for per_b in found]


def assigned_ids(matched: tuple[Tensor, Tensor, Tensor], follow: Tensor, tg: FrameTargets) -> Tensor:
    """(B, Q) long: the instance id each query was matched to, -1 for background (the next frame's
    track queries follow it)."""
    b, q, e = matched
    assigned = torch.full_like(follow, -1)
    assigned[b, q] = tg.ids[b, e]
    return assigned


def detection_loss(pred: dict, query_mask: Tensor, follow: Tensor, tg: FrameTargets, num_pos: float,
                   cfg: LossConfig) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
    """L_cls and L_reg of one decoder layer (or the slice branch), after matching.

    pred: {"logits": (B, Q, C), "points": (B, Q, P, 2)}; query_mask, follow: (B, Q);
    num_pos: the normaliser (matched elements per process). Returns (cls, reg, assigned (B, Q)
    long: the instance id each query was matched to, -1 for background, and the matching (b, q, e),
    (M,) long each: query q of sample b matched to its element e).
    """
    matched = match([pred], query_mask, follow, tg, cfg)[0]
    cls, reg = pair_loss(pred["logits"], pred["points"], query_mask, *matched, tg, num_pos, cfg)
    return cls, reg, assigned_ids(matched, follow, tg), matched


PARTS = ("cls", "reg", "seg", "dice", "balance",   # the weighted terms of Eq. 11, they sum to the loss
         *levers.TERMS)                             # with the levers' (zero when off)


def frame_loss(out, tg: FrameTargets, follow: Tensor, num_pos: Tensor, cfg: LossConfig
               ) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 11 for one frame, with deep supervision on every decoder layer and the slice branch.

    out: mapexpert.FrameOutput; follow: (B, Q) from follow_ids; num_pos: scalar normaliser.
    Returns (loss, parts detached, in PARTS order, assigned (B, Q): the last layer's matching,
    which the next frame's track queries follow; None when the model ran without its vector path).
    """
    if out.seg.shape != tg.seg.shape:
        raise ValueError(f"segmentation: the model predicts {tuple(out.seg.shape)} but the ground truth "
                         f"is {tuple(tg.seg.shape)}; ModelConfig.seg_shape must match the data's seg_shape")
    cls = reg = out.seg.new_zeros(())
    assigned = None                                              # no vector path: nothing matched
    sets = out.layers + ([out.slice] if out.slice is not None else [])
    pairs = match(sets, out.query_mask, follow, tg, cfg) if sets else []     # each set's matching
    for k, (pred, matched) in enumerate(zip(sets, pairs, strict=True)):   # deep supervision, equal weights
        c, r = pair_loss(pred["logits"], pred["points"], out.query_mask, *matched, tg, num_pos, cfg)
        w = cfg.slice_weight if k == len(out.layers) else 1.0   # the slice branch's factor
        cls, reg = cls + w * c, reg + w * r
    if out.layers:
        assigned = assigned_ids(pairs[len(out.layers) - 1], follow, tg)     # the last layer's
        pairs = pairs[:len(out.layers)]                          # the layers' matchings, for the levers
    for pred, query_mask, matched, w in levers.prematched(out.levers, tg):   # sets matched already
        c, r = pair_loss(pred["logits"], pred["points"], query_mask, *matched, tg, num_pos, cfg)
        cls, reg = cls + w * c, reg + w * r
    seg = sigmoid_focal(out.seg, tg.seg, cfg.focal_alpha, cfg.focal_gamma).mean()
    dice = dice_loss(out.seg, tg.seg)
    if out.router:                                               # Eq. 8, summed over decoder layers
        balance = sum(balance_loss(r, cfg.balance_alpha) for r in out.router)
    else:
        balance = out.seg.new_zeros(())
    parts = torch.stack([cfg.cls_weight * cls, cfg.reg_weight * reg, cfg.seg_weight * seg,   # Eq. 11
                         cfg.dice_weight * dice, cfg.balance_weight * balance,
                         *levers.loss_terms(out.levers, pairs, tg, num_pos, cfg)])
    return parts.sum(), parts.detach(), assigned
