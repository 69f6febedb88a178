"""The 2D-to-BEV encoder in the BEVFormer manner, in plain PyTorch (no custom kernels).

Paper: "MapExpert", section "Architecture Overview" ("multi-scale features are then fed into a
2D-to-BEV transformer encoder [BEVFormer, MapTracker]. Our BEV queries are initialized with the
previously aligned BEV feature"). Facts: docs/references.md §6.

Each BEV cell is a pillar of `D` points at heights `pillar_z`. Every pillar point is projected
into every camera with `ego2img` (BEVFormer's `point_sampling`); a camera "sees" a cell when any
of its points lands in front of the camera and inside the image. Spatial cross-attention then
samples, for each (camera, seeing cell) pair, the image features around the projected points
with learned offsets and weights (deformable attention written with `grid_sample`), and the
cell's result is the average over the cameras that see it. Like BEVFormer, only the seeing
pairs are computed: per camera the seeing cells are gathered (padded to the largest count),
attended, and scattered back.

Layer order (BEVFormer): BEV mixing (here a residual 3x3 convolution in place of temporal
self-attention, since MapTracker's BEVFormer never passes prev_bev and its TSA degenerates to
self-attention over the current queries), norm, spatial cross-attention, norm, FFN, norm.

Normalised image / map coordinates for sampling are (x right, y down) in [0, 1] over the whole
feature map, `grid_sample(align_corners=False)`'s convention: a continuous pixel coordinate
u in [0, W_img) (pixel i covers [i, i+1)) is the location u / W_img.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lwmd import cell_centres

# --------------------------------------------------------------------------- deformable attention


def deformable_sample(values: list[Tensor], locations: Tensor, weights: Tensor) -> Tensor:
    """Multi-scale deformable attention core (mmcv's `multi_scale_deformable_attn_pytorch`):

        out[b, q, m] = sum_l sum_p  weights[b, q, m, l, p] * bilinear(values[l][b, m], loc[b, q, m, l, p])

    values: L maps (B, M, d, H_l, W_l) (M heads of d channels); locations (B, Q, M, L, P, 2),
    (x, y) in [0, 1] over each map; weights (B, Q, M, L, P). Outside the map the value is zero.
    Returns (B, Q, M * d).

    The samples are laid out (B*M, d, P, Q), the points before the queries, so that grid_sample
    runs along the long query axis and the weighted sum over the points reduces an outer
    dimension: on the CPU both are faster than with the P points last (docs/experiments.md,
    "The training step's rewrites").
    """
    B, Q, M, L, P, _ = locations.shape
    d = values[0].shape[2]
    grid = (2 * locations - 1).permute(0, 2, 3, 4, 1, 5)             # (B, M, L, P, Q, 2) in [-1, 1]
    w = weights.permute(0, 2, 3, 4, 1)                               # (B, M, L, P, Q)
    out = 0
    for lvl, v in enumerate(values):                                 # a few levels: a short loop
        s = F.grid_sample(v.flatten(0, 1), grid[:, :, lvl].reshape(B * M, P, Q, 2), mode="bilinear",
                          padding_mode="zeros", align_corners=False)  # (B*M, d, P, Q)
        out = out + (s * w[:, :, lvl].reshape(B * M, 1, P, Q)).sum(2)  # (B*M, d, Q)
    return out.view(B, M, d, Q).permute(0, 3, 1, 2).reshape(B, Q, M * d)


class DeformableAttention(nn.Module):
    """Deformable attention around R reference points per query (Deformable DETR / BEVFormer).

    Each query predicts, per head, level, reference point and sampling point, an offset (in
    pixels of that level's map) and a weight (softmax over levels x references x points per
    head). BEVFormer's SCA uses the D projected pillar points as references; the map decoder
    uses the 20 polyline vertices.
    """

    def __init__(self, dim: int, heads: int, levels: int, refs: int, points: int,
                 value_dim: int | None = None):
        super().__init__()
        if dim % heads:
            raise ValueError(f"DeformableAttention: dim {dim} must be divisible by heads {heads}")
        self.heads, self.levels, self.refs, self.points = heads, levels, refs, points
        n = heads * levels * refs * points
        self.sampling_offsets = nn.Linear(dim, n * 2)
        self.attention_weights = nn.Linear(dim, n)
        self.value_proj = nn.Conv2d(value_dim or dim, dim, 1)
        self.output_proj = nn.Linear(dim, dim)
        self._init_weights()

    def _init_weights(self) -> None:
        # BEVFormer init: every head starts looking in its own direction, point i at i+1 pixels;
        # equal attention weights
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads) * (2 * math.pi / self.heads)
        direction = torch.stack([theta.cos(), theta.sin()], -1)                      # (M, 2)
        direction = direction / direction.abs().max(-1, keepdim=True).values
        scale = torch.arange(1, self.points + 1, dtype=torch.float32)                # (P,)
        bias = direction[:, None, None, None, :] * scale[None, None, None, :, None]  # (M, 1, 1, P, 2)
        bias = bias.expand(self.heads, self.levels, self.refs, self.points, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: Tensor, refs: Tensor, maps: list[Tensor]) -> Tensor:
        """query (B, Q, C); refs (B, Q, R, 2) (x, y) in [0, 1]; maps: L maps (B, C_v, H_l, W_l).

        Returns (B, Q, C).
        """
        B, Q, C = query.shape
        M, L, R, P = self.heads, self.levels, self.refs, self.points
        if len(maps) != L or refs.shape != (B, Q, R, 2):
            raise ValueError(f"DeformableAttention: expected {L} maps and refs {(B, Q, R, 2)}, "
                             f"got {len(maps)} maps and refs {tuple(refs.shape)}")
        # offsets in pixels of each level -> [0, 1]: a factor 1 / (W_l, H_l) per output column (a
        # broadcast over small inner dimensions is many times slower on the CPU)
        size = torch.tensor([[m.shape[-1], m.shape[-2]] for m in maps], dtype=query.dtype,
                            device=query.device)                                   # (L, 2) = (W_l, H_l)
        scale = (1 / size)[None, :, None, None].expand(M, L, R, P, 2).reshape(-1)   # (M*L*R*P*2,)
        offsets = (self.sampling_offsets(query) * scale).view(B, Q, M * L, R, P * 2)
        loc = offsets + refs.repeat(1, 1, 1, P)[:, :, None]                         # (B, Q, M*L, R, P*2)
        w = self.attention_weights(query).view(B, Q, M, L * R * P).softmax(-1)
        values = [self.value_proj(m).view(B, M, C // M, *m.shape[-2:]) for m in maps]
        out = deformable_sample(values, loc.view(B, Q, M, L, R * P, 2), w.view(B, Q, M, L, R * P))
        return self.output_proj(out)


# --------------------------------------------------------------------------- pillars and projection


def pillar_points(roi, bev_h: int, bev_w: int, z_range, num_z: int) -> Tensor:
    """Ego-frame points of every BEV cell's pillar, (H*W, D, 3) float64, cells row-major.

    (x_j, y_i): the BEV cell centres (lwmd.cell_centres, docs/conventions.md "BEV layout"),
    z_k = z0 + (k + 0.5) (z1 - z0) / D  (BEVFormer's pillar anchors, evenly inside the range).
    """
    z0, z1 = z_range
    x, y = cell_centres(roi, bev_h, bev_w)
    z = z0 + (torch.arange(num_z, dtype=torch.float64) + 0.5) * ((z1 - z0) / num_z)
    yy, xx, zz = torch.meshgrid(y, x, z, indexing="ij")                             # (H, W, D)
    return torch.stack([xx, yy, zz], -1).reshape(bev_h * bev_w, num_z, 3)


def project_pillars(points: Tensor, ego2img: Tensor, image_hw: tuple[int, int],
                    eps: float = 1e-5) -> tuple[Tensor, Tensor]:
    """Project pillar points into every camera (BEVFormer `point_sampling`), one batched op.

    points (HW, D, 3) ego metres; ego2img (B, N, 4, 4) = K_pad @ inv(cam2ego); image_hw (H, W).
    Returns refs (B, N, HW, D, 2) float32, (u / W, v / H) with (u, v) the continuous pixel
    position, and visible (B, N, HW, D) bool: in front of the camera and inside the image.
    """
    HW, D, _ = points.shape
    p = torch.cat([points, torch.ones_like(points[..., :1])], -1).to(ego2img.device)  # (HW, D, 4)
    cam = torch.einsum("bnij,qdj->bnqdi", ego2img.double(), p)                      # (B, N, HW, D, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp_min(eps)[..., None]                             # pixels
    H, W = image_hw
    uv = uv / torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
    visible = (depth > eps) & (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv.float(), visible


# --------------------------------------------------------------------------- spatial cross-attention


class SpatialCrossAttention(nn.Module):
    """BEVFormer's SCA: deformable attention from each BEV cell into the cameras that see it,
    averaged over those cameras."""

    def __init__(self, dim: int, heads: int, levels: int, num_z: int, points_per_z: int):
        super().__init__()
        self.attn = DeformableAttention(dim, heads, levels, num_z, points_per_z)

    def forward(self, query: Tensor, refs: Tensor, visible: Tensor, feats: list[Tensor]) -> Tensor:
        """query (B, HW, C); refs (B, N, HW, D, 2); visible (B, N, HW, D);
        feats: L maps (B*N, C, H_l, W_l). Returns (B, HW, C), zero on cells no camera sees."""
        B, N, HW, D, _ = refs.shape
        C = query.shape[-1]
        sees = visible.any(-1)                                                        # (B, N, HW)
        count = sees.sum(-1)                                                          # (B, N)
        Lmax = max(int(count.max()), 1)
        # the seeing cells of each camera first, in cell order; Lmax slots per camera
        order = torch.argsort((~sees).to(torch.uint8), dim=-1, stable=True)[..., :Lmax]   # (B, N, Lmax)
        used = torch.arange(Lmax, device=query.device) < count[..., None]             # (B, N, Lmax)
        q = query[:, None].expand(B, N, HW, C).gather(2, order[..., None].expand(B, N, Lmax, C))
        r = refs.gather(2, order[..., None, None].expand(B, N, Lmax, D, 2))
        out = self.attn(q.reshape(B * N, Lmax, C), r.reshape(B * N, Lmax, D, 2), feats)
        out = out.view(B, N, Lmax, C) * used[..., None]
        slots = query.new_zeros(B, HW, C).scatter_add(                 # summed in the query's precision,
            1, order.reshape(B, N * Lmax, 1).expand(B, N * Lmax, C),   # also under autocast
            out.reshape(B, N * Lmax, C).to(query.dtype))
        return slots / sees.sum(1).clamp_min(1)[..., None]                            # mean over cameras


class BEVEncoderLayer(nn.Module):
    """Residual 3x3 conv (BEV mixing), norm, spatial cross-attention, norm, FFN, norm."""

    def __init__(self, dim: int, heads: int, levels: int, num_z: int, points_per_z: int, ffn_dim: int):
        super().__init__()
        self.mix = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.GELU())
        self.sca = SpatialCrossAttention(dim, heads, levels, num_z, points_per_z)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(inplace=True), nn.Linear(ffn_dim, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(self, x: Tensor, pos: Tensor, hw: tuple[int, int], refs: Tensor, visible: Tensor,
                feats: list[Tensor]) -> Tensor:
        """x, pos (B, HW, C); hw = (bev_h, bev_w); refs/visible/feats as SpatialCrossAttention."""
        B, HW, C = x.shape
        grid = x.transpose(1, 2).reshape(B, C, *hw)
        x = self.norms[0](x + self.mix(grid).flatten(2).transpose(1, 2))
        x = self.norms[1](x + self.sca(x + pos, refs, visible, feats))
        return self.norms[2](x + self.ffn(x))


class BEVEncoder(nn.Module):
    """Image features of N cameras -> BEV (B, C, bev_h, bev_w).

    BEV queries: a learned embedding per cell, replaced by the previous fused BEV aligned to the
    current ego frame wherever it is valid (the paper's "BEV queries are initialized with the
    previously aligned BEV feature", MapTracker's `prop_bev`). A learned positional embedding per
    cell is added where the queries predict their sampling offsets. Camera and level embeddings
    are added to the image features (BEVFormer's cams_embeds / level_embeds).
    """

    def __init__(self, *, roi, bev_h: int, bev_w: int, dim: int, layers: int, heads: int, levels: int,
                 num_cams: int, pillar_z, num_z: int, points_per_z: int, ffn_dim: int):
        """By keyword (ModelConfig's fields): roi (rx, ry) metres; the BEV grid bev_h x bev_w of dim
        channels; `layers` encoder layers of `heads` deformable heads over `levels` FPN levels of
        num_cams cameras; pillars of num_z anchors over pillar_z (low, high) metres, points_per_z
        sampling points each; the FFN's hidden width ffn_dim."""
        super().__init__()
        self.bev_h, self.bev_w, self.dim, self.num_cams = bev_h, bev_w, dim, num_cams
        self.register_buffer("pillars", pillar_points(roi, bev_h, bev_w, pillar_z, num_z), persistent=False)
        self.bev_embed = nn.Parameter(torch.randn(bev_h * bev_w, dim) * 0.02)
        self.bev_pos = nn.Parameter(torch.randn(bev_h * bev_w, dim) * 0.02)
        self.cam_embed = nn.Parameter(torch.randn(num_cams, dim) * 0.02)
        self.level_embed = nn.Parameter(torch.randn(levels, dim) * 0.02)
        self.layers = nn.ModuleList(BEVEncoderLayer(dim, heads, levels, num_z, points_per_z, ffn_dim)
                                    for _ in range(layers))

    def forward(self, feats: list[Tensor], ego2img: Tensor, image_hw: tuple[int, int],
                prev: Tensor | None = None, prev_valid: Tensor | None = None) -> Tensor:
        """feats: L maps (B*N, C, H_l, W_l); ego2img (B, N, 4, 4); image_hw (H_img, W_img);
        prev (B, C, bev_h, bev_w) aligned previous BEV and prev_valid (B, 1, bev_h, bev_w) bool,
        or None. Returns the BEV (B, C, bev_h, bev_w)."""
        B, N = ego2img.shape[:2]
        H, W, C = self.bev_h, self.bev_w, self.dim
        refs, visible = project_pillars(self.pillars, ego2img, image_hw)
        cams = self.cam_embed.view(1, N, C, 1, 1)
        feats = [(f.view(B, N, C, *f.shape[-2:]) + cams + lvl.view(1, 1, C, 1, 1)).flatten(0, 1)
                 for f, lvl in zip(feats, self.level_embed, strict=True)]
        x = self.bev_embed.expand(B, H * W, C)
        if prev is not None:
            prev_tokens = prev.flatten(2).transpose(1, 2)                             # (B, HW, C)
            x = torch.where(prev_valid.flatten(2).transpose(1, 2), prev_tokens, x)
        pos = self.bev_pos.expand(B, H * W, C)
        for layer in self.layers:
            x = layer(x, pos, (H, W), refs, visible, feats)
        return x.transpose(1, 2).reshape(B, C, H, W)
