"""Tests of the sine positional queries (levers/sine_queries.py, model.query_pos): the sine embedding
against its formula written out with math.sin / math.cos, the positional query that reaches the
layers, and the inverse-sigmoid refinement from the detached reference of the layer before,
against sigmoid / logit by hand."""
import json
import math

import numpy as np
import pytest
import torch
from conftest import cli

import levers
from config import model_config
from decoder import SparseExpertDecoder
from levers.sine_queries import sine_embed

torch.set_num_threads(1)


def sine_by_hand(u: float, v: float, feats: int) -> list[float]:
    """[sin(w_0 u), cos(w_0 u), sin(w_1 u), cos(w_1 u), ..., then v], w_k = 2 pi / 10000^(2k / feats)."""
    out = []
    for c in (u, v):
        for k in range(feats // 2):
            w = 2 * math.pi / 10000 ** (2 * k / feats)
            out += [math.sin(w * c), math.cos(w * c)]
    return out


def test_sine_embedding_against_the_hand_formula():
    u, v = 0.3, 0.8
    got = sine_embed(torch.tensor([[u, v]], dtype=torch.float64), 4)[0].tolist()
    two_pi = 2 * math.pi
    assert got == pytest.approx([math.sin(two_pi * u), math.cos(two_pi * u), math.sin(two_pi * u / 100),
                                 math.cos(two_pi * u / 100), math.sin(two_pi * v), math.cos(two_pi * v),
                                 math.sin(two_pi * v / 100), math.cos(two_pi * v / 100)], abs=1e-15)
    pts = torch.rand(3, 5, 2, dtype=torch.float64)
    emb = sine_embed(pts, 32)
    assert emb.shape == (3, 5, 64)
    assert emb[1, 2].tolist() == pytest.approx(sine_by_hand(*pts[1, 2].tolist(), 32), abs=1e-14)
    with pytest.raises(ValueError, match="feats must be even"):
        sine_embed(pts, 3)


def decoder_of(query_pos: str, **kw) -> SparseExpertDecoder:
    torch.manual_seed(0)
    cfg = model_config("toy", query_pos=query_pos, **kw)
    return SparseExpertDecoder(cfg, **levers.decoder_options(cfg)).double().eval()


@pytest.mark.parametrize("query_pos", ["mlp", "sine"])
def test_the_layers_get_the_mlp_of_the_reference_as_positional_query(query_pos):
    """What the first layer receives as `pos`: the MLP of the 2P raw coordinates ("mlp") or of the
    concatenated sine embeddings of the P vertices, D / 4 features per coordinate ("sine")."""
    dec = decoder_of(query_pos)
    seen = []
    dec.layers[0].register_forward_pre_hook(lambda m, args: seen.append(args[1]))
    q = dec.queries(2, None, None)
    bev = torch.randn(2, dec.input_proj.in_channels, 5, 9, dtype=torch.float64)
    with torch.no_grad():
        dec(q, bev)
    ref = q.ref.detach().numpy()                                                 # (B, Q, P, 2)
    D = dec.query_embed.embedding_dim
    if query_pos == "mlp":
        phi = ref.reshape(*ref.shape[:2], -1)
    else:
        phi = np.array([[sum((sine_by_hand(*p, D // 4) for p in ref[b, k]), []) for k in range(ref.shape[1])]
                        for b in range(2)])
    assert phi.shape[-1] == dec.query_pos[0].in_features
    with torch.no_grad():
        want = dec.query_pos(torch.tensor(phi))
    torch.testing.assert_close(seen[0], want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("query_pos", ["mlp", "sine"])
def test_refinement_reaches_a_target_exactly_when_the_offset_is_its_logit_difference(query_pos):
    """One fresh query with reference r and a regression head that always predicts the offset
    delta = logit(t) - logit(r): layer 0 lands on t, and layer l on sigmoid(logit(r) + (l+1) delta),
    since each layer refines the detached output of the one before (no gradient reaches r from
    layer 1 on)."""
    dec = decoder_of(query_pos, num_queries=1, max_tracks=0)
    rng = np.random.default_rng(0)
    P = dec.num_points
    r, t = rng.uniform(0.2, 0.8, (P, 2)), rng.uniform(0.2, 0.8, (P, 2))
    logit = lambda x: np.log(x / (1 - x))                                      # noqa: E731
    delta = logit(t) - logit(r)
    with torch.no_grad():
        dec.ref_embed.weight.zero_()
        dec.ref_embed.bias.copy_(torch.tensor(logit(r).ravel()))
        dec.reg_head[-1].weight.zero_()
        dec.reg_head[-1].bias.copy_(torch.tensor(delta.ravel()))
    bev = torch.randn(1, dec.input_proj.in_channels, 5, 9, dtype=torch.float64)
    layers = dec(dec.queries(1, None, None), bev)[0]
    for k, layer in enumerate(layers):
        want = 1 / (1 + np.exp(-(logit(r) + (k + 1) * delta)))
        np.testing.assert_allclose(layer["points"][0, 0].detach().numpy(), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(layers[0]["points"][0, 0].detach().numpy(), t, rtol=0, atol=1e-12)
    layers[1]["points"].sum().backward(retain_graph=True)
    assert dec.ref_embed.bias.grad.abs().max() == 0                            # detached reference
    layers[0]["points"].sum().backward()
    assert dec.ref_embed.bias.grad.abs().max() > 0


@pytest.mark.slow
def test_training_steps_with_sine_positional_queries(tmp_path):
    cli(tmp_path, "--steps", "2", sets=["model.query_pos=sine"])
    records = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(math.isfinite(r["loss"]) for r in records)
