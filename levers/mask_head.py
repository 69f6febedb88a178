"""Instance-mask auxiliary supervision: every decoder layer's queries also predict their
element's mask on the BEV grid, trained on the matched queries. Training only.

A departure from MapExpert (off in every paper preset, ModelConfig.mask_aux): the convergence
lever of Mask2Map (ECCV 2024), which carries Mask2Former's mask branch over to map elements
(docs/references.md §12). MapExpert supervises the polylines only, besides a class-level BEV
segmentation (seg_head.SegHead) that says nothing about which element a cell belongs to.

The head (`MaskHead`), Mask2Former's dot-product form:

    m[b, q, i, j] = sum_c  MLP(x_{b,q})_c * E(C_t)[b, c, i, j]          (mask logits, sigmoid)

x_{b,q}: query q's features after a decoder layer (the same MLP for every layer, as the class
and regression heads are shared); E: a 1x1 convolution of the fused BEV C_t to the decoder width,
one embedding per BEV cell. The masks are never evaluated or propagated, and the model does not
compute them at evaluation, so inference is unchanged.

The ground truth (`element_rasters`), one raster per element on the BEV grid: the cells whose
centre lies within half a cell diagonal of the element's polyline (data.rasterize's rule and
default width, docs/conventions.md "BEV layout", with exact distances to the segments), and for
ped crossings also every cell whose centre is inside the ring (even-odd rule): a crossing is an
area. Other closed rings (islands as boundaries) stay outlines, as in the BEV segmentation.

The loss (`mask_loss`): for each decoder layer, each query matched to an element by that layer's
Hungarian matching (losses.py) is compared with the element's raster by the mean binary
cross-entropy over the cells and by the dice loss 1 - (2 sum p t + 1) / (sum p + sum t + 1)
(Mask2Former / Mask2Map, smoothing 1); both summed over the pairs and the layers and divided by
the number of ground-truth elements, as the classification and regression losses are. This
project's choices: the mask is not a term of the matching cost (Mask2Map's separate mask branch
matches on it); the masks live on the BEV grid (Mask2Map's on a 200 x 100 canvas).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from data import CLASSES
from lwmd import cell_centres

PED_CROSSING = CLASSES.index("ped_crossing")   # the area class, filled in its raster


class MaskHead(nn.Module):
    """Per-query mask logits on the BEV grid from each decoder layer's query features."""

    def __init__(self, bev_dim: int, dim: int):
        super().__init__()
        self.cells = nn.Conv2d(bev_dim, dim, 1)                              # E: a per-cell embedding
        self.embed = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                   nn.ReLU(inplace=True), nn.Linear(dim, dim))   # Mask2Former's mask_embed

    def forward(self, queries: list[Tensor], bev: Tensor) -> list[Tensor]:
        """queries: per decoder layer (B, Q, D); bev (B, C, H, W) fused BEV -> per layer (B, Q, H, W)."""
        cells = self.cells(bev)
        return [mask_logits(self.embed(x), cells) for x in queries]


def mask_logits(query: Tensor, cells: Tensor) -> Tensor:
    """m[b, q, i, j] = sum_c query[b, q, c] * cells[b, c, i, j]: query (B, Q, C), cells (B, C, H, W)
    -> (B, Q, H, W)."""
    return torch.einsum("bqc,bchw->bqhw", query, cells)


# --------------------------------------------------------------------------- ground-truth rasters


def near_segments(cells: Tensor, a: Tensor, b: Tensor, radius: float, valid: Tensor | None = None) -> Tensor:
    """Which points lie within `radius` of any of S segments a -> b.

    cells (K, 2) points; a, b (..., S, 2) segment ends; valid (..., S) bool, segments to use (None:
    all). Returns (..., K) bool. A zero-length segment is its point. One segment at a time, so the
    memory is that of the result; x and y apart, which is faster than (..., K, 2) tensors.
    """
    cx, cy = cells[:, 0], cells[:, 1]
    d = b - a                                                                  # (..., S, 2)
    length2 = (d * d).sum(-1).clamp_min(torch.finfo(d.dtype).tiny)            # (..., S)
    near = torch.zeros(a.shape[:-2] + cells.shape[:1], dtype=torch.bool, device=cells.device)
    for s in range(a.shape[-2]):
        px, py = cx - a[..., s, 0, None], cy - a[..., s, 1, None]              # (..., K) from the start
        dx, dy = d[..., s, 0, None], d[..., s, 1, None]
        t = ((px * dx + py * dy) / length2[..., s, None]).clamp(0, 1)         # nearest point's place
        gx, gy = px - t * dx, py - t * dy
        hit = gx * gx + gy * gy <= radius * radius
        near |= hit if valid is None else hit & valid[..., s, None]
    return near


def inside_rings(cells: Tensor, ring: Tensor) -> Tensor:
    """Even-odd rule: which points lie inside each closed ring. cells (K, 2); ring (..., P, 2) with
    ring[..., -1, :] == ring[..., 0, :]. Returns (..., K) bool."""
    x, y = cells[:, 0], cells[:, 1]
    inside = torch.zeros(ring.shape[:-2] + cells.shape[:1], dtype=torch.bool, device=cells.device)
    for s in range(ring.shape[-2] - 1):
        a, b = ring[..., s, None, :], ring[..., s + 1, None, :]              # (..., 1, 2)
        crosses = (a[..., 1] > y) != (b[..., 1] > y)                          # the edge spans the row y
        dy = torch.where(crosses, b[..., 1] - a[..., 1], torch.ones_like(crosses, dtype=ring.dtype))
        x_at = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
        inside ^= crosses & (x < x_at)
    return inside


def element_rasters(points: Tensor, closed: Tensor, labels: Tensor, valid: Tensor, roi,
                    hw: tuple[int, int]) -> Tensor:
    """Each ground-truth element's raster on an H x W grid over the ROI (docs/conventions.md,
    "BEV layout"): its polyline drawn one cell diagonal wide, ped crossings filled.

    points (B, E, P, 2) ego metres; closed, valid (B, E) bool; labels (B, E) long; roi (rx, ry);
    hw (H, W). Returns (B, E, H, W) float in {0, 1}, zero for padding (valid False).
    """
    H, W = hw
    B, E = valid.shape
    xs, ys = cell_centres(roi, H, W, dtype=torch.float64, device=points.device)
    cells = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(H * W, 2)   # row-major (x, y)
    pts = points.double()
    radius = math.hypot(roi[0] / W, roi[1] / H) / 2
    drawn = near_segments(cells, pts[..., :-1, :], pts[..., 1:, :], radius)
    areas = closed & (labels == PED_CROSSING)
    drawn |= inside_rings(cells, pts) & areas[..., None]
    return (drawn & valid[..., None]).view(B, E, H, W).float()


# --------------------------------------------------------------------------- loss


def dice_per_mask(logits: Tensor, target: Tensor) -> Tensor:
    """1 - (2 sum p t + 1) / (sum p + sum t + 1), p = sigmoid(logits), over all but the first dim.

    logits, target (M, ...) -> (M,)."""
    p, t = logits.sigmoid().flatten(1), target.flatten(1)
    return 1 - (2 * (p * t).sum(1) + 1) / (p.sum(1) + t.sum(1) + 1)


def mask_loss(masks: list[Tensor], pairs: list[tuple[Tensor, Tensor, Tensor]], points: Tensor,
              closed: Tensor, labels: Tensor, valid: Tensor, roi, num_pos) -> tuple[Tensor, Tensor]:
    """The instance-mask BCE and dice of the matched queries, summed over the decoder layers.

    masks: per layer (B, Q, H, W) logits (FrameOutput.levers["masks"]); pairs: per layer (b, q, e), (M,)
    long each, query q of sample b matched to its element e (losses.match); points, closed,
    labels, valid: the frame's elements as in `element_rasters`; num_pos: the normaliser.
    Returns (bce, dice): each sum over pairs and layers / num_pos.
    """
    target = element_rasters(points, closed, labels, valid, roi, masks[0].shape[-2:])
    bce = dice = masks[0].new_zeros(())
    for m, (b, q, e) in zip(masks, pairs, strict=True):
        pred, t = m[b, q], target[b, e].to(m.dtype)                           # (M, H, W)
        bce = bce + F.binary_cross_entropy_with_logits(pred, t, reduction="none").mean((1, 2)).sum()
        dice = dice + dice_per_mask(pred, t).sum()
    return bce / num_pos, dice / num_pos
