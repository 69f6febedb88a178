"""Tests of experts.py against independent oracles: a dense float64 mixture written here from the
raw weights, hand-built routings with exact expected values, and closed-form gradients."""
import math

import pytest
import torch
from conftest import swiglu_ref
from torch import nn

from experts import (
    RouterOutput,
    SparseExperts,
    SwiGLU,
    balance_loss,
    merge_routing_stats,
    param_counts,
    route,
    routing_stats,
)
from tools.bench_experts import BenchConfig, bench, dense_forward

torch.set_num_threads(1)


# --------------------------------------------------------------------------- oracles


def dense_ref(layer, x, full_softmax=False):
    """Eq. 5-6 densely: every expert on every token, gate zero outside the top-K (found by a
    full descending sort), softmax over the selected logits; or the full softmax."""
    logits = x @ layer.router.weight.T                                   # (B, Q, N)
    if full_softmax:
        gate = logits.softmax(-1)
    else:
        top = logits.argsort(dim=-1, descending=True)[..., : layer.top_k]
        chosen = torch.zeros_like(logits, dtype=torch.bool).scatter(-1, top, True)
        e = torch.where(chosen, (logits - logits.max(-1, keepdim=True).values).exp(), 0.0)
        gate = e / e.sum(-1, keepdim=True)
    return sum(gate[..., i, None] * swiglu_ref(x, ex) for i, ex in enumerate(layer.experts))


def grads(out, upstream, tensors):
    """Gradients of sum(out * upstream) w.r.t. tensors; None (never used) reads as zero."""
    g = torch.autograd.grad(out, tensors, upstream, allow_unused=True)
    return [torch.zeros_like(t) if gi is None else gi for gi, t in zip(g, tensors, strict=True)]


def make_layer(dim=8, hidden=12, n=6, k=2, jitter=0.0, seed=0):
    torch.manual_seed(seed)
    return SparseExperts(dim, hidden, n, k, jitter_std=jitter).double()


# --------------------------------------------------------------------------- the sparse layer


def test_sparse_layer_equals_dense_float64_reference_outputs_and_gradients():
    layer = make_layer(n=6, k=2).eval()
    x = torch.randn(3, 7, 8, dtype=torch.float64)
    x[..., 0] = 1.0                                   # a constant feature ...
    with torch.no_grad():
        layer.router.weight[5, 0] = -100.0            # ... that keeps expert 5 out of every top-2
    x.requires_grad_(True)
    y, r = layer(x)
    assert (r.topk_idx != 5).all()                    # the skipped-expert path is exercised
    y_ref = dense_ref(layer, x)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    up = torch.randn_like(y)
    tensors = [x, *layer.parameters()]
    for g, g_ref in zip(grads(y, up, tensors), grads(y_ref, up, tensors), strict=True):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)


def test_topk_equal_n_is_the_full_softmax_mixture():
    layer = make_layer(n=4, k=4).eval()
    x = torch.randn(2, 5, 8, dtype=torch.float64, requires_grad=True)
    y, r = layer(x)
    y_ref = dense_ref(layer, x, full_softmax=True)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    up = torch.randn_like(y)
    tensors = [x, *layer.parameters()]
    for g, g_ref in zip(grads(y, up, tensors), grads(y_ref, up, tensors), strict=True):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(r.topk_weight.sum(-1), torch.ones(2, 5, dtype=torch.float64))


def test_one_expert_is_one_swiglu_block():
    layer = make_layer(n=1, k=1).eval()
    x = torch.randn(2, 5, 8, dtype=torch.float64)
    y, r = layer(x)
    torch.testing.assert_close(y, swiglu_ref(x, layer.experts[0]), rtol=1e-12, atol=1e-12)
    block = SwiGLU(8, 12).double()
    block.load_state_dict(layer.experts[0].state_dict())
    assert torch.equal(y, block(x))                   # weight exactly 1, added onto exact zeros
    assert (r.topk_weight == 1).all()


def test_padding_routes_nowhere_and_outputs_zero():
    layer = make_layer(n=5, k=2).eval()
    x = torch.randn(2, 6, 8, dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 0]], dtype=torch.bool)
    rows = []
    for e in layer.experts:
        e.register_forward_pre_hook(lambda mod, args: rows.append(len(args[0])))
    y, r = layer(x, mask)
    assert sum(rows) == 2 * 8                         # K rows per real token, none for padding
    assert (y[~mask] == 0).all()
    assert (r.topk_idx[~mask] == -1).all() and (r.topk_weight[~mask] == 0).all()
    assert (r.topk_idx[mask] >= 0).all()
    packed = x[mask][None]                            # (1, 8, D): the real tokens alone
    torch.testing.assert_close(y[mask][None], dense_ref(layer, packed), rtol=1e-12, atol=1e-12)
    (gx,) = torch.autograd.grad(y, x, torch.randn_like(y))
    assert (gx[~mask] == 0).all() and (gx[mask] != 0).any()
    y0, r0 = layer(x, torch.zeros(2, 6, dtype=torch.bool))    # nothing real: zeros, no error
    assert (y0 == 0).all() and (r0.topk_idx == -1).all()


def test_bad_input_raises_naming_the_field():
    with pytest.raises(ValueError, match="top_k"):
        SparseExperts(8, 12, 4, 5)
    with pytest.raises(ValueError, match="jitter_std"):
        SparseExperts(8, 12, 4, 2, jitter_std=-1.0)
    layer = SparseExperts(8, 12, 4, 2)
    with pytest.raises(ValueError, match="x must be"):
        layer(torch.randn(2, 3, 7))
    with pytest.raises(ValueError, match="mask must be"):
        layer(torch.randn(2, 3, 8), torch.ones(2, 3))


# --------------------------------------------------------------------------- jitter


def test_jitter_changes_routing_but_experts_see_the_clean_input():
    layer = make_layer(n=6, k=2, jitter=0.5).train()
    x = torch.randn(4, 16, 8, dtype=torch.float64)
    seen = {}
    for i, e in enumerate(layer.experts):
        e.register_forward_pre_hook(lambda mod, args, i=i: seen.__setitem__(i, args[0].clone()))
    y, r = layer(x)
    clean_logits = x @ layer.router.weight.T
    clean_top = clean_logits.topk(2, dim=-1).indices
    assert not torch.equal(r.topk_idx, clean_top)     # jitter moved some tokens
    assert not torch.allclose(r.logits, clean_logits)
    flat_x, flat_idx = x.reshape(-1, 8), r.topk_idx.reshape(-1, 2)
    for i in range(6):                                # expert i got exactly its tokens' CLEAN rows
        tokens = (flat_idx == i).any(-1).nonzero().squeeze(1)
        if len(tokens):
            assert torch.equal(seen[i], flat_x[tokens])
        else:
            assert i not in seen
    # Eq. 5 with the jittered gates and the clean experts
    every = torch.stack([swiglu_ref(x, e) for e in layer.experts], dim=2)          # (B, Q, N, D)
    picked = every.gather(2, r.topk_idx[..., None].expand(-1, -1, -1, 8))          # (B, Q, K, D)
    torch.testing.assert_close(y, (r.topk_weight[..., None] * picked).sum(2), rtol=1e-12, atol=1e-12)


def test_jitter_is_gaussian_relative_noise_of_the_given_std():
    std, n = 0.05, 64
    layer = SparseExperts(n, 4, n, 2, jitter_std=std).double().train()
    with torch.no_grad():
        layer.router.weight.copy_(torch.eye(n))          # logits = the router's input
    x = torch.rand(32, 64, n, dtype=torch.float64) + 0.5
    eps = (layer(x)[1].logits / x - 1.0) / std           # x_r = x * (1 + std * eps)
    assert abs(eps.mean().item()) < 0.02 and abs(eps.std().item() - 1.0) < 0.02
    assert abs(((eps.abs() < 1).double().mean() - math.erf(1 / math.sqrt(2))).item()) < 0.01   # 68 %


def test_zero_jitter_and_evaluation_are_the_identity():
    x = torch.randn(2, 9, 8, dtype=torch.float64)
    zero = make_layer(jitter=0.0).train()
    torch.testing.assert_close(zero(x)[1].logits, x @ zero.router.weight.T, rtol=0, atol=0)
    noisy = make_layer(jitter=0.3).eval()
    clean = x @ noisy.router.weight.T
    torch.testing.assert_close(noisy(x)[1].logits, clean, rtol=0, atol=0)   # off at evaluation
    noisy.jitter_at_eval = True                                              # the robustness sweep
    assert not torch.allclose(noisy(x)[1].logits, clean)
    noisy.jitter_at_eval = False
    assert torch.equal(noisy(x)[0], make_layer(jitter=0.0).eval()(x)[0])


# --------------------------------------------------------------------------- balance loss


def cyclic_routing(n, k, strength=3.0):
    """T = N tokens, token t favours experts t..t+k-1 (mod N) equally: every expert is in exactly
    k top-k sets (f_i = k/N) and, by the cyclic symmetry, P_i = 1/N exactly."""
    logits = torch.zeros(1, n, n, dtype=torch.float64)
    expected = []
    for t in range(n):
        picks = [(t + j) % n for j in range(k)]
        logits[0, t, picks] = strength
        expected.append(sorted(picks))
    return logits, expected


@pytest.mark.parametrize("n,k", [(4, 2), (8, 2), (5, 3)])
def test_balance_loss_is_alpha_k_at_uniform_routing(n, k):
    logits, expected = cyclic_routing(n, k)
    r = route(logits, k, torch.ones(1, n, dtype=torch.bool))
    assert [sorted(row) for row in r.topk_idx[0].tolist()] == expected
    torch.testing.assert_close(balance_loss(r, alpha=0.3), torch.tensor(0.3 * k, dtype=torch.float64))


def test_balance_loss_grows_under_collapse():
    n, k, alpha = 8, 2, 0.1
    losses = []
    for s in (0.5, 2.0, 8.0):
        logits = torch.zeros(1, 10, n, dtype=torch.float64)
        logits[..., :2] = s                                       # every token picks experts 0 and 1
        logits[..., 2:] = 1e-3 * torch.arange(n - 2)               # (no exact ties among the rest)
        loss = balance_loss(route(logits, k, torch.ones(1, 10, dtype=torch.bool)), alpha)
        # f_0 = f_1 = 1, P_0 = P_1 = e^s / (2 e^s + sum of the rest)
        p = math.exp(s) / (2 * math.exp(s) + sum(math.exp(1e-3 * j) for j in range(n - 2)))
        torch.testing.assert_close(loss.item(), alpha * n * 2 * p)
        losses.append(loss.item())
    assert alpha * k < losses[0] < losses[1] < losses[2] < alpha * n


def test_balance_loss_gradient_reaches_unselected_logits():
    torch.manual_seed(1)
    T, n, k, alpha = 6, 5, 2, 0.2
    logits = torch.randn(1, T, n, dtype=torch.float64, requires_grad=True)
    r = route(logits, k, torch.ones(1, T, dtype=torch.bool))
    balance_loss(r, alpha).backward()
    # closed form with f fixed: dL/dl_tj = alpha N / T * p_tj (f_j - sum_i f_i p_ti)
    p = logits.detach()[0].softmax(-1)
    chosen = torch.zeros(T, n, dtype=torch.float64).scatter(-1, r.topk_idx[0], 1.0)
    f = chosen.mean(0)
    expected = alpha * n / T * p * (f - (p * f).sum(-1, keepdim=True))
    torch.testing.assert_close(logits.grad[0], expected, rtol=1e-12, atol=1e-14)
    assert (logits.grad[0][chosen == 0].abs() > 1e-6).all()


def test_balance_loss_ignores_padding():
    torch.manual_seed(2)
    logits = torch.randn(2, 5, 4, dtype=torch.float64)
    mask = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 0, 0]], dtype=torch.bool)
    loss = balance_loss(route(logits, 2, mask), 1.0)
    packed = logits[mask][None]
    torch.testing.assert_close(loss, balance_loss(route(packed, 2, torch.ones(1, 5, dtype=torch.bool)), 1.0))
    garbage = logits.clone()
    garbage[~mask] = 50.0 * torch.randn(int((~mask).sum()), 4, dtype=torch.float64)
    torch.testing.assert_close(loss, balance_loss(route(garbage, 2, mask), 1.0))
    with pytest.raises(ValueError, match="alpha"):
        balance_loss(route(logits, 2, mask), -1.0)


# --------------------------------------------------------------------------- routing statistics


def hand_routing():
    """5 queries (last one padding), 3 experts, top-2; labels 0, 0, 1, none, (pad)."""
    idx = torch.tensor([[[0, 1], [0, 2], [1, 0], [2, 1], [-1, -1]]])
    mask = torch.tensor([[1, 1, 1, 1, 0]], dtype=torch.bool)
    r = RouterOutput(torch.zeros(1, 5, 3), idx, torch.full((1, 5, 2), 0.5), mask)
    return r, torch.tensor([[0, 0, 1, -1, 2]])


def test_routing_stats_hand_counted():
    r, labels = hand_routing()
    s = routing_stats([r, r], labels)
    t = torch.tensor
    assert s["tokens"].tolist() == [4, 4]
    torch.testing.assert_close(s["first"][0], t([2, 1, 1]) / 4, check_dtype=False)
    torch.testing.assert_close(s["second"][1], t([1, 2, 1]) / 4, check_dtype=False)
    torch.testing.assert_close(s["either"][0], t([3, 3, 2]) / 4, check_dtype=False)
    assert s["class_tokens"][0].tolist() == [2, 1, 0]      # the padded query's label counts nowhere
    for key, expected in (("class_first", [[1, 0, 0], [0, 1, 0], [0, 0, 0]]),
                          ("class_second", [[0, .5, .5], [1, 0, 0], [0, 0, 0]]),
                          ("class_either", [[1, .5, .5], [1, 1, 0], [0, 0, 0]])):
        torch.testing.assert_close(s[key][0], t(expected), check_dtype=False)
    with pytest.raises(ValueError, match="labels"):
        routing_stats([r], t([[0, 0, 3, 0, 0]]))


def test_routing_stats_top1_and_merging_frames():
    torch.manual_seed(3)
    logits = torch.randn(4, 6, 5)
    mask = torch.rand(4, 6) > 0.3
    labels = torch.randint(-1, 3, (4, 6))
    s1 = routing_stats([route(logits, 1, mask)])
    assert (s1["second"] == 0).all()
    torch.testing.assert_close(s1["first"], s1["either"])
    whole = routing_stats([route(logits, 2, mask)], labels)
    parts = [routing_stats([route(logits[sl], 2, mask[sl])], labels[sl]) for sl in (slice(0, 1), slice(1, 4))]
    merged = merge_routing_stats(parts)
    for key in ("tokens", "first", "second", "either", "class_tokens", "class_first", "class_either"):
        torch.testing.assert_close(merged[key], whole[key])


# --------------------------------------------------------------------------- parameters, bench


def test_param_counts_total_and_active():
    D, H, N, K = 8, 12, 6, 2
    layer = SparseExperts(D, H, N, K)
    assert param_counts(layer) == (N * 3 * D * H + D * N, K * 3 * D * H + D * N)
    model = nn.Sequential(nn.Linear(D, D), layer)
    assert param_counts(model) == (D * D + D + N * 3 * D * H + D * N, D * D + D + K * 3 * D * H + D * N)


def test_bench_dense_path_equals_the_dense_reference():
    """The benchmark's dense all-experts computation is the same function as the test's oracle."""
    layer = make_layer(n=5, k=2).eval()
    x = torch.randn(2, 6, 8, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(dense_forward(layer, x), dense_ref(layer, x), rtol=1e-12, atol=1e-12)


def test_bench_runs_on_a_tiny_configuration(capsys):
    """The summary is the ratios of the timings it reports (growth from the smallest to the largest
    N; dense / sparse at the largest N when 16 is not timed), and each row's parameters are the
    hand count: N SwiGLU experts of 3 D H weights and a D x N router, K of the experts active."""
    D = H = 8
    cfg = BenchConfig(tokens=32, dim=D, hidden=H, experts=(2, 4), warmup=0, repeats=1)
    res = bench(cfg)
    assert set(res["sparse"]) == set(res["dense"]) == {2, 4}
    assert res["growth"] == res["sparse"][4] / res["sparse"][2]
    assert res["speedup"] == res["dense"][4] / res["sparse"][4]
    lines = capsys.readouterr().out.strip().splitlines()
    for n in (2, 4):
        row = next(line for line in lines if line.startswith(f"  N={n:2d}"))
        total, active = n * 3 * D * H + D * n, cfg.top_k * 3 * D * H + D * n
        assert row.endswith(f"params total {total:,} active {active:,}"), row
    assert lines[-1] == (f"sparse N=4 / N=2 = {res['growth']:.2f} (target <= 1.25); "
                         f"dense / sparse at N=4 = {res['speedup']:.2f}x (target >= 3)")


# --------------------------------------------------------------------------- upcycling (Sparse Upcycling)
