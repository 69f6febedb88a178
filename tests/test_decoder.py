"""Tests of the sparse expert tracking decoder (decoder.py), each against an oracle that does not
use the code under test: a BEV holding each cell's own coordinates, the toy world's own element
geometry in consecutive frames, hand-made ego motions, perturbation of padding, a planted score map.
"""
import dataclasses

import numpy as np
import torch
from conftest import HAND_POSES, small_model

import data
import decoder
from config import model_config
from decoder import PAD_LOGIT, Tracks, bev_locations, inverse_sigmoid, move_polylines
from lwmd import relative_pose
from mapexpert import MapExpert

torch.set_num_threads(1)


# --------------------------------------------------------------------------- cross-attention at the vertices


def test_polyline_vertices_sample_the_bev_cell_under_them():
    """The decoder's cross-attention (zero offsets, identity projections) at a polyline's vertices,
    on a BEV holding each cell's own docs/conventions.md coordinates (u_j = (j + 0.5) / W from x, and
    v_i = (y_i + ry/2) / ry with row 0 at y = +ry/2), returns the vertices' mean (u, v)."""
    cfg = model_config("toy")
    H, W, D, P = cfg.bev_h, cfg.bev_w, cfg.dec_dim, cfg.num_points
    attn = MapExpert(cfg).decoder.layers[0].cross_attn.double()
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
        attn.value_proj.weight.copy_(torch.eye(D)[:, :, None, None])
        attn.value_proj.bias.zero_()
        attn.output_proj.weight.copy_(torch.eye(D))
        attn.output_proj.bias.zero_()
    rx, ry = cfg.roi
    y = ry / 2 - (torch.arange(H, dtype=torch.float64) + 0.5) * ry / H                  # row centres, metres
    bev = torch.zeros(1, D, H, W, dtype=torch.float64)
    bev[0, 0] = ((torch.arange(W, dtype=torch.float64) + 0.5) / W)[None, :]
    bev[0, 1] = ((y + ry / 2) / ry)[:, None]
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor([0.5 / W, 0.5 / H], dtype=torch.float64)                           # linear part
    pts = lo + torch.rand(1, 5, P, 2, generator=g, dtype=torch.float64) * (1 - 2 * lo)   # (1, Q, P, 2)
    with torch.no_grad():
        out = attn(torch.randn(1, 5, D, dtype=torch.float64), bev_locations(pts), [bev])[0, :, :2]
    torch.testing.assert_close(out, pts[0].mean(1), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- tracking queries


def test_propagated_reference_polyline_lands_on_the_same_world_element(world):
    """A polyline of frame t, moved by the relative ego pose, is where the toy world puts the same
    element (same instance id, fully inside both ROIs, so unclipped) in frame t+1."""
    roi = world.roi
    rx, ry = roi

    def norm(points):   # docs/conventions.md's normalised (u, v) of the 20-point form
        return torch.from_numpy((data.resample_polyline(points) + [rx / 2, ry / 2]) / [rx, ry])

    checked = 0
    for scene, n in world.scenes():
        for t in range(n - 1):
            a, b = world.elements(scene, t), world.elements(scene, t + 1)
            p2c = relative_pose(torch.from_numpy(world.ego2global(scene, t))[None],
                                torch.from_numpy(world.ego2global(scene, t + 1))[None])
            for ea in a:
                same = [eb for eb in b if eb.instance_id == ea.instance_id]
                inside = (np.abs(ea.points) < [rx / 2 - 1, ry / 2 - 1]).all()
                if len(same) != 1 or not inside or (np.abs(same[0].points) >= [rx / 2 - 1, ry / 2 - 1]).any():
                    continue
                moved = move_polylines(norm(ea.points)[None, None], p2c, roi)[0, 0]
                torch.testing.assert_close(moved, norm(same[0].points), rtol=0, atol=1e-9)
                checked += 1
    assert checked >= 5


def test_move_polylines_under_hand_made_motions():
    """Written-out points on the default 60 x 30 m ROI, u = (x + 30) / 60, v = (y + 15) / 30.
    3 m forward: (x, y) -> (x - 3, y). 90 degrees left: (x, y) -> (y, -x). Then clipped."""
    # the ego (0, 0), (15, 0), (0, 15) and (-24, -9) metres
    pts = torch.tensor([[0.5, 0.5], [0.75, 0.5], [0.5, 1.0], [0.1, 0.2]], dtype=torch.float64)
    p2c = relative_pose(HAND_POSES[:, 0], HAND_POSES[:, 1])
    moved = move_polylines(pts.expand(2, 1, 4, 2), p2c, (60.0, 30.0))
    forward = [[0.45, 0.5], [0.70, 0.5], [0.45, 1.0], [0.05, 0.2]]
    left = [[0.5, 0.5], [0.5, 0.0], [0.75, 0.5], [0.35, 1.0]]         # (-9, 24): v = 1.3, clipped
    torch.testing.assert_close(moved[0, 0], torch.tensor(forward, dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(moved[1, 0], torch.tensor(left, dtype=torch.float64), rtol=0, atol=1e-12)


def test_padding_never_attends_and_is_never_attended():
    """Real queries' outputs (every layer, router included) do not change when the padded slots'
    embeddings and references are replaced by noise; a real track query does change them."""
    model = small_model()
    T = model.cfg.max_tracks
    torch.manual_seed(1)
    with torch.no_grad():   # a trained-looking head: polylines then depend on the query features
        model.decoder.reg_head[-1].weight.normal_(0, 0.1)
    bev = torch.randn(1, model.cfg.bev_dim, model.cfg.bev_h, model.cfg.bev_w)
    real = torch.zeros(1, T, dtype=torch.bool)
    real[0, :3] = True
    tracks = Tracks(torch.randn(1, T, model.cfg.dec_dim), torch.rand(1, T, 20, 2),
                    torch.where(real, torch.arange(T), -1), torch.where(real, torch.arange(T), -1))
    p2c = torch.eye(4, dtype=torch.float64)[None]
    with torch.no_grad():
        q = model.decoder.queries(1, tracks, p2c)
        base, r_base, _, _ = model.decoder(q, bev)
        pad = ~q.mask
        noisy = dataclasses.replace(
            q, embed=torch.where(pad[..., None], 10 * torch.randn_like(q.embed), q.embed),
            ref=torch.where(pad[..., None, None], torch.rand_like(q.ref), q.ref))
        got, r_got, _, _ = model.decoder(noisy, bev)
        m = q.mask[0]
        for lb, lg, rb, rg in zip(base, got, r_base, r_got, strict=True):
            torch.testing.assert_close(lg["points"][0, m], lb["points"][0, m], rtol=0, atol=1e-5)
            torch.testing.assert_close(lg["logits"][0, m], lb["logits"][0, m], rtol=0, atol=1e-4)
            assert torch.equal(rg.topk_idx[0, m], rb.topk_idx[0, m]) and (rg.topk_idx[0, ~m] == -1).all()
            assert (lg["logits"][0, ~m] == PAD_LOGIT).all()
        # control: changing a REAL track query does change the other real queries
        moved = dataclasses.replace(q, embed=q.embed.clone())
        moved.embed[0, 0] += 10
        ctrl, _, _, _ = model.decoder(moved, bev)
        assert (ctrl[-1]["points"][0, T:] - base[-1]["points"][0, T:]).abs().max() > 1e-4


def test_inverse_sigmoid_inverts_and_stays_finite_at_clipped_points():
    x = torch.tensor([0.0, 0.25, 0.5, 0.9, 1.0])
    y = inverse_sigmoid(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[1:4].sigmoid(), x[1:4])
    assert y[2] == 0 and y[0] < -10 and y[4] > 10


def test_noisy_pose_draws_yaw_and_xy_noise_of_the_given_std():
    """MapTracker's training noise on the pose of the track queries: R Rz(n_yaw), t + (n_x, n_y, 0),
    from torch's generator; no noise at zero std."""
    B = 20000
    pose = HAND_POSES[:, 1].repeat(B // 2, 1, 1)                   # (B, 4, 4) float64
    assert torch.equal(decoder.noisy_pose(pose, 0.0, 0.0), pose)
    torch.manual_seed(3)
    noisy = decoder.noisy_pose(pose, 0.08, 0.25)
    torch.manual_seed(3)
    yaw, xy = torch.randn(B, dtype=torch.float64) * 0.08, torch.randn(B, 2, dtype=torch.float64) * 0.25
    rot = pose[:, :3, :3].transpose(1, 2) @ noisy[:, :3, :3]       # Rz(n_yaw) by construction
    torch.testing.assert_close(torch.atan2(rot[:, 1, 0], rot[:, 0, 0]), yaw, rtol=0, atol=1e-12)
    torch.testing.assert_close(noisy[:, :2, 3] - pose[:, :2, 3], xy, rtol=0, atol=1e-12)
    assert torch.equal(noisy[:, 2:, 3], pose[:, 2:, 3]) and torch.equal(noisy[:, 3], pose[:, 3])
    assert abs(float(yaw.std()) / 0.08 - 1) < 0.03 and abs(float(xy.std()) / 0.25 - 1) < 0.03

