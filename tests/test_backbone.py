"""Tests of the image backbone (backbone.py) against oracles that do not use the code under test:
the parameter counts torchvision publishes for its ResNets, the stride table of a ResNet worked
out by hand, residual blocks that start as the identity, and the FPN's top-down sum written out
with numpy's nearest-neighbour repeat.
"""
import numpy as np
import pytest
import torch
from torch import nn

from backbone import FPN, ImageBackbone, ResNet

torch.set_num_threads(1)


@pytest.mark.parametrize("depth, published", [(18, 11_689_512), (50, 25_557_032)])
def test_resnet_parameters_equal_torchvisions_published_counts(depth, published):
    """torchvision's model pages give num_params 11,689,512 (resnet18) and 25,557,032 (resnet50),
    which include the 1000-class classifier (512 or 2048 inputs) that this backbone does not have.
    Equal counts mean the same stem, blocks, widths and shortcut projections."""
    classifier = {18: 512, 50: 2048}[depth] * 1000 + 1000
    assert sum(p.numel() for p in ResNet(depth).parameters()) == published - classifier


@pytest.mark.parametrize("depth, expansion", [(10, 1), (50, 4)])
def test_stage_outputs_follow_the_stride_table(depth, expansion):
    """Stage s of a width-8 ResNet on a 64 x 128 image: 8 * 2^s * expansion channels at stride
    4 * 2^s, i.e. 16 x 32, 8 x 16, 4 x 8, 2 x 4 cells."""
    net = ResNet(depth, width=8).eval()
    with torch.no_grad():
        outs = net(torch.rand(2, 3, 64, 128))
    want = [(2, 8 * 2 ** s * expansion, 16 // 2 ** s, 32 // 2 ** s) for s in range(4)]
    assert [tuple(o.shape) for o in outs] == want
    assert net.strides == [4, 8, 16, 32] and net.out_channels == [w[1] for w in want]


@pytest.mark.parametrize("depth", [18, 50])
def test_every_block_with_an_identity_shortcut_starts_as_the_identity(depth):
    """The last BatchNorm of each residual body starts at zero: a block whose shortcut is the
    identity then returns relu(x) = x on the non-negative output of the block before it."""
    net = ResNet(depth, width=8).eval()
    x = torch.rand(1, 8 * (4 if depth == 50 else 1), 16, 16)
    blocks = list(net.stages[0][1:])
    assert blocks and all(isinstance(b.shortcut, nn.Identity) for b in blocks)
    with torch.no_grad():
        for block in blocks:
            assert torch.equal(block(x), x)


def test_fpn_adds_each_coarser_level_upsampled_by_repetition():
    """Identity laterals and output convolutions (centre tap 1): level i is x_i + up(level i+1),
    with up the 2 x 2 nearest-neighbour repeat, computed here with numpy."""
    D = 3
    fpn = FPN([D, D, D], D)
    with torch.no_grad():
        for lat, out in zip(fpn.lateral, fpn.output, strict=True):
            lat.weight.copy_(torch.eye(D)[:, :, None, None])
            lat.bias.zero_()
            out.weight.zero_()
            out.weight[:, :, 1, 1] = torch.eye(D)
            out.bias.zero_()
    g = torch.Generator().manual_seed(0)
    feats = [torch.randn(1, D, 8 >> i, 12 >> i, generator=g, dtype=torch.float64) for i in range(3)]
    with torch.no_grad():
        got = fpn.double()(feats)
    x = [f[0].numpy() for f in feats]

    def up(a):
        return a.repeat(2, axis=1).repeat(2, axis=2)
    top = x[2]
    mid = x[1] + up(top)
    fine = x[0] + up(mid)
    for level, want in zip(got, (fine, mid, top), strict=True):
        np.testing.assert_allclose(level[0].numpy(), want, rtol=0, atol=1e-12)


def test_image_backbone_gives_fpn_maps_at_strides_8_16_32():
    """MapTracker's setting: the last 3 of 4 stages into the FPN, every map of the FPN's width."""
    bb = ImageBackbone(depth=10, width=8, num_stages=4, fpn_levels=3, fpn_dim=16).eval()
    with torch.no_grad():
        maps = bb(torch.rand(1, 3, 64, 128))
    assert bb.strides == [8, 16, 32]
    assert [tuple(m.shape) for m in maps] == [(1, 16, 8, 16), (1, 16, 4, 8), (1, 16, 2, 4)]
    with pytest.raises(ValueError, match="fpn_levels"):
        ImageBackbone(depth=10, width=8, num_stages=2, fpn_levels=3, fpn_dim=16)
    with pytest.raises(ValueError, match="backbone_depth"):
        ResNet(20)


def test_the_channels_last_backbone_computes_what_the_standard_layout_does():
    """The backbone keeps its weights and activations channels last (a speed choice): its maps and
    every gradient equal those of the same weights in the standard layout, float64."""
    torch.manual_seed(0)
    bb = ImageBackbone(depth=50, width=8, num_stages=4, fpn_levels=3, fpn_dim=16).double()
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in bb.parameters() if p.dim() == 4)
    ref = ImageBackbone(depth=50, width=8, num_stages=4, fpn_levels=3, fpn_dim=16).double()
    ref.load_state_dict(bb.state_dict())
    ref.to(memory_format=torch.contiguous_format)
    ref.forward = lambda x: ref.fpn(ref.resnet(x)[ref.first:])       # no conversion: the standard layout
    images = torch.rand(2, 3, 64, 96, dtype=torch.float64)
    outs = [net(images) for net in (bb, ref)]
    assert all(m.is_contiguous(memory_format=torch.channels_last) for m in outs[0])
    assert all(m.is_contiguous() for m in outs[1])
    for got, want in zip(*outs, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    weights = [torch.randn_like(m) for m in outs[1]]
    for maps in outs:
        sum((m * w).sum() for m, w in zip(maps, weights, strict=True)).backward()
    for (name, p), q in zip(bb.named_parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-10, atol=1e-12, msg=name)
