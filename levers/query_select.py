"""Query selection: the fresh queries' reference polylines placed on the top-scoring cells of the
BEV segmentation, their content still learned. Off in every preset (model.query_select=true).

A departure from MapExpert: the two-stage query selection of Deformable DETR (arXiv 2010.04159)
and DINO's "mixed" query selection (arXiv 2203.03605: positions from the encoder's top scores,
content learned), carried over to map elements. Here the score of a BEV cell is the segmentation
head's logit (`cell_scores`), and a selected cell becomes a one-cell straight segment that the
decoder's refinement grows into the element (`select_references`). The decoder then has no
learned reference of its own (SparseExpertDecoder(learned_refs=False)); the model hands it these
references for TQ_init (levers.fresh_references).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from data import to_uv
from lwmd import cell_centres


def cell_scores(seg_logits: Tensor, bev_hw: tuple[int, int]) -> Tensor:
    """The dense score map of query selection: the segmentation head's logits (B, 3, Hs, Ws), max
    over the classes and max-pooled onto the BEV grid (so a one-cell line survives) -> (B, H, W)."""
    return F.adaptive_max_pool2d(seg_logits.amax(1, keepdim=True), bev_hw)[:, 0]


def select_references(score: Tensor, k: int, roi, num_points: int) -> Tensor:
    """Query selection: the k top-scoring BEV cells, best first, each as a reference polyline.

    score (B, H, W) on the BEV layout (docs/conventions.md "BEV layout"). Cell (i, j) becomes a
    straight segment along x through its centre (x_j, y_i), one cell long, its num_points evenly
    spaced from x_j - rx / 2W to x_j + rx / 2W: the polyline stays inside the cell and the
    refinement grows it into the element. Returns (B, k, P, 2) normalised, in score's dtype.
    The selection is a hard top-k without gradient (the score map is trained by its own loss).
    """
    B, H, W = score.shape
    top = score.detach().flatten(1).topk(k, dim=1).indices                          # (B, k) i * W + j
    xs, ys = cell_centres(roi, H, W, dtype=score.dtype, device=score.device)
    x, y = xs[top % W], ys[top.div(W, rounding_mode="floor")]                       # (B, k) metres
    along = torch.linspace(-0.5, 0.5, num_points, dtype=score.dtype, device=score.device) * (roi[0] / W)
    xy = torch.stack([x[..., None] + along, y[..., None].expand(B, k, num_points)], -1)
    return to_uv(xy, roi)
