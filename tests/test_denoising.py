"""Tests of denoising training (levers/denoising.py): the attention mask written out by hand, matched
queries that never see the denoising queries (perturbation), and a model that equals the one
without denoising outside training.
"""
import dataclasses

import pytest
import torch
from conftest import small_model

import data
from levers.denoising import DNTargets, attention_mask

torch.set_num_threads(1)


def test_dn_attention_mask_written_out_by_hand():
    """2 matched queries, 2 groups of 2: matched rows see matched columns only; a denoising row sees
    the matched columns and its own group (1 = may not attend)."""
    want = [[0, 0, 1, 1, 1, 1],
            [0, 0, 1, 1, 1, 1],
            [0, 0, 0, 0, 1, 1],
            [0, 0, 0, 0, 1, 1],
            [0, 0, 1, 1, 0, 0],
            [0, 0, 1, 1, 0, 0]]
    assert attention_mask(2, 2, 2).int().tolist() == want
    assert not attention_mask(3, 0, 5).any() and attention_mask(3, 0, 5).shape == (3, 3)


def dn_inputs(B: int, E: int, seed: int) -> DNTargets:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, E, dtype=torch.bool)
    mask[0, -1] = False                                                  # a padded element
    return DNTargets(torch.randint(0, 3, (B, E), generator=g), torch.rand(B, E, 20, 2, generator=g), mask)


@pytest.mark.parametrize("experts", [False, True])
def test_matched_queries_never_see_the_denoising_queries(experts):
    """Replacing the denoising queries' embeddings and references by noise leaves every matched
    query's output of every layer (router included) unchanged: bit for bit with the dense FFN;
    with sparse experts up to float rounding (an expert's matrix product over more or fewer tokens
    may round its rows differently), with the same routing. Without the mask it does change."""
    model = small_model(dn_groups=2, use_experts=experts)
    torch.manual_seed(1)
    with torch.no_grad():   # a trained-looking head: polylines then depend on the query features
        model.decoder.reg_head[-1].weight.normal_(0, 0.1)
    bev = torch.randn(2, model.cfg.bev_dim, model.cfg.bev_h, model.cfg.bev_w)
    M = model.cfg.max_tracks + model.cfg.num_queries
    with torch.no_grad():
        q = model.denoising(model.decoder.queries(2, None, None), dn_inputs(2, 4, 0))
        assert q.mask.shape == (2, M + 8) and not q.mask[0, M + 3] and not q.mask[0, M + 7]
        base, r_base, h_base, _ = model.decoder(q, bev)
        dn = torch.arange(q.mask.shape[1]) >= M
        noisy = dataclasses.replace(q, embed=torch.where(dn[:, None], 10 * torch.randn_like(q.embed),
                                                         q.embed),
                                    ref=torch.where(dn[:, None, None], torch.rand_like(q.ref), q.ref))
        got, r_got, h_got, _ = model.decoder(noisy, bev)
        tol = dict(rtol=0, atol=1e-5 if experts else 0)
        torch.testing.assert_close(h_got[:, :M], h_base[:, :M], **tol)
        for lb, lg in zip(base, got, strict=True):
            torch.testing.assert_close(lg["points"][:, :M], lb["points"][:, :M], **tol)
            torch.testing.assert_close(lg["logits"][:, :M], lb["logits"][:, :M], **tol)
            assert (lg["points"][:, M:] - lb["points"][:, M:]).abs().max() > 1e-3   # they did change
        assert len(r_got) == (3 if experts else 0)
        assert all(torch.equal(rg.topk_idx[:, :M], rb.topk_idx[:, :M])
                   for rb, rg in zip(r_base, r_got, strict=True))
        leaky, _, _, _ = model.decoder(dataclasses.replace(noisy, attn_mask=None), bev)
        assert (leaky[-1]["points"][:, :M] - base[-1]["points"][:, :M]).abs().max() > 1e-4


def test_denoising_is_training_only_and_never_evaluated_or_propagated(clip):
    """dn_groups=2 adds one parameter (the label embedding, built last, so the rest initialises as
    without it): in eval mode, or without targets, the model equals the dn_groups=0 model bit for
    bit. In training with targets the outputs keep their shapes, the denoising predictions come
    apart in FrameOutput.levers["dn"], tracks come from the matched queries only, and the matched outputs
    equal those of the model without denoising (up to float rounding of the longer attention)."""
    off, on = small_model(jitter_std=0.0, track_score_thr=0.0), small_model(jitter_std=0.0, dn_groups=2,
                                                                              track_score_thr=0.0)
    keys_off, keys_on = set(off.state_dict()), set(on.state_dict())
    assert keys_on - keys_off == {"denoising.label_embed.weight"} and keys_off <= keys_on
    assert off.denoising is None and "decoder.ref_embed.weight" in keys_off
    im, e2i, pose = clip.images[:, 0], clip.ego2img[:, 0], clip.ego2global[:, 0]
    E = clip.gt_mask.shape[2]
    dn = DNTargets(clip.gt_labels[:, 0], data.to_uv(clip.gt_points[:, 0], (60.0, 30.0)), clip.gt_mask[:, 0])
    with torch.no_grad():
        for mode, targets in (("eval", dn), ("train", None)):
            off.train(mode == "train"), on.train(mode == "train")
            want, _ = off(im, e2i, pose, clip.scenes)
            got, _ = on(im, e2i, pose, clip.scenes, lever_targets=targets)
            assert got.levers == {}
            for lw, lg in zip(want.layers, got.layers, strict=True):
                assert torch.equal(lw["points"], lg["points"]) and torch.equal(lw["logits"], lg["logits"])
        want, s_want = off(im, e2i, pose, clip.scenes)
        got, s_got = on(im, e2i, pose, clip.scenes, lever_targets=dn)
    M = off.cfg.max_tracks + off.cfg.num_queries
    dn_layers = got.levers["dn"]
    assert len(dn_layers) == len(got.layers) and dn_layers[0]["points"].shape == (2, 2 * E, 20, 2)
    for lw, lg in zip(want.layers, got.layers, strict=True):
        assert lg["points"].shape == lw["points"].shape == (2, M, 20, 2)
        torch.testing.assert_close(lg["points"], lw["points"], rtol=0, atol=1e-5)
    assert got.track_ids.shape == want.track_ids.shape and got.query_mask.shape == (2, M)
    assert all(r.mask.shape == (2, M) for r in got.router)
    assert ((s_got.tracks.src >= 0) & (s_got.tracks.src < M)).all()          # threshold 0: all T slots
    assert s_got.tracks.embed.shape == s_want.tracks.embed.shape
