"""Tests of query selection (levers/query_select.py, model.query_select): the references of a
planted score map worked out by hand from the BEV layout, and the model's fresh queries placed on
the segmentation head's best cells."""
import torch
from conftest import small_model

import data
from levers.query_select import cell_scores, select_references

torch.set_num_threads(1)


def test_query_selection_takes_the_top_cells_of_a_planted_score_map():
    """A 5 x 8 BEV over a 40 x 20 m ROI (5 m x 4 m cells): the three planted best cells, best first,
    each a 20-point segment along x inside its cell, centred on x_j = -20 + 5 (j + 1/2),
    y_i = 10 - 4 (i + 1/2) (docs/conventions.md "BEV layout"). The seg logits pool to that map."""
    roi = (40.0, 20.0)
    score = torch.zeros(1, 5, 8)
    score[0, 4, 7], score[0, 0, 0], score[0, 2, 3] = 3.0, 2.0, 1.0
    ref = select_references(score, 3, roi, 20)
    assert ref.shape == (1, 3, 20, 2)
    for k, (i, j) in enumerate([(4, 7), (0, 0), (2, 3)]):
        x, y = -20 + 5 * (j + 0.5), 10 - 4 * (i + 0.5)
        xy = data.from_uv(ref[0, k].double(), roi)
        torch.testing.assert_close(xy.mean(0), torch.tensor([x, y], dtype=torch.float64), rtol=0, atol=1e-5)
        assert (xy[:, 0] >= x - 2.5 - 1e-5).all() and (xy[:, 0] <= x + 2.5 + 1e-5).all()
        torch.testing.assert_close(xy[:, 1], torch.full((20,), y, dtype=torch.float64), rtol=0, atol=1e-5)
        assert (xy[1:, 0] - xy[:-1, 0] > 0).all()
    seg = torch.randn(2, 3, 10, 16)
    want = torch.tensor(seg.numpy().max(1).reshape(2, 5, 2, 8, 2).max((2, 4)))   # 2 x 2 blocks, any class
    assert torch.equal(cell_scores(seg, (5, 8)), want)


def test_query_selection_in_the_model_puts_the_fresh_queries_on_the_seg_heads_best_cells(clip):
    """query_select=True: the decoder gets the fresh queries' references on the top num_queries cells
    of the segmentation logits (planted here), the track slots as before; no ref_embed parameter."""
    model = small_model(query_select=True)
    H, W, N, T = model.cfg.bev_h, model.cfg.bev_w, model.cfg.num_queries, model.cfg.max_tracks
    assert model.decoder.ref_embed is None
    keys = set(small_model().state_dict()) - set(model.state_dict())
    assert keys == {"decoder.ref_embed.weight", "decoder.ref_embed.bias"}
    planted = torch.full((2, 3, *model.cfg.seg_shape), -5.0)
    cells = [(i, j) for i in range(H) for j in range(W)]
    order = torch.randperm(len(cells), generator=torch.Generator().manual_seed(0))[:N]
    up = model.cfg.seg_shape[0] // H                                     # seg pixels per BEV cell
    for rank, c in enumerate(order.tolist()):
        i, j = cells[c]
        planted[:, rank % 3, i * up, j * up] = 10.0 - rank * 0.1             # one pixel, one class
    model.seg_head.register_forward_hook(lambda mod, args, out: planted)
    seen = []
    model.decoder.register_forward_pre_hook(lambda mod, args: seen.append(args[0].ref.clone()))
    with torch.no_grad():
        model(clip.images[:, 0], clip.ego2img[:, 0], clip.ego2global[:, 0], clip.scenes)
    rx, ry = model.cfg.roi
    for rank, c in enumerate(order.tolist()):
        i, j = cells[c]
        centre = torch.tensor([-rx / 2 + (j + 0.5) * rx / W, ry / 2 - (i + 0.5) * ry / H],
                              dtype=torch.float64)
        for b in range(2):
            got = data.from_uv(seen[0][b, T + rank].double(), model.cfg.roi).mean(0)
            torch.testing.assert_close(got, centre, rtol=0, atol=1e-4)
    assert (seen[0][:, :T] == 0.5).all()                                    # empty track slots
