"""Sparse upcycling: the decoder trains with a dense FFN first, then every layer's FFN becomes N
experts that copy it, the router fresh. Off in every preset (train.upcycle_share > 0, with
model.use_experts=false to start; the training loop schedules it: training/stages.py).

A departure from MapExpert: Sparse Upcycling (Komatsuzaki et al., arXiv 2212.05055) trains the
model dense first and then initialises every expert of a layer as a copy of its trained dense FFN,
the router fresh (docs/references.md §12). Since the top-K weights of Eq. 4 sum to 1, a layer of
equal experts computes exactly its dense FFN for every token, whatever the router says: the switch
does not move the model, and the experts, made different by a small relative noise W (1 + sigma
eps) and then by the tokens each receives, specialise from there.
"""
from __future__ import annotations

import dataclasses

import torch
from torch import nn

from experts import JITTER_STD, SparseExperts, SwiGLU

ROUTER_STD = 0.02       # std of the fresh router's weights at upcycling (small: near-uniform routing)


def upcycled(dense: SwiGLU, num_experts: int, top_k: int, jitter_std: float = JITTER_STD,
             noise_std: float = 0.0, router_std: float = ROUTER_STD) -> SparseExperts:
    """A SparseExperts layer whose every expert is a copy of `dense`, each weight W times
    (1 + noise_std * eps), eps ~ N(0, 1) drawn per expert and entry, and whose router weights are
    N(0, router_std^2) (zero for router_std = 0). With noise_std = 0 its output equals dense(x)
    for every token (Eq. 5 with equal experts and weights summing to 1). On dense's device and
    dtype; random draws from the global generator."""
    if noise_std < 0 or router_std < 0:
        raise ValueError(f"upcycled: noise_std and router_std must be >= 0, got {noise_std}, {router_std}")
    w = dense.w2.weight
    layer = SparseExperts(dense.w2.out_features, dense.w2.in_features, num_experts, top_k,
                          jitter_std).to(device=w.device, dtype=w.dtype)
    with torch.no_grad():
        nn.init.normal_(layer.router.weight, std=router_std)
        for expert in layer.experts:
            for p, src in zip(expert.parameters(), dense.parameters(), strict=True):
                p.copy_(src * (1 + noise_std * torch.randn_like(src)))
    return layer


def upcycle(model, noise_std: float = 0.0, router_std: float = ROUTER_STD) -> dict:
    """Sparse upcycling of a MapExpert in place: every decoder layer's dense FFN becomes
    model.cfg.num_experts noisy copies and a fresh router; model.cfg.use_experts is True from then
    on. Returns {new expert parameter: the dense parameter it copies}."""
    c = model.cfg
    if c.use_experts:
        raise ValueError("upcycle: the decoder is already sparse (ModelConfig.use_experts)")
    sources = {}
    for i, layer in enumerate(model.decoder.layers):
        if not isinstance(layer.ffn, SwiGLU):
            raise ValueError(f"upcycle: decoder layer {i} has no dense FFN to upcycle")
        dense = layer.ffn
        layer.ffn = upcycled(dense, c.num_experts, c.top_k, c.jitter_std, noise_std, router_std)
        sources |= {p: d for e in layer.ffn.experts for p, d in zip(e.parameters(), dense.parameters(),
                                                                    strict=True)}
    model.cfg = dataclasses.replace(c, use_experts=True)
    return sources
