"""The LiDAR BEV branch (PointPillars-style) and the camera + LiDAR fuser: the paper's Table 7.

Paper: "Modality Evaluation" (Table 7) trains MapExpert on LiDAR and on camera + LiDAR, and does
not say how its LiDAR BEV is made. This project takes PointPillars' pillar encoder (Lang et al.,
CVPR 2019) in plain PyTorch and MapTR's fuser (docs/references.md §11). One frame:

    points (B, P, 4): x, y, z (ego metres), intensity in [0, 1]; padding marked by a mask (B, P)
        --grouped into pillars: the cells of a grid `scale` times finer than the BEV's, on the
          same layout (docs/conventions.md, "BEV layout"); points outside the ROI or lidar_z dropped-->
    per point 9 features: x, y, z, intensity, offsets from its pillar's mean (3) and from its
          pillar's centre (2)
        --Linear-BN-ReLU (a PointNet of one layer), max over the points of each pillar-->
    pillar grid (B, C, scale*H, scale*W), zero where a pillar has no point
        --conv3x3-BN-ReLU, a stride-`scale` conv to the BEV grid, conv3x3-->  L_t (B, bev_dim, H, W)

`model.modality` (mapexpert.py) picks F_t: "camera" (the paper's model), "lidar" (L_t) or "fusion"
(ConvFuser: concat(camera F_t, L_t) -> conv3x3-BN-ReLU, as MapTR's). The rest of the model (LWMD,
decoder, heads) is unchanged. The branch reads one sweep per frame, where MapTR's fusion stacks 10
(and voxelises them for a sparse 3-D encoder): pillars are what plain PyTorch does well.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

POINT_FEATURES = 9  # x, y, z, intensity, offsets from the pillar mean (3) and from its centre (2)


def pillar_index(xy: Tensor, roi: tuple[float, float], shape: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The pillar of each point on a (h, w) grid over the ROI, on docs/conventions.md's "BEV layout":
    column j = floor((x + rx/2) w / rx) (x forward), row i = floor((ry/2 - y) h / ry) (y left).

    xy (..., 2) ego metres -> (flat index i * w + j (...,) long, inside the grid (...,) bool).
    """
    (rx, ry), (h, w) = roi, shape
    j = torch.floor((xy[..., 0] + rx / 2) * (w / rx)).long()
    i = torch.floor((ry / 2 - xy[..., 1]) * (h / ry)).long()
    inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
    return i * w + j, inside


class PillarBEV(nn.Module):
    """A sweep of points -> L_t (B, bev_dim, bev_h, bev_w) (the module docstring's diagram).

    roi (rx, ry) metres; bev_hw the BEV grid; scale: pillars per BEV cell along each axis;
    z_range (low, high): points kept, metres; dim: pillar feature channels C (PointPillars 64).
    """

    def __init__(self, roi: tuple[float, float], bev_hw: tuple[int, int], bev_dim: int, dim: int,
                 scale: int, z_range: tuple[float, float]):
        super().__init__()
        self.roi, self.z_range, self.dim = tuple(roi), tuple(z_range), dim
        self.grid = (bev_hw[0] * scale, bev_hw[1] * scale)
        self.point_net = nn.Linear(POINT_FEATURES, dim, bias=False)
        self.point_norm = nn.BatchNorm1d(dim)
        self.convs = nn.Sequential(
            nn.Conv2d(dim, dim, 3, padding=1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True),
            nn.Conv2d(dim, bev_dim, scale, stride=scale, bias=False), nn.BatchNorm2d(bev_dim),
            nn.ReLU(inplace=True), nn.Conv2d(bev_dim, bev_dim, 3, padding=1))

    def point_features(self, points: Tensor, pillar: Tensor, num_pillars: int) -> Tensor:
        """The 9 features (N, 9) of N points (N, 4) whose pillars are `pillar` (N,) (flat indices
        over the batch, < num_pillars): the point, its offset from its pillar's mean, from its centre."""
        count = points.new_zeros(num_pillars).index_add_(0, pillar, points.new_ones(len(points)))
        total = points.new_zeros(num_pillars, 3).index_add_(0, pillar, points[:, :3])
        mean = total / count.clamp(min=1)[:, None]
        (rx, ry), (h, w) = self.roi, self.grid
        j, i = (pillar % w).to(points.dtype), ((pillar // w) % h).to(points.dtype)   # "BEV layout"
        centre = torch.stack([-rx / 2 + (j + 0.5) * (rx / w), ry / 2 - (i + 0.5) * (ry / h)], -1)
        return torch.cat([points, points[:, :3] - mean[pillar], points[:, :2] - centre], -1)

    def scatter(self, points: Tensor, mask: Tensor) -> Tensor:
        """points (B, P, 4), mask (B, P) True for real points -> the pillar grid (B, C, h, w):
        per pillar, the max over its points of ReLU(BN(Linear(features))); empty pillars are 0."""
        B = points.shape[0]
        h, w = self.grid
        cell, inside = pillar_index(points[..., :2], self.roi, self.grid)         # (B, P)
        z = points[..., 2]
        keep = mask & inside & (z >= self.z_range[0]) & (z < self.z_range[1])
        batch = torch.arange(B, device=points.device)[:, None].expand_as(cell)
        pillar = (batch * (h * w) + cell)[keep]                                    # (N,)
        grid = points.new_zeros(B * h * w, self.dim)
        if len(pillar) > 1:  # BatchNorm needs two values; one point alone would normalise to 0 anyway
            feats = self.point_features(points[keep], pillar, B * h * w)               # (N, 9)
            f = torch.relu(self.point_norm(self.point_net(feats)))                       # (N, C)
            # ReLU features are >= 0, so the max over a pillar's points with 0 is their max (PointNet)
            grid = grid.scatter_reduce(0, pillar[:, None].expand_as(f), f, "amax", include_self=True)
        return grid.view(B, h, w, self.dim).permute(0, 3, 1, 2)

    def forward(self, points: Tensor, mask: Tensor) -> Tensor:
        """points (B, P, 4) x, y, z, intensity; mask (B, P) -> L_t (B, bev_dim, bev_h, bev_w)."""
        return self.convs(self.scatter(points, mask))


class ConvFuser(nn.Module):
    """Camera and LiDAR BEVs (B, C, H, W) each -> one (B, C, H, W): concat, conv3x3-BN-ReLU (MapTR)."""

    def __init__(self, dim: int):
        super().__init__()
        self.mix = nn.Sequential(nn.Conv2d(2 * dim, dim, 3, padding=1, bias=False), nn.BatchNorm2d(dim),
                                 nn.ReLU(inplace=True))

    def forward(self, camera: Tensor, lidar: Tensor) -> Tensor:
        return self.mix(torch.cat([camera, lidar], 1))
