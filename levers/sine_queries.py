"""Sine positional queries: the decoder's positional query made from the sine embedding of its
reference polyline instead of its raw coordinates. Off in every preset (model.query_pos=sine).

A departure from MapExpert: the convergence lever of DAB-DETR (arXiv 2201.12329) and Conditional
DETR (arXiv 2108.06152), whose positional queries are sine embeddings of the anchor boxes, carried
over to polylines by MapQR (arXiv 2402.17430; docs/references.md §12). The decoder's positional
query is pos_l = MLP(phi(ref_l)); MapTracker's phi is the 2P raw coordinates, this lever's
(`SinePositions`) puts each coordinate c in [0, 1] through F features
sin / cos(2 pi c / 10000^(2k / F)), k = 0 .. F/2 - 1 (`sine_embed`, MapQR's
gen_sineembed_for_position), so that nearby and distant polylines get well separated,
high-frequency positional queries where the raw coordinates give one smooth linear map. This
project's reading: one positional query per element, the MLP of the concatenated embeddings of its
P vertices (F = D / 4 per coordinate, rounded down to even: an input of P * D / 2), used where the
raw one is, in self-attention and in the deformable cross-attention; MapQR instead gives each
vertex its own positional query in its cross-attention (a linear map of that vertex's embedding,
F = D / 2) and none in self-attention.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def sine_embed(points: Tensor, feats: int, temperature: float = 10000.0) -> Tensor:
    """The sine embedding of normalised points (..., 2) -> (..., 2 * feats): for each coordinate c
    (u, then v), feats values [sin(w_0 c), cos(w_0 c), sin(w_1 c), cos(w_1 c), ...] with
    w_k = 2 pi / temperature^(2k / feats) (DAB-DETR's / MapQR's gen_sineembed_for_position)."""
    if feats < 2 or feats % 2:
        raise ValueError(f"sine_embed: feats must be even and >= 2, got {feats}")
    k = torch.arange(feats // 2, dtype=points.dtype, device=points.device)
    omega = 2 * math.pi / temperature ** (2 * k / feats)                       # (feats / 2,)
    angle = points[..., None] * omega                                          # (..., 2, feats / 2)
    return torch.stack([angle.sin(), angle.cos()], -1).flatten(-3)


class SinePositions(nn.Module):
    """phi of the decoder's positional query (SparseExpertDecoder(phi=...)): a reference polyline
    (B, Q, P, 2) -> the concatenated sine embeddings of its vertices (B, Q, P * 2F), F = 2 * max(1,
    dim // 8) per coordinate. No parameters (the decoder's query_pos MLP reads it)."""

    def __init__(self, dim: int, num_points: int):
        super().__init__()
        self.feats = 2 * max(1, dim // 8)
        self.width = num_points * 2 * self.feats            # the MLP's input width

    def forward(self, ref: Tensor) -> Tensor:
        return sine_embed(ref, self.feats).flatten(2)
