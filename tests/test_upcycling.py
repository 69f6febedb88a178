"""Tests of sparse upcycling (levers/upcycling.py, train.upcycle_share): the upcycled layer against
the dense FFN it starts from (the FFN written out from its raw weights), its noise and router
draws against their stated distributions, and the whole model, which predicts as before."""
import pytest
import torch
from conftest import swiglu_ref

import data
import levers
from config import model_config, toy_config
from datasets.toy_world import ToyWorld
from experts import SparseExperts, SwiGLU
from levers.upcycling import upcycled
from mapexpert import MapExpert

torch.set_num_threads(1)


@pytest.mark.parametrize("router_std", [0.0, 0.5])
def test_upcycled_layer_computes_the_dense_ffn_for_every_token(router_std):
    """Right after the switch, with zero noise: every real token gets dense(x) (its top-K weights
    sum to 1 over equal experts), with jitter on and whatever the router; padding stays zero."""
    torch.manual_seed(0)
    dense = SwiGLU(8, 12).double()
    layer = upcycled(dense, num_experts=6, top_k=2, jitter_std=0.1, router_std=router_std).train()
    x = torch.randn(3, 7, 8, dtype=torch.float64)
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[2, 4:] = False
    y, r = layer(x, mask)
    torch.testing.assert_close(y[mask], swiglu_ref(x, dense)[mask], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(r.topk_weight.sum(-1)[mask], torch.ones(int(mask.sum()), dtype=torch.float64),
                               rtol=1e-15, atol=1e-15)
    assert (y[~mask] == 0).all()
    if router_std:
        assert len(r.topk_idx[mask].unique()) > 2                              # the router spreads tokens
    else:
        assert (layer.router.weight == 0).all()
    assert all(torch.equal(p, q) for e in layer.experts for p, q in zip(e.parameters(), dense.parameters(),
                                                                         strict=True))


def test_upcycling_noise_is_relative_per_expert_and_the_router_small():
    torch.manual_seed(1)
    dense = SwiGLU(32, 48)
    layer = upcycled(dense, num_experts=4, top_k=2, noise_std=0.1, router_std=0.02)
    ratios = []
    for e in layer.experts:
        for p, q in zip(e.parameters(), dense.parameters(), strict=True):
            ratios.append(p.detach() / q.detach() - 1)                           # W_e = W (1 + sigma eps)
    eps = torch.stack([torch.cat([r.flatten() for r in ratios[i:i + 2]]) for i in range(0, 8, 2)])
    assert eps.std().item() == pytest.approx(0.1, rel=0.05) and abs(eps.mean().item()) < 0.005
    assert max(torch.corrcoef(eps)[0, 1:].abs()) < 0.05                        # independent per expert
    assert layer.router.weight.std().item() == pytest.approx(0.02, rel=0.1)
    with pytest.raises(ValueError, match="noise_std and router_std must be >= 0"):
        upcycled(dense, 4, 2, noise_std=-1.0)


def toy_clip(model_cfg) -> data.Batch:
    """Two clips of two frames of the tiny toy world, for a model of `model_cfg`."""
    world = ToyWorld(toy_config("tiny"), "train", roi=model_cfg.roi, image_size=model_cfg.image_size)
    (s0, _), (s1, _) = world.scenes()[:2]
    clips = [[world.frame(s0, 0), world.frame(s0, 1)], [world.frame(s1, 2), world.frame(s1, 3)]]
    return data.collate_clips(clips, model_cfg.roi, model_cfg.seg_shape)


def test_model_upcycle_keeps_every_output_and_names_each_copys_source():
    """A dense model, upcycled with zero noise, predicts the same over a two-frame clip (tracks
    included), now routes in every layer, and maps each new expert parameter to the dense one it
    copies; it cannot be upcycled twice."""
    torch.manual_seed(0)
    model = MapExpert(model_config("toy", image_size=(32, 56), use_experts=False)).double().eval()
    clip = toy_clip(model.cfg)

    def run():
        state, outs = None, []
        with torch.no_grad():
            for t in range(2):
                out, state = model(clip.images[:, t].double(), clip.ego2img[:, t], clip.ego2global[:, t],
                                   clip.scenes, state)
                outs.append(out)
        return outs

    before = run()
    dense = [layer.ffn for layer in model.decoder.layers]
    n_before = sum(p.numel() for p in model.parameters())
    sources = levers.upcycle(model)
    after = run()
    for a, b in zip(before, after, strict=True):
        assert a.router == [] and len(b.router) == model.cfg.decoder_layers
        for x, y in zip(a.layers + [a.slice], b.layers + [b.slice], strict=True):
            for key in ("logits", "points"):
                torch.testing.assert_close(x[key], y[key], rtol=1e-10, atol=1e-10)
        assert torch.equal(a.track_ids, b.track_ids)
    cfg = model.cfg
    assert cfg.use_experts and all(isinstance(layer.ffn, SparseExperts) for layer in model.decoder.layers)
    per_layer = sum(p.numel() for p in dense[0].parameters())
    n_after = sum(p.numel() for p in model.parameters())
    router = cfg.dec_dim * cfg.num_experts
    assert n_after - n_before == cfg.decoder_layers * ((cfg.num_experts - 1) * per_layer + router)
    assert len(sources) == cfg.decoder_layers * cfg.num_experts * 2
    owners = {id(p): i for i, d in enumerate(dense) for p in d.parameters()}
    for i, layer in enumerate(model.decoder.layers):
        for e in layer.ffn.experts:
            for p in e.parameters():
                assert owners[id(sources[p])] == i and torch.equal(p, sources[p])
    with pytest.raises(ValueError, match="already sparse"):
        levers.upcycle(model)
