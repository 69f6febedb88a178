"""Denoising training for the map decoder (DN-DETR / DINO, adapted to polylines): a training-only
aid, off by default (model.dn_groups = 0), not part of the MapExpert paper.

The facts carried over from DN-DETR (arXiv 2203.01305) and DINO (arXiv 2203.03605): besides the
Hungarian-matched queries, the decoder gets noised copies of the ground truth as extra queries, in
G groups, and learns to reconstruct the ground truth they were made from. They need no matching
(each query's target is known), which steadies the early training that Hungarian matching makes
unstable. An attention mask keeps the ground truth from leaking: the matched queries never see
the denoising queries, and a group never sees another group. Inference has no denoising queries.

Our polyline version, per frame, group g and ground-truth element e (normalised (u, v) points,
docs/conventions.md "Coordinates"):

    ref_ge   = clip(points_e + s_ge + j_ge, 0, 1)   s_ge ~ U(-a, a)^2 one shift of the whole element,
                                                    j_ge ~ U(-b, b)^(P x 2) a jitter of each vertex,
    label_ge = label_e, or with probability p another class drawn uniformly (label flipping),
    embed_ge = label_embed(label_ge)                 the query's content: a learned class embedding,

with a = dn_shift_noise and b = dn_point_noise in metres divided by the ROI (rx, ry). The shift is
what a track query meets after ego motion and drift, so the groups also train the track queries'
task: pull a drifted polyline back onto its element. The targets are the clean label_e and
points_e, through every decoder layer (levers.prematched: the loss scores them as matched queries).

This project's choices: the denoising queries may see the matched ones (DN-DETR's mask: the matched
queries hold no ground truth); they run through the experts like every query (so they train them),
but the router outputs, the balance loss and everything evaluated or propagated see the matched
queries only (`split_denoising`). The slice branch does not see them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from decoder import Queries
from experts import RouterOutput


@dataclass
class DNTargets:
    """One frame's ground truth handed to the model in training (levers.targets builds it)."""

    labels: Tensor    # (B, E) long class of each element
    points: Tensor    # (B, E, P, 2) normalised (u, v) polylines
    mask: Tensor      # (B, E) bool, True for real elements (the rest is padding)


def attention_mask(matched: int, groups: int, elements: int, device=None) -> Tensor:
    """(Q, Q) bool self-attention mask of [matched queries | group 0 | ... | group G-1], each group
    `elements` long, Q = matched + groups * elements; True = may NOT attend (nn.MultiheadAttention).

    Row i is the query attending, column j the key: matched rows never see a denoising column, a
    denoising row sees the matched columns and its own group's columns only.
    """
    Q = matched + groups * elements
    group = torch.arange(Q, device=device) - matched
    group = torch.where(group >= 0, group.div(max(elements, 1), rounding_mode="floor"), -1)   # -1: matched
    return (group[None, :] >= 0) & (group[None, :] != group[:, None])


class Denoising(nn.Module):
    """Builds the G groups of denoising queries and appends them to TQ(t)."""

    def __init__(self, cfg):
        super().__init__()
        self.groups, self.flip, self.num_classes = cfg.dn_groups, cfg.dn_label_flip, cfg.num_classes
        self.label_embed = nn.Embedding(cfg.num_classes, cfg.dec_dim)
        roi = torch.tensor(cfg.roi)                                       # metres -> normalised units
        self.register_buffer("shift", cfg.dn_shift_noise / roi, persistent=False)
        self.register_buffer("jitter", cfg.dn_point_noise / roi, persistent=False)

    def noised(self, dn: DNTargets) -> tuple[Tensor, Tensor]:
        """The noisy inputs: labels (B, G, E) long and reference polylines (B, G, E, P, 2)."""
        G, C = self.groups, self.num_classes
        B, E, P, _ = dn.points.shape
        labels = dn.labels[:, None].expand(B, G, E)
        other = (labels + torch.randint(1, C, (B, G, E), device=labels.device)) % C if C > 1 else labels
        labels = torch.where(torch.rand(B, G, E, device=labels.device) < self.flip, other, labels)
        dev = dn.points.device
        shift = (2 * torch.rand(B, G, E, 1, 2, device=dev) - 1) * self.shift           # U(-a, a)^2
        jitter = (2 * torch.rand(B, G, E, P, 2, device=dev) - 1) * self.jitter         # U(-b, b)^(P x 2)
        ref = dn.points[:, None] + shift + jitter
        return labels, ref.clamp(0, 1)

    def forward(self, q: Queries, dn: DNTargets) -> Queries:
        """TQ(t) (Q = M matched queries) -> [TQ(t) | G groups of E denoising queries] with the mask
        of `attention_mask`; query M + g * E + e is the copy of element e in group g."""
        B, E, P, _ = dn.points.shape
        G, M = self.groups, q.mask.shape[1]
        labels, ref = self.noised(dn)
        minus = torch.full((B, G * E), -1, dtype=torch.long, device=q.ids.device)
        return Queries(embed=torch.cat([q.embed, self.label_embed(labels).flatten(1, 2)], 1),
                       ref=torch.cat([q.ref, ref.flatten(1, 2).to(q.ref)], 1),
                       mask=torch.cat([q.mask, dn.mask.repeat(1, G)], 1),
                       prev_index=torch.cat([q.prev_index, minus], 1), ids=torch.cat([q.ids, minus], 1),
                       attn_mask=attention_mask(M, G, E, q.mask.device))


def split_denoising(layers: list[dict], routers: list[RouterOutput], hidden: Tensor, matched: int
                    ) -> tuple[list[dict], list[dict], list[RouterOutput], Tensor]:
    """The decoder's outputs over [matched | denoising] queries -> (matched layers, denoising layers,
    matched router outputs, matched hidden (B, M, D)); every tensor is cut along the query axis."""
    keep, dn = slice(0, matched), slice(matched, None)
    routers = [replace(r, logits=r.logits[:, keep], topk_idx=r.topk_idx[:, keep],
                       topk_weight=r.topk_weight[:, keep], mask=r.mask[:, keep]) for r in routers]
    return ([{k: v[:, keep] for k, v in d.items()} for d in layers],
            [{k: v[:, dn] for k, v in d.items()} for d in layers], routers, hidden[:, keep])
