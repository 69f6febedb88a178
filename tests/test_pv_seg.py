"""Tests of levers/pv_seg.py (perspective-view segmentation, model.pv_seg) against oracles that do not
use its projection: the toy renderer's own rays (the ground point each pixel shows), a pinhole camera
written here in numpy from K and cam2ego, BCE and dice with math.log, and the model with the
switch off."""
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from conftest import cli, with_and_without

import data
import losses
from config import model_config, toy_config
from datasets import toy_world
from levers.pv_seg import NEAR, element_pixels, pv_seg_loss, pv_targets
from losses import LossConfig
from mapexpert import FrameOutput

torch.set_num_threads(1)
ROI, IMAGE = (60.0, 30.0), (32, 56)
HALF_DIAGONAL = math.sqrt(2) / 2


@pytest.fixture(scope="module")
def world():
    return toy_world.ToyWorld(toy_config("tiny"), "train", roi=ROI, image_size=IMAGE)


@pytest.fixture(scope="module")
def frame(world):
    return world.frame(world.scenes()[0][0], 0)


def pinhole(points: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground points (K, 2) ego metres -> pixel (u, v) (K, 2) and depth (K,), in numpy."""
    p = np.c_[points, np.zeros(len(points))]
    pc = (p - cam2ego[:3, 3]) @ cam2ego[:3, :3]                                 # camera coordinates
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pc[:, :2] / pc[:, 2:] * k[[0, 1], [0, 1]] + k[:2, 2]
    return uv, pc[:, 2]


def bce_dice_by_hand(logits: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Mean BCE over every entry of (S, N, C, h, w); dice (smoothing 1) per (S, N, C), averaged."""
    p = 1 / (1 + np.exp(-logits.astype(float)))
    t = target.astype(float)
    bce = np.mean(np.where(t > 0, -np.log(p), -np.log(1 - p)))
    dice = [1 - (2 * (p[i] * t[i]).sum() + 1) / (p[i].sum() + t[i].sum() + 1)
            for i in np.ndindex(p.shape[:3])]
    return float(bce), float(np.mean(dice))


# --------------------------------------------------------------------------- ground truth


@pytest.mark.parametrize("grid", [IMAGE, (8, 14), (4, 14)])
def test_a_ground_point_lands_on_the_pixel_the_renderer_shows_it_at(world, frame, grid):
    """The renderer casts a ray through each pixel centre and paints the ground point it hits. A
    tiny element at that ground point must be drawn in that camera on that pixel only (at the
    image's resolution no other pixel centre is within half a diagonal of it), and on a coarser
    grid (h, w) on the cells whose centre is within half a cell diagonal of the pixel centre
    scaled by (w / W, h / H)."""
    rig = world._rig
    N, (H, W) = len(rig.cam2ego), IMAGE
    rng = np.random.default_rng(0)
    picks, elements = [], []
    for c in range(N):
        ii, jj = np.nonzero(np.isfinite(rig.ground_x[c]))
        for k in rng.choice(len(ii), 12, replace=False):
            g = np.array([rig.ground_x[c, ii[k], jj[k]], rig.ground_y[c, ii[k], jj[k]]])
            picks.append((c, ii[k], jj[k]))
            elements.append([g - [1e-5, 0], g + [1e-5, 0]])                        # 2 x 10 micrometres
    e2i = data.ego2img(frame.intrinsics, frame.cam2ego)[None]
    h, w = grid
    seen = element_pixels(torch.tensor(np.array(elements))[None], e2i, IMAGE, (h, w))[0].numpy()
    jc, ic = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    for e, (c, i, j) in enumerate(picks):
        want = np.hypot(jc - (j + 0.5) * w / W, ic - (i + 0.5) * h / H) <= HALF_DIAGONAL
        np.testing.assert_array_equal(seen[c, e], want)
        if grid == IMAGE:
            assert np.argwhere(seen[c, e]).tolist() == [[i, j]]


def test_the_part_behind_the_camera_is_cut_off(frame):
    """A ground line from 20 m behind the front camera to 20 m ahead: in that camera, every pixel
    that a point of the line deeper than NEAR projects into is drawn, every drawn pixel's centre is
    within half a diagonal of such a point (the line sampled every 2 mm, pinhole maths here), and
    a line wholly behind the camera is drawn nowhere in it."""
    front = 0                                                                       # CAM_FRONT
    k, c2e = frame.intrinsics[front].numpy(), frame.cam2ego[front].numpy()
    line = np.array([[-20.0, 1.0], [20.0, 1.0]])
    behind = np.array([[-20.0, 1.0], [-5.0, 3.0]])
    e2i = data.ego2img(frame.intrinsics, frame.cam2ego)[None]
    seen = element_pixels(torch.tensor(np.stack([line, behind]))[None], e2i, IMAGE, IMAGE)[0, front].numpy()
    samples = line[0] + np.linspace(0, 1, 20001)[:, None] * (line[1] - line[0])
    uv, depth = pinhole(samples, k, c2e)
    uv = uv[depth > NEAR]
    H, W = IMAGE
    inside = (uv >= 0).all(1) & (uv < [W, H]).all(1)
    assert inside.sum() > 1000                                                     # the camera sees it
    hit = np.zeros(IMAGE, bool)
    hit[np.floor(uv[inside, 1]).astype(int), np.floor(uv[inside, 0]).astype(int)] = True
    assert seen[0][hit].all()
    near = uv[(uv > -2).all(1) & (uv < [W + 2, H + 2]).all(1)]
    step = np.abs(np.diff(near, axis=0)).max()                                     # sample spacing, pixels
    for i, j in np.argwhere(seen[0]):
        assert np.hypot(*(near - [j + 0.5, i + 0.5]).T).min() <= HALF_DIAGONAL + step
    assert _all_behind(behind, k, c2e) and not seen[1].any()


def _all_behind(points: np.ndarray, k: np.ndarray, c2e: np.ndarray) -> bool:
    return bool((pinhole(points[0] + np.linspace(0, 1, 101)[:, None] * (points[1] - points[0]), k, c2e)[1]
                 < NEAR).all())


def test_targets_are_the_union_of_each_class_and_skip_padding(frame):
    e2i = data.ego2img(frame.intrinsics, frame.cam2ego)[None]
    lines = np.array([[[3.0, -1.5], [25.0, -1.5]], [[3.0, 1.5], [25.0, 2.5]], [[-25.0, 4.0], [-3.0, 4.0]],
                      [[2.0, 0.0], [20.0, 0.0]]])
    points = torch.tensor(lines)[None]
    labels, valid = torch.tensor([[1, 1, 2, 0]]), torch.tensor([[True, True, True, False]])
    per = element_pixels(points, e2i, IMAGE, (8, 14))[0]                            # (N, 4, 8, 14)
    got = pv_targets(points, labels, valid, e2i, IMAGE, (8, 14), 3)[0]              # (N, 3, 8, 14)
    assert per[:, 3].any() and per[:, :2].any() and per[:, 2].any()                 # each is seen
    torch.testing.assert_close(got[:, 1], (per[:, 0] | per[:, 1]).float(), rtol=0, atol=0)
    torch.testing.assert_close(got[:, 2], per[:, 2].float(), rtol=0, atol=0)
    assert not got[:, 0].any()                                                      # padding: nothing


# --------------------------------------------------------------------------- loss


@pytest.fixture(scope="module")
def clip(world):
    (s0, _), (s1, _) = world.scenes()[:2]
    return data.collate_clips([[world.frame(s0, 0)], [world.frame(s1, 2)]], ROI, (50, 100))


def test_the_loss_and_its_part_in_frame_loss_are_bce_plus_dice_by_hand(clip):
    cfg = LossConfig(pv_seg_weight=3.0, pv_dice_weight=7.0)
    rng = np.random.default_rng(1)
    logits = torch.tensor(rng.normal(-1, 2, (2, 6, 3, 4, 7)))
    target = pv_targets(clip.gt_points[:, 0], clip.gt_labels[:, 0], clip.gt_mask[:, 0], clip.ego2img[:, 0],
                        IMAGE, (4, 7), 3).numpy()
    assert 0 < target.mean() < 0.5
    bce, dice = bce_dice_by_hand(logits.numpy(), target)
    got = pv_seg_loss(logits, clip.gt_points[:, 0], clip.gt_labels[:, 0], clip.gt_mask[:, 0],
                      clip.ego2img[:, 0], IMAGE)
    assert got[0].item() == pytest.approx(bce, rel=1e-12) and got[1].item() == pytest.approx(dice, rel=1e-12)

    tg = losses.frame_targets(clip, 0, ROI)
    Q = 3
    out = FrameOutput(layers=[{"logits": torch.zeros(2, Q, 3), "points": torch.full((2, Q, 20, 2), 0.5)}],
                      slice=None, query_mask=torch.ones(2, Q, dtype=torch.bool),
                      prev_index=torch.full((2, Q), -1), track_ids=torch.full((2, Q), -1),
                      seg=torch.zeros(tg.seg.shape), router=[], bev=torch.zeros(1),
                      levers={"pv_seg": logits.float()})
    follow = torch.full((2, Q), losses.FRESH)
    one = torch.tensor(1.0)
    _, parts, _ = losses.frame_loss(out, tg, follow, one, cfg)
    _, without, _ = losses.frame_loss(dataclasses.replace(out, levers={}), tg, follow, one, cfg)
    k = losses.PARTS.index("pv_seg")
    assert parts[k].item() == pytest.approx(cfg.pv_seg_weight * bce + cfg.pv_dice_weight * dice, rel=1e-5)
    assert without[k] == 0 and torch.equal(torch.cat([parts[:k], parts[k + 1:]]),
                                           torch.cat([without[:k], without[k + 1:]]))


# --------------------------------------------------------------------------- in the model


def test_the_switch_adds_a_head_on_the_finest_fpn_level_and_changes_nothing_else(clip):
    """With pv_seg the model has the same parameters and predictions (with_and_without); in training
    it adds per-class logits of every camera on the FPN's finest level, which train the backbone,
    also in MapTracker's BEV pretraining (no vector path; the head is part of the BEV path); at
    evaluation it computes none."""
    on, out_on, added = with_and_without("pv_seg", clip, image_size=IMAGE)
    assert added == ["pv_head.out.bias", "pv_head.out.weight"]
    stride = on.backbone.strides[0]                                                 # the finest level: 8
    assert tuple(out_on.levers["pv_seg"].shape) == (2, 6, 3, IMAGE[0] // stride, IMAGE[1] // stride)
    bev_only = on(clip.images[:, 0], clip.ego2img[:, 0], clip.ego2global[:, 0], clip.scenes, vector=False)[0]
    assert bev_only.layers == [] and torch.equal(bev_only.levers["pv_seg"], out_on.levers["pv_seg"])
    assert any(m is on.pv_head for m in on.paths()["bev"])
    bev_only.levers["pv_seg"].mean().backward()
    assert next(on.backbone.parameters()).grad.abs().sum() > 0                     # the ResNet's stem
    assert on.pv_head.out.weight.grad.abs().sum() > 0
    on.eval()
    with torch.no_grad():
        assert on(clip.images[:, 0], clip.ego2img[:, 0], clip.ego2global[:, 0], clip.scenes)[0].levers == {}
    with pytest.raises(ValueError, match="pv_seg needs the camera images"):
        model_config("toy", pv_seg=True, modality="lidar")


@pytest.mark.slow
def test_training_steps_with_the_perspective_view_segmentation(tmp_path):
    cli(tmp_path, "--steps", "2", sets=["model.pv_seg=true"])
    records = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(math.isfinite(r["loss"]) and r["pv_seg"] > 0 for r in records)
