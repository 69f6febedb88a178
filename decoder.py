"""The sparse expert tracking decoder: tracking queries, sparse expert transformer layers and
iterative polyline refinement.

Paper: "MapExpert", section "Architecture Overview" (Sparse Expert Decoder: TQ(t) =
[TQ_element(t-1), TQ_init]) and section "Sparse Expert Transformer Layer" (self-attention,
cross-attention, sparse map-element experts). The tracking scheme follows MapTracker
(docs/references.md §1):

- TQ_element(t-1): the previous frame's confident outputs (last-layer score >= threshold).
  Their reference polylines are moved into the current ego frame by the relative ego pose
  (denormalise, apply prev2curr, renormalise, clip to [0, 1]) and their embeddings are
  updated by a small network of that pose. Both come from the previous frame detached, so
  no gradient crosses frames through the queries; the pose network trains on the current frame.
- TQ_init: the fresh learned queries, with reference polylines predicted from their embedding
  (or given by the caller: `learned_refs=False`, the query selection of levers/query_select.py).
- TQ(t) has a fixed size: `max_tracks` track slots (empty ones are padding) followed by the
  `num_queries` fresh queries, with a mask. Padding is never attended (key padding mask),
  routes to no expert and counts in no statistic; its class logits are PAD_LOGIT (score 0).

Each layer (post-norm, as DETR / MapTracker): self-attention over the queries, deformable
cross-attention to the BEV with the query's 20 polyline vertices as reference points, and
the sparse expert block of experts.py in place of the feed-forward block (a dense SwiGLU when
experts are off). After every layer the shared heads give class logits and a refined polyline,
refined in inverse-sigmoid space (Deformable DETR's iterative refinement):

    points_l = sigmoid(inverse_sigmoid(points_{l-1}) + delta_l),   the next reference = points_l detached.

The positional query of both attentions is an MLP of the layer's reference polyline,

    pos_l = MLP(phi(ref_l)),    phi = the 2P raw coordinates (MapTracker's form),

so a query's attention always follows where its polyline now is (`phi` may be another map of the
polyline: the sine positional queries of levers/sine_queries.py).

Point coordinates are the normalised (u, v) = ((x + rx/2) / rx, (y + ry/2) / ry) of
docs/conventions.md "Coordinates"; the BEV row 0 is at y = +ry/2, so the sampling location of
(u, v) in the BEV map is (u, 1 - v).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bev_encoder import DeformableAttention
from data import from_uv, to_uv
from experts import RouterOutput, SparseExperts, SwiGLU

PAD_LOGIT = -1e4   # class logit of padding slots: sigmoid score 0, never a detection or a track


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """log(x / (1 - x)), with x clamped to [eps, 1 - eps] so that clipped points stay finite."""
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def bev_locations(points: Tensor) -> Tensor:
    """Normalised map points (..., 2) (u, v) -> sampling locations (x right, y down) (u, 1 - v)."""
    return torch.stack([points[..., 0], 1 - points[..., 1]], -1)


def move_polylines(points: Tensor, prev2curr: Tensor, roi) -> Tensor:
    """Reference polylines of the previous frame in the current ego frame.

    points (B, T, P, 2) normalised (u, v) in the previous frame; prev2curr (B, 4, 4) float64
    (lwmd.relative_pose). Points are on the ground (z = 0). Returns (B, T, P, 2) normalised,
    clipped to [0, 1] (MapTracker), in points' dtype.
    """
    xy = from_uv(points.double(), roi)                                       # metres
    R, t = prev2curr[:, None, :2, :2].to(points.device), prev2curr[:, None, :2, 3].to(points.device)
    moved = torch.einsum("btij,btpj->btpi", R.expand(-1, xy.shape[1], -1, -1), xy) + t[:, :, None]
    return to_uv(moved, roi).clamp(0, 1).to(points.dtype)


def noisy_pose(prev2curr: Tensor, yaw_std: float, xy_std: float) -> Tensor:
    """The relative pose that moves the track queries, with MapTracker's training noise
    (`add_noise_to_pose`: Gaussian noise on the Euler angles, std 0.08 rad, and on the x, y
    translation, std 0.25 m), so that the decoder learns to correct a pose that is slightly off.

    prev2curr (B, 4, 4) float64 -> (B, 4, 4): R Rz(n_yaw), t + (n_x, n_y, 0). MapTracker also noises
    pitch and roll; on ground points (z = 0) those move x, y only to second order, so only the yaw
    is noised here. Draws from torch's generator of prev2curr's device.
    """
    B, dev = prev2curr.shape[0], prev2curr.device
    yaw = torch.randn(B, dtype=torch.float64, device=dev) * yaw_std
    rz = torch.eye(4, dtype=torch.float64, device=dev).repeat(B, 1, 1)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = yaw.cos(), -yaw.sin(), yaw.sin(), yaw.cos()
    noisy = prev2curr @ rz
    noisy[:, :2, 3] += torch.randn(B, 2, dtype=torch.float64, device=dev) * xy_std
    return noisy


class PoseUpdate(nn.Module):
    """The track query's embedding update by the ego motion (MapTracker / StreamMapNet MotionMLP):

        e' = e + MLP([e, pose]),  pose = the top 3x4 of prev2curr, translation divided by rx/2.

    The output layer starts at zero, so a track query starts as its source's embedding.
    """

    def __init__(self, dim: int, roi):
        super().__init__()
        self.half_x = roi[0] / 2
        self.mlp = nn.Sequential(nn.Linear(dim + 12, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                 nn.Linear(dim, dim))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, embed: Tensor, prev2curr: Tensor) -> Tensor:
        """embed (B, T, D); prev2curr (B, 4, 4) float64 -> (B, T, D)."""
        pose = prev2curr[:, :3, :4].clone()
        pose[:, :, 3] /= self.half_x
        pose = pose.reshape(-1, 1, 12).to(embed).expand(-1, embed.shape[1], 12)
        return embed + self.mlp(torch.cat([embed, pose], -1))


@dataclass
class Tracks:
    """Track queries carried to the next frame (all detached), T = max_tracks slots."""

    embed: Tensor     # (B, T, D) last-layer embeddings of the propagated outputs
    points: Tensor    # (B, T, P, 2) their polylines, normalised, in the frame they were predicted in
    ids: Tensor       # (B, T) long persistent track ids, -1 on empty slots
    src: Tensor       # (B, T) long index of each in that frame's output, -1 on empty slots

    @property
    def mask(self) -> Tensor:
        """(B, T) bool, True for real tracks."""
        return self.ids >= 0


@dataclass
class Queries:
    """TQ(t) = [TQ_element(t-1), TQ_init], Q = max_tracks + num_queries."""

    embed: Tensor       # (B, Q, D)
    ref: Tensor         # (B, Q, P, 2) normalised reference polylines
    mask: Tensor        # (B, Q) bool, True for real queries
    prev_index: Tensor  # (B, Q) long, source index in the previous frame's output, -1 otherwise
    ids: Tensor         # (B, Q) long, track ids of track queries, -1 otherwise
    attn_mask: Tensor | None = None   # (Q, Q) bool self-attention mask, True = may not attend; None
                                      # = all may (levers/denoising.py sets it for its queries)


class DecoderLayer(nn.Module):
    """Sparse expert transformer layer: self-attn, norm, deformable BEV cross-attn, norm,
    sparse experts (or dense SwiGLU), norm."""

    def __init__(self, dim: int, heads: int, num_points: int, points_per_vertex: int, use_experts: bool,
                 hidden: int, num_experts: int, top_k: int, jitter_std: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = DeformableAttention(dim, heads, 1, num_points, points_per_vertex)
        self.ffn = (SparseExperts(dim, hidden, num_experts, top_k, jitter_std) if use_experts
                    else SwiGLU(dim, hidden))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(self, x: Tensor, pos: Tensor, ref: Tensor, mask: Tensor, bev: Tensor,
                attn_mask: Tensor | None = None) -> tuple[Tensor, RouterOutput | None]:
        """x, pos (B, Q, D); ref (B, Q, P, 2) normalised; mask (B, Q) bool; bev (B, D, H, W);
        attn_mask (Q, Q) bool or None (Queries.attn_mask)."""
        q = x + pos
        x = self.norms[0](x + self.self_attn(q, q, x, key_padding_mask=~mask, attn_mask=attn_mask,
                                             need_weights=False)[0])
        x = self.norms[1](x + self.cross_attn(x + pos, bev_locations(ref), [bev]))
        if isinstance(self.ffn, SparseExperts):
            y, router = self.ffn(x, mask)                                    # Eq. 4-6
        else:
            y, router = self.ffn(x), None
        return self.norms[2](x + y), router


class SparseExpertDecoder(nn.Module):
    """Tracking queries -> per-layer class logits and polylines (deep supervision)."""

    def __init__(self, cfg, phi: nn.Module | None = None, learned_refs: bool = True):
        """cfg: a ModelConfig; phi: the positional query's input map of a reference polyline (B, Q, P,
        2) -> (B, Q, phi.width), None for its 2P raw coordinates; learned_refs: the fresh queries'
        reference polylines are learned here (else the caller gives them to `queries`)."""
        super().__init__()
        D, P = cfg.dec_dim, cfg.num_points
        self.roi, self.num_points, self.max_tracks = cfg.roi, P, cfg.max_tracks
        self.input_proj = nn.Conv2d(cfg.bev_dim, D, 1)                       # BEV channels -> decoder width
        self.query_embed = nn.Embedding(cfg.num_queries, D)                  # TQ_init
        self.ref_embed = nn.Linear(D, 2 * P) if learned_refs else None      # its reference polyline
        self.pose_update = PoseUpdate(D, cfg.roi)
        self.phi = phi
        self.query_pos = nn.Sequential(nn.Linear(phi.width if phi is not None else 2 * P, D),
                                       nn.ReLU(inplace=True), nn.Linear(D, D))
        self.layers = nn.ModuleList(
            DecoderLayer(D, cfg.dec_heads, P, cfg.dec_points, cfg.use_experts, cfg.expert_hidden,
                         cfg.num_experts, cfg.top_k, cfg.jitter_std) for _ in range(cfg.decoder_layers))
        # heads shared by all layers (MapTracker's different_heads=False)
        self.cls_head = nn.Linear(D, cfg.num_classes)
        self.reg_head = nn.Sequential(nn.Linear(D, D), nn.ReLU(inplace=True), nn.Linear(D, D),
                                      nn.ReLU(inplace=True), nn.Linear(D, 2 * P))
        nn.init.constant_(self.cls_head.bias, -math.log((1 - 0.01) / 0.01))    # focal-loss prior 0.01
        nn.init.zeros_(self.reg_head[-1].weight)                             # first refinement: none
        nn.init.zeros_(self.reg_head[-1].bias)

    def queries(self, B: int, tracks: Tracks | None, prev2curr: Tensor | None,
                fresh_ref: Tensor | None = None) -> Queries:
        """TQ(t) for a batch of B. tracks: the previous frame's (samples without history must
        already have empty slots) or None; prev2curr (B, 4, 4) float64 when tracks is given;
        fresh_ref (B, N, P, 2): TQ_init's reference polylines, given exactly when they are not
        learned here (learned_refs=False)."""
        T, P, N = self.max_tracks, self.num_points, self.query_embed.num_embeddings
        if (fresh_ref is None) != (self.ref_embed is not None):
            raise ValueError("SparseExpertDecoder.queries: fresh_ref is given exactly when the decoder "
                             "learns no references of its own (learned_refs=False)")
        w = self.query_embed.weight
        fresh = w[None].expand(B, N, -1)
        if fresh_ref is None:
            fresh_ref = self.ref_embed(w).sigmoid().view(1, N, P, 2).expand(B, N, P, 2)
        fresh_ref = fresh_ref.to(w.dtype)
        dev = w.device
        if tracks is None:
            t_embed, t_ref = w.new_zeros(B, T, w.shape[1]), w.new_full((B, T, P, 2), 0.5)
            t_mask = torch.zeros(B, T, dtype=torch.bool, device=dev)
            t_src = t_ids = torch.full((B, T), -1, dtype=torch.long, device=dev)
        else:
            t_mask, t_src, t_ids = tracks.mask, tracks.src, tracks.ids
            t_embed = self.pose_update(tracks.embed, prev2curr) * t_mask[..., None]
            moved = move_polylines(tracks.points, prev2curr, self.roi)
            t_ref = torch.where(t_mask[..., None, None], moved, 0.5)
        minus = torch.full((B, N), -1, dtype=torch.long, device=dev)
        return Queries(embed=torch.cat([t_embed, fresh], 1), ref=torch.cat([t_ref, fresh_ref], 1),
                       mask=torch.cat([t_mask, torch.ones(B, N, dtype=torch.bool, device=dev)], 1),
                       prev_index=torch.cat([t_src, minus], 1), ids=torch.cat([t_ids, minus], 1))

    def forward(self, q: Queries, bev: Tensor) -> tuple[list[dict], list[RouterOutput], Tensor, Tensor]:
        """q: TQ(t); bev (B, C_bev, H, W) fused BEV.

        Returns the per-layer predictions [{"logits": (B, Q, 3), "points": (B, Q, P, 2), "embed":
        (B, Q, D) the layer's query features}], the router outputs (one per layer, empty when
        experts are off), the last layer's query features (B, Q, D) and the decoder-width BEV
        (B, D, H, W).
        """
        value = self.input_proj(bev)
        x, ref, mask = q.embed, q.ref, q.mask
        B, Q = mask.shape
        layers, routers = [], []
        for layer in self.layers:
            pos = self.query_pos(self.phi(ref) if self.phi is not None else ref.flatten(2))
            x, router = layer(x, pos, ref, mask, value, q.attn_mask)
            if router is not None:
                routers.append(router)
            delta = self.reg_head(x).view(B, Q, self.num_points, 2)
            points = (inverse_sigmoid(ref) + delta).sigmoid()                # iterative refinement
            logits = self.cls_head(x).masked_fill(~mask[..., None], PAD_LOGIT)
            layers.append({"logits": logits, "points": points, "embed": x})
            ref = points.detach()
        return layers, routers, x, value
