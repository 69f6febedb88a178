"""Tests of levers/mask_head.py (the instance-mask auxiliary, model.mask_aux) against oracles written here:
the logits summed out by hand, rasters of a hand polyline and a hand ring drawn cell by cell on
paper (and data.rasterize for the polyline), BCE and dice with math.log, and the model with the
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
from config import toy_config
from datasets import toy_world
from levers.mask_head import MaskHead, element_rasters, mask_logits, mask_loss
from losses import LossConfig
from mapexpert import FrameOutput

torch.set_num_threads(1)
ROI, HW = (10.0, 6.0), (6, 10)     # 1 m cells: centres x = -4.5 .. 4.5 (columns), y = 2.5 .. -2.5 (rows)

# an L-shaped divider: along row y = 0.5 from x = -4 to x = 1, then down column x = 1 to y = -2.5
L_LINE = np.array([[-4.0, 0.5], [1.0, 0.5], [1.0, -2.5]])
L_CELLS = """
..........
..........
#######...
.....##...
.....##...
.....##...
"""
# a short divider 0.4 m below row y = -1.5 and 0.6 m above row y = -2.5: both rows are drawn
# (0.6 < 0.707), the cells past its ends only on the nearer row (0.64 in, 0.78 out)
SHORT = np.array([[-4.0, -1.9], [-2.0, -1.9]])
SHORT_CELLS = """
..........
..........
..........
..........
####......
.##.......
"""
# a ring x in [-2.3, 2.3], y in [-1.3, 1.3]: its outline passes 0.2 m from the cells at x = +-2.5
# and y = +-1.5, 0.8 m from the nearest inner ones; inside lie x = -1.5 .. 1.5, y = +-0.5
RING = np.array([[-2.3, -1.3], [2.3, -1.3], [2.3, 1.3], [-2.3, 1.3], [-2.3, -1.3]])
RING_OUTLINE = """
..........
..######..
..#....#..
..#....#..
..######..
..........
"""
RING_FILLED = """
..........
..######..
..######..
..######..
..######..
..........
"""


def cells(drawing: str) -> np.ndarray:
    return np.array([[c == "#" for c in row] for row in drawing.split()], dtype=np.float32)


def bce_dice_by_hand(logits: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Mean binary cross-entropy over the cells and the dice loss with smoothing 1, of one mask."""
    p = 1 / (1 + np.exp(-logits.ravel().astype(float)))
    t = target.ravel().astype(float)
    bce = np.mean([-math.log(pi) if ti else -math.log(1 - pi) for pi, ti in zip(p, t, strict=True)])
    return float(bce), float(1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1))


def padded(*lines: np.ndarray) -> torch.Tensor:
    """Polylines of different lengths as (1, E, P, 2), each padded by repeating its last point
    (a zero-length segment adds nothing)."""
    P = max(len(p) for p in lines)
    return torch.tensor(np.stack([np.concatenate([p, p[-1:].repeat(P - len(p), 0)]) for p in lines]))[None]


# --------------------------------------------------------------------------- the head


def test_mask_logits_equal_the_sum_over_channels_by_hand():
    rng = np.random.default_rng(0)
    q, c = rng.normal(size=(2, 3, 4)), rng.normal(size=(2, 4, 2, 5))
    got = mask_logits(torch.tensor(q), torch.tensor(c)).numpy()
    want = np.zeros((2, 3, 2, 5))
    for b, k, i, j in np.ndindex(*want.shape):
        want[b, k, i, j] = sum(q[b, k, ch] * c[b, ch, i, j] for ch in range(4))
    np.testing.assert_allclose(got, want, rtol=1e-12)

    # the head: one MLP for every layer's queries, a 1x1 convolution of the BEV (a matrix per cell)
    head = MaskHead(bev_dim=3, dim=4).double()
    bev = torch.randn(2, 3, 2, 5, dtype=torch.float64)
    layers = [torch.randn(2, 3, 4, dtype=torch.float64) for _ in range(2)]
    w, bias = head.cells.weight[:, :, 0, 0], head.cells.bias
    per_cell = torch.einsum("oc,bchw->bohw", w, bev) + bias[None, :, None, None]
    for x, m in zip(layers, head(layers, bev), strict=True):
        torch.testing.assert_close(m, mask_logits(head.embed(x), per_cell), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- ground truth


def test_rasters_of_a_hand_polyline_and_a_hand_ring_cell_by_cell():
    """One cell diagonal wide (0.707 m at 1 m cells); the ring filled as a ped crossing (class 0),
    an outline as a boundary (class 2); padding is empty."""
    points = padded(L_LINE, RING, RING, L_LINE, SHORT)
    closed = torch.tensor([[False, True, True, False, False]])
    labels = torch.tensor([[1, 0, 2, 1, 1]])
    valid = torch.tensor([[True, True, True, False, True]])
    got = element_rasters(points, closed, labels, valid, ROI, HW)[0].numpy()
    np.testing.assert_array_equal(got[0], cells(L_CELLS))
    np.testing.assert_array_equal(got[1], cells(RING_FILLED))
    np.testing.assert_array_equal(got[2], cells(RING_OUTLINE))
    assert not got[3].any()
    np.testing.assert_array_equal(got[4], cells(SHORT_CELLS))
    # the same rule as the BEV segmentation target (data.rasterize samples the line every 1/8 cell;
    # no cell here lies within 1/16 cell of the border)
    for k, line in ((0, L_LINE), (4, SHORT)):
        seg = data.rasterize([data.MapElement(1, line, False, 0)], ROI, HW)
        np.testing.assert_array_equal(got[k], seg[1])


# --------------------------------------------------------------------------- loss


def test_mask_loss_on_a_hand_raster_is_bce_plus_dice_by_hand():
    """Two layers, two samples; the pairs of each layer pick different queries and elements; both
    terms are summed over pairs and layers and divided by num_pos."""
    rng = np.random.default_rng(1)
    points = torch.cat([padded(L_LINE, RING), padded(RING, L_LINE)])                # (2, 2, 5, 2)
    closed = torch.tensor([[False, True], [True, False]])
    labels = torch.tensor([[1, 0], [2, 1]])
    valid = torch.tensor([[True, True], [True, False]])
    truth = {(0, 0): cells(L_CELLS), (0, 1): cells(RING_FILLED), (1, 0): cells(RING_OUTLINE)}
    masks = [torch.tensor(rng.normal(0, 2, (2, 3, *HW))) for _ in range(2)]
    pairs = [(torch.tensor([0, 0, 1]), torch.tensor([2, 0, 1]), torch.tensor([0, 1, 0])),
             (torch.tensor([1]), torch.tensor([2]), torch.tensor([0]))]
    num_pos = 2.5
    bce, dice = mask_loss(masks, pairs, points, closed, labels, valid, ROI, num_pos)
    want_bce = want_dice = 0.0
    for m, (bs, qs, es) in zip(masks, pairs, strict=True):
        for b, q, e in zip(bs.tolist(), qs.tolist(), es.tolist(), strict=True):
            bb, dd = bce_dice_by_hand(m[b, q].numpy(), truth[b, e])
            want_bce, want_dice = want_bce + bb, want_dice + dd
    assert bce.item() == pytest.approx(want_bce / num_pos, rel=1e-12)
    assert dice.item() == pytest.approx(want_dice / num_pos, rel=1e-12)


def test_frame_loss_adds_the_weighted_mask_term_on_each_layers_matching():
    """One element, two queries: query 0 sits on the element (layer 0) and query 1 (layer 1), so
    each layer's matching picks its own; the "mask" part is the weighted BCE + dice of those, the
    other parts are those of the same output without masks."""
    cfg = LossConfig(mask_weight=3.0, mask_dice_weight=7.0)
    rng = np.random.default_rng(2)
    xy = data.resample_polyline(L_LINE)                                             # (20, 2) metres
    uv = data.to_uv(xy, ROI)
    perms, valid = losses.permuted_targets(torch.tensor(uv)[None], torch.tensor([False]))
    tg = losses.FrameTargets(torch.tensor([[1]]), perms[None], valid[None], torch.tensor([[7]]),
                             torch.tensor([[True]]), torch.zeros(1, 3, 2, 2, dtype=torch.float64),
                             closed=torch.tensor([[False]]), roi=ROI)
    far = np.full((20, 2), 0.95)
    layers = []
    for on in (0, 1):
        logits = np.full((1, 2, 3), -4.0)
        logits[0, on, 1] = 4.0
        points = np.stack([uv if q == on else far for q in range(2)])[None]
        layers.append({"logits": torch.tensor(logits), "points": torch.tensor(points)})
    masks = [torch.tensor(rng.normal(0, 1, (1, 2, *HW))) for _ in range(2)]
    out = FrameOutput(layers=layers, slice=None, query_mask=torch.ones(1, 2, dtype=torch.bool),
                      prev_index=torch.full((1, 2), -1), track_ids=torch.full((1, 2), -1),
                      seg=torch.zeros(1, 3, 2, 2, dtype=torch.float64), router=[], bev=torch.zeros(1),
                      levers={"masks": masks})
    follow = torch.full((1, 2), losses.FRESH)
    _, parts, _ = losses.frame_loss(out, tg, follow, torch.tensor(2.0), cfg)
    _, without, _ = losses.frame_loss(dataclasses.replace(out, levers={}), tg, follow, torch.tensor(2.0),
                                      cfg)
    target = data.rasterize([data.MapElement(1, xy, False, 7)], ROI, HW)[1]
    terms = [bce_dice_by_hand(masks[layer][0, layer].numpy(), target) for layer in (0, 1)]
    want = sum(cfg.mask_weight * b + cfg.mask_dice_weight * d for b, d in terms) / 2.0
    k = losses.PARTS.index("mask")
    assert parts[k].item() == pytest.approx(want, rel=1e-9)
    assert without[k] == 0 and torch.equal(torch.cat([parts[:k], parts[k + 1:]]),
                                           torch.cat([without[:k], without[k + 1:]]))


# --------------------------------------------------------------------------- in the model


@pytest.fixture(scope="module")
def clip():
    world = toy_world.ToyWorld(toy_config("tiny"), "train", roi=(60.0, 30.0), image_size=(32, 56))
    (s0, _), (s1, _) = world.scenes()[:2]
    return data.collate_clips([[world.frame(s0, 0)], [world.frame(s1, 2)]], (60.0, 30.0), (50, 100))


def test_the_switch_adds_a_head_and_changes_nothing_else(clip):
    """With mask_aux the model has the same parameters (the head is built last) and the same
    predictions; in training it adds one mask per layer on the BEV grid, which trains the
    decoder; at evaluation it computes none."""
    on, out_on, added = with_and_without("mask_aux", clip, image_size=(32, 56))
    assert added and all(n.startswith("mask_head.") for n in added)
    cfg = on.cfg
    assert [tuple(m.shape) for m in out_on.levers["masks"]] == [(2, cfg.max_tracks + cfg.num_queries,
                                                       cfg.bev_h, cfg.bev_w)] * cfg.decoder_layers
    out_on.levers["masks"][0].square().mean().backward()
    assert on.decoder.layers[0].self_attn.in_proj_weight.grad.abs().sum() > 0
    assert on.mask_head.cells.weight.grad.abs().sum() > 0
    on.eval()
    with torch.no_grad():
        assert on(clip.images[:, 0], clip.ego2img[:, 0], clip.ego2global[:, 0], clip.scenes)[0].levers == {}


@pytest.mark.slow
def test_training_steps_with_the_instance_masks(tmp_path):
    cli(tmp_path, "--steps", "2", sets=["model.mask_aux=true"])
    records = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(math.isfinite(r["loss"]) and r["mask"] > 0 for r in records)
