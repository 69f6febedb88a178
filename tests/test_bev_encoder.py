"""Tests of the BEV encoder (bev_encoder.py), each against an oracle that does not use the code
under test: pinhole projection in numpy from the toy world's camera matrices, a linear coordinate
ramp (which bilinear sampling reproduces exactly), bilinear interpolation written out tap by tap,
a dense all-cameras reference.
"""
import math

import numpy as np
import torch

import data
from bev_encoder import DeformableAttention, SpatialCrossAttention, deformable_sample, project_pillars
from config import model_config
from mapexpert import MapExpert

torch.set_num_threads(1)


# --------------------------------------------------------------------------- projection


def test_pillar_points_project_where_the_camera_matrices_put_them(world):
    """Every ground pillar point of the toy BEV lands at the pixel the pinhole model of the toy
    world's cameras gives (numpy, from K and cam2ego), and the cross-attention, with zero
    offsets, samples exactly there: on a feature map holding each pixel's own (u, v) (a linear
    ramp, which bilinear sampling reproduces), the sampled value is (u, v), averaged over the
    cameras that see the cell."""
    cfg = model_config("toy")                      # one anchor per pillar, on the ground (z = 0)
    frame = world.frame(*world.scenes()[0][:1], 0)
    K, c2e = frame.intrinsics.numpy(), frame.cam2ego.numpy()
    Hs, Ws = world.image_size
    model = MapExpert(model_config("toy", image_size=(Hs, Ws)))
    pts = model.encoder.pillars.numpy()[:, 0]                                     # (HW, 3)
    assert np.allclose(pts[:, 2], 0)
    e2i = data.ego2img(frame.intrinsics, frame.cam2ego)[None].float()
    refs, visible = project_pillars(model.encoder.pillars, e2i, (Hs, Ws))
    uv_all, seen = [], []
    for n in range(len(K)):
        pc = (pts - c2e[n, :3, 3]) @ c2e[n, :3, :3]                                # camera coordinates
        uv = (pc[:, :2] / pc[:, 2:]) * K[n, [0, 1], [0, 1]] + K[n, :2, 2]          # pixels
        inside = (pc[:, 2] > 1e-5) & (uv > 0).all(1) & (uv < [Ws, Hs]).all(1)
        assert (visible[0, n, :, 0].numpy() == inside).all()
        got = refs[0, n, :, 0].double().numpy() * [Ws, Hs]
        assert np.abs(got[inside] - uv[inside]).max() < 1e-3                     # pixels
        uv_all.append(uv)
        seen.append(inside)
    assert np.stack(seen).any(0).mean() > 0.5                                    # most cells are seen

    # the cross-attention samples there: zero offsets, identity projections, a ramp map
    C, s = cfg.bev_dim, 4                                                          # a stride-4 map
    sca = SpatialCrossAttention(C, cfg.encoder_heads, 1, 1, cfg.points_per_anchor).double()
    a = sca.attn
    with torch.no_grad():
        a.sampling_offsets.bias.zero_()
        a.value_proj.weight.copy_(torch.eye(C)[:, :, None, None])
        a.value_proj.bias.zero_()
        a.output_proj.weight.copy_(torch.eye(C))
        a.output_proj.bias.zero_()
    h, w = Hs // s, Ws // s
    ramp = torch.zeros(len(K), C, h, w, dtype=torch.float64)
    ramp[:, 0] = ((torch.arange(w) + 0.5) * s)[None, None, :]                     # u of each feature pixel
    ramp[:, 1] = ((torch.arange(h) + 0.5) * s)[None, :, None]                     # v
    query = torch.randn(1, len(pts), C, dtype=torch.float64)
    # cells whose projections stay inside the ramp's linear part in every camera that sees them
    uv_all, seen = np.stack(uv_all), np.stack(seen)                                # (N, HW, 2), (N, HW)
    lin = ((uv_all > s / 2) & (uv_all < np.array([Ws, Hs]) - s / 2)).all(-1)
    ok = seen.any(0) & (lin | ~seen).all(0)
    with torch.no_grad():
        out = sca(query, refs.double(), visible, [ramp])[0, :, :2].numpy()        # (HW, 2)
    expect = (uv_all * seen[..., None]).sum(0) / np.maximum(seen.sum(0), 1)[:, None]
    assert ok.sum() > 100
    assert np.abs(out[ok] - expect[ok]).max() < 1e-4                           # pixels
    assert np.abs(out[~seen.any(0)]).max() == 0                                   # unseen cells: nothing


# --------------------------------------------------------------------------- deformable sampling


def slow_bilinear(img, x, y):
    """grid_sample(align_corners=False, zeros) at one location, tap by tap. img (d, H, W) float64;
    (x, y) in [0, 1] over the map: pixel coordinate x * W - 0.5."""
    d, H, W = img.shape
    px, py = x * W - 0.5, y * H - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(d, dtype=torch.float64)
    for xi, yi, wt in ((x0, y0, (x0 + 1 - px) * (y0 + 1 - py)), (x0 + 1, y0, (px - x0) * (y0 + 1 - py)),
                       (x0, y0 + 1, (x0 + 1 - px) * (py - y0)), (x0 + 1, y0 + 1, (px - x0) * (py - y0))):
        if 0 <= xi < W and 0 <= yi < H:
            out += wt * img[:, yi, xi]
    return out


def test_deformable_sampling_equals_explicit_bilinear_interpolation():
    g = torch.Generator().manual_seed(0)
    B, Q, M, d, P = 2, 3, 2, 4, 3
    sizes = [(5, 7), (3, 4)]
    values = [torch.randn(B, M, d, h, w, generator=g, dtype=torch.float64) for h, w in sizes]
    loc = torch.rand(B, Q, M, len(sizes), P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2   # some outside
    wts = torch.rand(B, Q, M, len(sizes), P, generator=g, dtype=torch.float64)
    got = deformable_sample(values, loc, wts)
    ref = torch.zeros(B, Q, M, d, dtype=torch.float64)
    for b in range(B):
        for q in range(Q):
            for m in range(M):
                for lvl in range(len(sizes)):
                    for p in range(P):
                        x, y = loc[b, q, m, lvl, p].tolist()
                        ref[b, q, m] += wts[b, q, m, lvl, p] * slow_bilinear(values[lvl][b, m], x, y)
    torch.testing.assert_close(got, ref.reshape(B, Q, M * d), rtol=1e-12, atol=1e-12)


def test_deformable_sampling_gradients_equal_finite_differences():
    """The backward of the sampling (values, locations, weights) against central differences,
    float64, at locations inside and outside the maps (torch.autograd.gradcheck)."""
    g = torch.Generator().manual_seed(1)
    B, Q, M, d, P = 1, 3, 2, 2, 2
    values = [torch.randn(B, M, d, h, w, generator=g, dtype=torch.float64, requires_grad=True)
              for h, w in ((4, 5), (2, 3))]
    loc = (torch.rand(B, Q, M, 2, P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2).requires_grad_()
    wts = torch.rand(B, Q, M, 2, P, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v0, v1, x, w: deformable_sample([v0, v1], x, w),
                                    (*values, loc, wts), eps=1e-6, atol=1e-7)


def test_deformable_attention_module_offsets_heads_and_weights_by_hand():
    """The module end to end against a loop: offsets in pixels of each level around each
    reference, softmax per head over levels x references x points, heads as channel groups."""
    torch.manual_seed(0)
    C, M, L, R, P = 8, 2, 2, 3, 2
    attn = DeformableAttention(C, M, L, R, P).double()
    with torch.no_grad():
        for p_ in attn.parameters():
            p_.normal_(0, 0.3)
    B, Q = 1, 2
    query = torch.randn(B, Q, C, dtype=torch.float64)
    refs = torch.rand(B, Q, R, 2, dtype=torch.float64)
    maps = [torch.randn(B, C, 4, 6, dtype=torch.float64), torch.randn(B, C, 2, 3, dtype=torch.float64)]
    got = attn(query, refs, maps)
    W_off, b_off = attn.sampling_offsets.weight, attn.sampling_offsets.bias
    W_att, b_att = attn.attention_weights.weight, attn.attention_weights.bias
    vals = [torch.einsum("oc,chw->ohw", attn.value_proj.weight[:, :, 0, 0], m[0])
            + attn.value_proj.bias[:, None, None] for m in maps]
    ref = torch.zeros(Q, C, dtype=torch.float64)
    for q in range(Q):
        off = (W_off @ query[0, q] + b_off).view(M, L, R, P, 2)
        logit = (W_att @ query[0, q] + b_att).view(M, L * R * P)
        prob = torch.softmax(logit, -1).view(M, L, R, P)
        for m in range(M):
            for lvl, v in enumerate(vals):
                h, w = v.shape[-2:]
                for r in range(R):
                    for p in range(P):
                        x = refs[0, q, r, 0] + off[m, lvl, r, p, 0] / w
                        y = refs[0, q, r, 1] + off[m, lvl, r, p, 1] / h
                        chans = slice(m * C // M, (m + 1) * C // M)
                        ref[q, chans] += prob[m, lvl, r, p] * slow_bilinear(v[chans], x.item(), y.item())
    ref = ref @ attn.output_proj.weight.T + attn.output_proj.bias
    torch.testing.assert_close(got[0], ref, rtol=1e-10, atol=1e-10)


def test_cross_attention_equals_dense_all_cameras_reference():
    """Gathering the seeing cells per camera and scattering back equals running every
    (camera, cell) pair and taking the masked mean over cameras."""
    torch.manual_seed(0)
    B, N, HW, D, C = 2, 3, 10, 2, 8
    sca = SpatialCrossAttention(C, 2, 2, D, 2).double()
    with torch.no_grad():
        sca.attn.attention_weights.weight.normal_(0, 0.5)
    query = torch.randn(B, HW, C, dtype=torch.float64)
    refs = torch.rand(B, N, HW, D, 2, dtype=torch.float64)
    visible = torch.rand(B, N, HW, D) < 0.4
    feats = [torch.randn(B * N, C, h, w, dtype=torch.float64) for h, w in ((4, 5), (2, 3))]
    got = sca(query, refs, visible, feats)
    dense = sca.attn(query[:, None].expand(B, N, HW, C).reshape(B * N, HW, C), refs.reshape(B * N, HW, D, 2),
                     feats).view(B, N, HW, C)
    sees = visible.any(-1)
    expect = (dense * sees[..., None]).sum(1) / sees.sum(1).clamp_min(1)[..., None]
    torch.testing.assert_close(got, expect, rtol=1e-12, atol=1e-12)
