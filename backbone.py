"""Image backbone: a ResNet built from basic or bottleneck blocks, and an FPN, from scratch.

Paper: "MapExpert", section "Architecture Overview" ("we extract multi-scale image features
using ResNet and FPN"); the implementation details follow MapTracker (ResNet-50, FPN with 3
levels of 256 channels at strides 8, 16, 32). No weights are downloaded: every layer starts
from its initialisation here (He et al. 2016 for the ResNet, Lin et al. 2017 for the FPN).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# depth -> (block type, blocks per stage); the standard ResNet table plus a tiny depth 10
RESNET_DEPTHS = {
    10: ("basic", (1, 1, 1, 1)),
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}


def conv_bn(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    """k x k convolution (no bias, 'same' padding) followed by BatchNorm."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN plus the shortcut (identity or 1x1 strided projection)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn(cin, width, 3, stride), nn.ReLU(inplace=True),
                                  conv_bn(width, cout, 3))
        self.shortcut = conv_bn(cin, cout, 1, stride) if stride != 1 or cin != cout else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 reduce - 3x3 (strided) - 1x1 expand (x4), plus the shortcut (ResNet-50 and deeper)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn(cin, width, 1), nn.ReLU(inplace=True),
                                  conv_bn(width, width, 3, stride), nn.ReLU(inplace=True),
                                  conv_bn(width, cout, 1))
        self.shortcut = conv_bn(cin, cout, 1, stride) if stride != 1 or cin != cout else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


class ResNet(nn.Module):
    """Stem (7x7 stride 2 + 3x3 max-pool stride 2) and `num_stages` stages of residual blocks.

    Stage s (0-based) has width `width * 2**s` and stride 4 * 2**s in the image.
    forward returns every stage's output, finest first.
    """

    def __init__(self, depth: int, width: int = 64, num_stages: int = 4):
        super().__init__()
        if depth not in RESNET_DEPTHS:
            raise ValueError(f"ResNet: backbone_depth must be one of {sorted(RESNET_DEPTHS)}, got {depth}")
        if not 1 <= num_stages <= 4:
            raise ValueError(f"ResNet: backbone_stages must be in [1, 4], got {num_stages}")
        kind, blocks = RESNET_DEPTHS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.stem = nn.Sequential(conv_bn(3, width, 7, 2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        self.stages = nn.ModuleList()
        self.out_channels: list[int] = []
        self.strides: list[int] = []
        cin = width
        for s in range(num_stages):
            w = width * 2 ** s
            layers = [block(cin if i == 0 else w * block.expansion, w, 2 if (i == 0 and s > 0) else 1)
                      for i in range(blocks[s])]
            self.stages.append(nn.Sequential(*layers))
            cin = w * block.expansion
            self.out_channels.append(cin)
            self.strides.append(4 * 2 ** s)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # zero the last BN of each residual body: every block starts as the identity, which is
        # what lets a from-scratch ResNet train quickly (Goyal et al. 2017)
        for m in self.modules():
            if isinstance(m, (BasicBlock, Bottleneck)):
                nn.init.zeros_(m.body[-1][1].weight)

    def forward(self, x: Tensor) -> list[Tensor]:
        """x: (B, 3, H, W) -> [(B, C_s, H / stride_s, W / stride_s) for each stage]."""
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class FPN(nn.Module):
    """Feature pyramid: 1x1 laterals, top-down nearest upsampling + add, 3x3 output convs.

    in_channels: channels of the backbone levels used (finest first); every output has `dim`.
    """

    def __init__(self, in_channels: list[int], dim: int):
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(dim, dim, 3, padding=1) for _ in in_channels)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        """feats: [(B, C_l, H_l, W_l)] finest first -> [(B, dim, H_l, W_l)] finest first."""
        x = [lat(f) for lat, f in zip(self.lateral, feats, strict=True)]
        for i in range(len(x) - 2, -1, -1):                  # top-down: coarse into fine
            x[i] = x[i] + F.interpolate(x[i + 1], size=x[i].shape[-2:], mode="nearest")
        return [out(f) for out, f in zip(self.output, x, strict=True)]


class ImageBackbone(nn.Module):
    """ResNet + FPN on the last `fpn_levels` stages. Output strides: `self.strides`."""

    def __init__(self, depth: int, width: int, num_stages: int, fpn_levels: int, fpn_dim: int):
        super().__init__()
        self.resnet = ResNet(depth, width, num_stages)
        if not 1 <= fpn_levels <= num_stages:
            raise ValueError(f"ImageBackbone: fpn_levels must be in [1, backbone_stages={num_stages}], "
                             f"got {fpn_levels}")
        self.first = num_stages - fpn_levels
        self.fpn = FPN(self.resnet.out_channels[self.first:], fpn_dim)
        self.strides = self.resnet.strides[self.first:]
        # channels last (NHWC in memory), weights and activations: oneDNN's convolutions run faster in
        # it on the CPU (docs/benchmarks.md, "The training step"); the shapes and values are the same
        self.to(memory_format=torch.channels_last)

    def forward(self, images: Tensor) -> list[Tensor]:
        """images: (B, 3, H, W) -> fpn_levels maps (B, fpn_dim, H / s, W / s), finest first, in the
        channels-last memory format."""
        return self.fpn(self.resnet(images.contiguous(memory_format=torch.channels_last))[self.first:])
