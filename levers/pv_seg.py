"""Perspective-view segmentation: an auxiliary head on the image features that predicts, in every
camera, where the map elements are seen. Training only.

A departure from MapExpert (off in every paper preset, ModelConfig.pv_seg): the `pv_seg`
auxiliary loss of MapTRv2 (hustvl/MapTR, branch maptrv2; docs/references.md §12), one of the
dense losses its 24-epoch recipe adds. It trains the backbone and FPN from the cameras' side:
the BEV segmentation (seg_head.SegHead) reaches them only through the BEV encoder.

Head (`PVSegHead`): a 1x1 convolution of the FPN's finest level to one logit per class
(MapTRv2: conv3x3-ReLU-conv1x1 on its single level, one class-agnostic channel in its nuScenes
config; here one channel per class, as the BEV segmentation).

Ground truth (`pv_targets`): every ground-truth element, a polyline on the ground (z = 0,
docs/conventions.md "Coordinates"), is projected into each camera with ego2img and drawn on the
feature grid: a feature cell is 1 when its centre lies within half a cell diagonal of the
projected polyline, the BEV rasters' rule (levers.mask_head.element_rasters) on the image (MapTRv2 draws
its lines one pixel thick with OpenCV; rings are drawn as their outline, as there). A projection
keeps straight lines straight, so each segment is projected by its ends, after cutting off its
part behind the camera: the homogeneous image point ego2img @ [x, y, 0, 1] is linear along the
segment, and its third entry is the depth, so the cut at depth NEAR is exact. Pixel coordinates
map onto the feature grid by the ratio of the sizes: pixel u of an image W wide is u * w / W on a
map w wide (the convention of bev_encoder.project_pillars and grid_sample(align_corners=False)).

Loss (`pv_seg_loss`): the mean binary cross-entropy over all cells, cameras and classes
(MapTRv2: BCE with pos_weight 1, weight 2.0) and the dice loss per (sample, camera, class),
averaged (this project's addition, as MapTracker adds dice to its BEV segmentation).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from levers.mask_head import dice_per_mask, near_segments

NEAR = 0.1    # metres: segments are cut at this depth in front of the camera before projecting


class PVSegHead(nn.Module):
    """The FPN's finest level -> per-class logits of every camera (sigmoid, prior 0.01)."""

    def __init__(self, dim: int, num_classes: int):
        super().__init__()
        self.out = nn.Conv2d(dim, num_classes, 1)
        nn.init.constant_(self.out.bias, -math.log((1 - 0.01) / 0.01))

    def forward(self, feat: Tensor, B: int) -> Tensor:
        """feat (B * N, C, h, w), cameras of a sample consecutive -> (B, N, num_classes, h, w)."""
        x = self.out(feat)
        return x.view(B, -1, *x.shape[1:])


def project_segments(points: Tensor, ego2feat: Tensor, near: float = NEAR) -> tuple[Tensor, Tensor, Tensor]:
    """The segments of ground polylines in every camera, cut at depth `near`.

    points (B, E, P, 2) ego metres on the ground (z = 0); ego2feat (B, N, 4, 4): ego to the
    camera's grid, its third row giving the depth in metres (data.ego2img, rescaled).
    Returns a, b (B, N, E, P-1, 2) float64 grid coordinates of each segment's ends, and in_front
    (B, N, E, P-1) bool: whether any part of the segment is deeper than `near` (else a, b are
    meaningless).
    """
    pts = points.double()
    hom = torch.cat([pts, torch.zeros_like(pts[..., :1]), torch.ones_like(pts[..., :1])], -1)   # (B, E, P, 4)
    c = torch.einsum("bnij,bepj->bnepi", ego2feat.double(), hom)[..., :3]      # (B, N, E, P, 3)
    c0, c1 = c[..., :-1, :], c[..., 1:, :]                                      # segment ends
    d0, d1 = c0[..., 2:], c1[..., 2:]
    # the point at depth `near` on the segment, where it crosses (the linear homogeneous point)
    t = ((near - d0) / torch.where(d1 != d0, d1 - d0, torch.ones_like(d0))).clamp(0, 1)
    cut = c0 + t * (c1 - c0)
    c0, c1 = torch.where(d0 < near, cut, c0), torch.where(d1 < near, cut, c1)
    in_front = ((d0 >= near) | (d1 >= near))[..., 0]
    a = c0[..., :2] / c0[..., 2:].clamp_min(near)
    b = c1[..., :2] / c1[..., 2:].clamp_min(near)
    return a, b, in_front


def feature_scale(ego2img: Tensor, image_hw: tuple[int, int], feat_hw: tuple[int, int]) -> Tensor:
    """ego2img (B, N, 4, 4) for images image_hw (H, W) -> the same projection onto a grid of
    feat_hw (h, w) cells over the image: u -> u * w / W, v -> v * h / H."""
    scale = torch.ones(4, dtype=torch.float64, device=ego2img.device)
    scale[0], scale[1] = feat_hw[1] / image_hw[1], feat_hw[0] / image_hw[0]
    return scale[:, None] * ego2img.double()


def element_pixels(points: Tensor, ego2img: Tensor, image_hw: tuple[int, int],
                   feat_hw: tuple[int, int]) -> Tensor:
    """Where each element is seen: (B, N, E, h, w) bool, the feature cells whose centre lies within
    half a cell diagonal of the element's projected polyline. points (B, E, P, 2) ego metres;
    ego2img (B, N, 4, 4) for images of image_hw (H, W); feat_hw (h, w)."""
    h, w = feat_hw
    a, b, in_front = project_segments(points, feature_scale(ego2img, image_hw, feat_hw))
    jj, ii = torch.meshgrid(torch.arange(w, dtype=torch.float64, device=points.device) + 0.5,
                            torch.arange(h, dtype=torch.float64, device=points.device) + 0.5, indexing="xy")
    cells = torch.stack([jj, ii], -1).reshape(h * w, 2)                           # (u, v) of each centre
    near = near_segments(cells, a, b, math.sqrt(2) / 2, in_front)
    return near.view(*near.shape[:-1], h, w)


def pv_targets(points: Tensor, labels: Tensor, valid: Tensor, ego2img: Tensor, image_hw: tuple[int, int],
               feat_hw: tuple[int, int], num_classes: int) -> Tensor:
    """The perspective-view ground truth (B, N, num_classes, h, w) float in {0, 1}: channel c is
    the union of element_pixels over the real (valid) elements of class c.
    points (B, E, P, 2) metres; labels (B, E) long; valid (B, E) bool; the rest as element_pixels."""
    seen = element_pixels(points, ego2img, image_hw, feat_hw) & valid[:, None, :, None, None]
    one_hot = F.one_hot(labels, num_classes).to(torch.float64)                  # (B, E, C)
    hits = torch.einsum("bnehw,bec->bnchw", seen.to(torch.float64), one_hot)
    return (hits > 0).float()


def pv_seg_loss(logits: Tensor, points: Tensor, labels: Tensor, valid: Tensor, ego2img: Tensor,
                image_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """(BCE, dice) of the perspective-view logits (B, N, C, h, w) (FrameOutput.levers["pv_seg"]) against
    pv_targets of the frame's elements (points (B, E, P, 2) metres, labels, valid (B, E)) seen by
    its cameras (ego2img (B, N, 4, 4) for images of image_hw (H, W)). BCE: mean over every cell;
    dice: mean over (sample, camera, class)."""
    target = pv_targets(points, labels, valid, ego2img, image_hw, logits.shape[-2:], logits.shape[2])
    target = target.to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, target)
    return bce, dice_per_mask(logits.flatten(0, 2), target.flatten(0, 2)).mean()
