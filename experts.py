"""Sparse map-element experts: the router (Eq. 4), SwiGLU experts with dropless sparse dispatch
(Eq. 5-6), the auxiliary expert balance loss (Eq. 8-10) and router jitter (App. B, Table 8).

Paper: "MapExpert", section "Sparse Expert Transformer Layer", section "Auxiliary Expert Balance
Loss", Appendix A (router analysis, Fig. 4) and Appendix B (robustness to jitter, Table 8).

The layer replaces the feed-forward block of a decoder layer. Each token (map-element query)
x is sent to its top-K of N SwiGLU experts and gets back

    y = sum_i R_i(x) * E_i(x),   R(x) = SoftMax(TopK(x W_r))          (Eq. 4-6)

Only the K chosen experts run on a token ("dropless": no capacity, no token is ever dropped),
so the compute stays that of K experts whatever N is, while the parameters grow with N
(the paper's total versus active parameter count, see `param_counts`).

Readings of the paper where it is ambiguous (this project's choices):
- Eq. 4: softmax over the top-K logits only, which equals "full softmax, keep top-K,
  renormalise" (design.md). With K = 1 the weight is exactly 1, so only the balance loss then
  trains the router.
- Eq. 9: f_i is the fraction of (real) tokens whose top-K contains expert i, so sum_i f_i = K;
  P_i is the mean of the FULL softmax over experts (Eq. 10), which is what carries gradient to
  the logits of experts that were not chosen. At uniform routing (f_i = K/N, P_i = 1/N) the
  loss is alpha * K.
- Several decoder layers: the loss is the mean of the per-layer losses (the paper adds "an
  auxiliary loss ... for the sparse expert transformer layer"), so its scale does not depend on
  the number of layers (still alpha * K at uniform routing).
- alpha: the paper gives no value. Default `BALANCE_ALPHA = 0.01`, the Switch Transformer
  value (arXiv 2101.03961; Mesh-TF `moe.py` `loss_coef=1e-2`), which uses the same
  N * sum f_i P_i form. Eq. 11's beta_4 multiplies it again in the total loss.
- Jitter (Table 8, "jitter ratio"): Gaussian noise relative to the input,
  x_r = x * (1 + sigma * eps), eps ~ N(0, 1), on a router-only copy: the experts always see
  the clean x (as in Mesh-TF's Switch jitter, unlike the in-place HF versions). It is on in
  training, off at evaluation unless `jitter_at_eval` is set (the robustness sweep). The
  default sigma = 1e-3 is the best column of Table 8.
- Padding: padded tokens route nowhere (`topk_idx = -1`, `topk_weight = 0`), output zero, and
  count nowhere in the balance loss or the routing statistics.
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BALANCE_ALPHA = 0.01     # Switch Transformer's alpha (the paper gives none), see module docstring
JITTER_STD = 1e-3        # best column of the paper's Table 8


class SwiGLU(nn.Module):
    """One expert E_i: w2(silu(x w1) * (x w3)), bias-free (the LLaMA form).

    w1 (gate) and w3 (value) are stored as one (2 * hidden, dim) Linear, `w13`, so an expert is
    two matrix products: fewer, larger kernels matter when N experts each see few tokens.
    """

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        if dim < 1 or hidden < 1:
            raise ValueError(f"SwiGLU: dim and hidden must be >= 1, got dim={dim}, hidden={hidden}")
        self.w13 = nn.Linear(dim, 2 * hidden, bias=False)   # rows [0, hidden): w1, [hidden, 2h): w3
        self.w2 = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., D) -> (..., D)."""
        gate, value = self.w13(x).chunk(2, dim=-1)          # (..., H) each
        return self.w2(F.silu(gate) * value)


@dataclass
class RouterOutput:
    """What the router decided for one layer; the balance loss and Fig. 4 read it."""

    logits: Tensor       # (B, Q, N) router logits x W_r (before top-k), on the jittered input
    topk_idx: Tensor     # (B, Q, K) long, experts by decreasing logit; -1 on padded tokens
    topk_weight: Tensor  # (B, Q, K) softmax over the top-K logits (Eq. 4); 0 on padded tokens
    mask: Tensor         # (B, Q) bool, True for real tokens


def route(logits: Tensor, top_k: int, mask: Tensor) -> RouterOutput:
    """Eq. 4, R(x) = SoftMax(TopK(x W_r)), from the logits.

    logits: (B, Q, N); mask: (B, Q) bool. Padded tokens get expert -1 and weight 0.
    """
    top_logits, topk_idx = logits.topk(top_k, dim=-1)          # (B, Q, K), sorted: first choice at 0
    topk_weight = top_logits.softmax(dim=-1)                     # Eq. 4: softmax over the top-K only
    pad = ~mask[..., None]
    return RouterOutput(logits, topk_idx.masked_fill(pad, -1), topk_weight.masked_fill(pad, 0.0), mask)


class SparseExperts(nn.Module):
    """The sparse map-element expert block (Eq. 5-6): router + N SwiGLU experts, top-K dropless.

    Dispatch: the (token, choice) pairs are sorted by expert once; each expert runs on its
    contiguous slice of gathered tokens (experts with no token are skipped), and the weighted
    outputs are scattered back to the tokens' places with one `index_add`. No per-token loop.
    """

    def __init__(self, dim: int, hidden: int, num_experts: int = 8, top_k: int = 2,
                 jitter_std: float = JITTER_STD):
        super().__init__()
        if num_experts < 1:
            raise ValueError(f"SparseExperts: num_experts must be >= 1, got {num_experts}")
        if not 1 <= top_k <= num_experts:
            raise ValueError(f"SparseExperts: top_k must be in [1, num_experts={num_experts}], got {top_k}")
        if jitter_std < 0:
            raise ValueError(f"SparseExperts: jitter_std must be >= 0, got {jitter_std}")
        self.dim, self.num_experts, self.top_k = dim, num_experts, top_k
        self.jitter_std = jitter_std
        self.jitter_at_eval = False    # switch jitter on at evaluation (Table 8's robustness sweep)
        self.router = nn.Linear(dim, num_experts, bias=False)      # W_r of Eq. 4
        self.experts = nn.ModuleList(SwiGLU(dim, hidden) for _ in range(num_experts))

    def jitter(self, x: Tensor) -> Tensor:
        """The router's input: x * (1 + sigma * eps), eps ~ N(0, 1), when jitter is active.

        A new tensor, so the experts keep reading the clean x. x: (B, Q, D).
        """
        if self.jitter_std == 0 or not (self.training or self.jitter_at_eval):
            return x
        return x * (1.0 + self.jitter_std * torch.randn_like(x))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> tuple[Tensor, RouterOutput]:
        """x: (B, Q, D); mask: (B, Q) bool (True = real token) or None (all real).

        Returns y (B, Q, D), zero on padded tokens, and the RouterOutput.
        """
        if x.dim() != 3 or x.shape[-1] != self.dim:
            raise ValueError(f"SparseExperts: x must be (B, Q, {self.dim}), got {tuple(x.shape)}")
        B, Q, D = x.shape
        if mask is None:
            mask = torch.ones(B, Q, dtype=torch.bool, device=x.device)
        elif mask.shape != (B, Q) or mask.dtype != torch.bool:
            raise ValueError(f"SparseExperts: mask must be bool (B, Q) = {(B, Q)}, "
                             f"got {mask.dtype} {tuple(mask.shape)}")
        r = route(self.router(self.jitter(x)), self.top_k, mask)   # Eq. 4 on the jittered input

        N, K = self.num_experts, self.top_k
        flat_x = x.reshape(B * Q, D)
        expert_of = r.topk_idx.reshape(-1)                          # (B*Q*K,) expert of each pair
        key = torch.where(expert_of >= 0, expert_of, N)             # padding sorts last, as "expert N"
        order = torch.argsort(key, stable=True)                     # pairs grouped by expert
        counts = torch.bincount(key, minlength=N + 1).tolist()      # one host sync per layer call
        order = order[: len(order) - counts[N]]                     # drop the padded pairs
        if len(order) == 0:                                         # nothing real: all outputs zero
            return x.new_zeros(B, Q, D), r
        token = order // K                                          # (T_pairs,) token of each pair
        chunks = flat_x.index_select(0, token).split(counts[:N])    # expert i's tokens, contiguous
        out = torch.cat([e(c) for e, c in zip(self.experts, chunks, strict=True) if len(c)])   # E_i(x)
        out = out * r.topk_weight.reshape(-1)[order, None]          # R_i(x) E_i(x)
        y = out.new_zeros(B * Q, D).index_add(0, token, out)        # Eq. 5: sum over the K choices
        return y.view(B, Q, D), r


def balance_loss(outputs: RouterOutput | list[RouterOutput], alpha: float = BALANCE_ALPHA) -> Tensor:
    """Eq. 8-10, L = alpha * N * sum_i f_i * P_i, the mean over layers when given a list.

    f_i (Eq. 9): fraction of real tokens whose top-K contains expert i (sum_i f_i = K).
    P_i (Eq. 10): mean over real tokens of the full softmax probability of expert i.
    At uniform routing L = alpha * K; under collapse onto K experts it tends to alpha * N.
    """
    if isinstance(outputs, RouterOutput):
        outputs = [outputs]
    if not outputs:
        raise ValueError("balance_loss: outputs is empty (no sparse expert layer ran)")
    if alpha < 0:
        raise ValueError(f"balance_loss: alpha must be >= 0, got {alpha}")
    losses = []
    for r in outputs:
        N = r.logits.shape[-1]
        m = r.mask.reshape(-1)                                      # (T,) real tokens
        T = m.sum().clamp_min(1)                                    # no real token -> loss 0
        dtype = torch.promote_types(r.logits.dtype, torch.float32)   # fp32 at least under autocast
        probs = r.logits.reshape(-1, N).softmax(-1, dtype=dtype) * m[:, None]    # (T, N) p_i(x)
        idx = r.topk_idx.reshape(m.shape[0], -1)                    # (T, K), -1 on padding
        chosen = (F.one_hot(idx.clamp_min(0), N).sum(1) * m[:, None]).to(dtype)  # (T, N) OneHot(TopK)
        f = chosen.sum(0) / T                                       # Eq. 9
        P = probs.sum(0) / T                                        # Eq. 10
        losses.append(alpha * N * (f * P).sum())                    # Eq. 8
    return torch.stack(losses).mean()


# --------------------------------------------------------------------------- routing statistics


def routing_stats(outputs: list[RouterOutput], labels: Tensor | None = None, num_classes: int = 3) -> dict:
    """Fig. 4: per layer, how often each expert is the first, the second, or either choice.

    outputs: one RouterOutput per layer (one forward pass). labels: (B, Q) long map class of each
    query (0 ped_crossing, 1 divider, 2 boundary; -1 = no class, e.g. an unmatched query), or None.
    Padded tokens count nowhere. Returns, with L layers, N experts and C = num_classes:
      "tokens" (L,) long, "first" / "second" / "either" (L, N) float64 fractions of the real tokens
      ("second" is all zero when K = 1; "either" sums to K over experts);
      with labels also "class_tokens" (L, C) and "class_first" / "class_second" / "class_either"
      (L, C, N), fractions of that class's tokens (0 for a class with no token);
      "counts": the integer counts behind all of these (what `merge_routing_stats` adds up).
    """
    if not outputs:
        raise ValueError("routing_stats: outputs is empty (no sparse expert layer ran)")
    if labels is not None and labels.shape != outputs[0].mask.shape:
        raise ValueError(f"routing_stats: labels must be (B, Q) = {tuple(outputs[0].mask.shape)}, "
                         f"got {tuple(labels.shape)}")
    rows: dict[str, list[Tensor]] = {}
    for layer, r in enumerate(outputs):
        N, K = r.logits.shape[-1], r.topk_idx.shape[-1]
        if layer and N != rows["first"][0].shape[0]:
            raise ValueError(f"routing_stats: layer {layer} has {N} experts, layer 0 has "
                             f"{rows['first'][0].shape[0]}")
        m = r.mask.reshape(-1)
        idx = r.topk_idx.reshape(m.shape[0], K)[m].cpu()            # (T_real, K), real tokens only
        counts = {"tokens": torch.tensor(len(idx))}
        if labels is not None:
            lab = labels.reshape(-1)[m].cpu()                       # (T_real,)
            if ((lab < -1) | (lab >= num_classes)).any():
                raise ValueError(f"routing_stats: labels of real tokens must be in [-1, {num_classes}), "
                                 f"got values {sorted(set(lab.tolist()))}")
            counts["class_tokens"] = torch.bincount(lab[lab >= 0], minlength=num_classes)
        # rank 0, rank 1 (empty when K = 1) and any rank; each (T_real, k) of expert ids
        for name, chosen in (("first", idx[:, :1]), ("second", idx[:, 1:2]), ("either", idx)):
            counts[name] = torch.bincount(chosen.reshape(-1), minlength=N)
            if labels is not None:
                cls = lab[:, None].expand_as(chosen).reshape(-1)     # class of each counted choice
                keep = cls >= 0
                pair = cls[keep] * N + chosen.reshape(-1)[keep]      # (class, expert) as one id
                counts["class_" + name] = torch.bincount(pair, minlength=num_classes * N).view(num_classes, N)
        for name, c in counts.items():
            rows.setdefault(name, []).append(c)
    return _fractions({name: torch.stack(c) for name, c in rows.items()})


def merge_routing_stats(stats: list[dict]) -> dict:
    """Pools `routing_stats` of several forward passes (frames) by adding their counts."""
    if not stats:
        raise ValueError("merge_routing_stats: stats is empty")
    return _fractions({name: sum(s["counts"][name] for s in stats) for name in stats[0]["counts"]})


def _fractions(counts: dict[str, Tensor]) -> dict:
    """counts -> the routing_stats dict: counts divided by the matching number of tokens."""
    out = {"tokens": counts["tokens"], "counts": counts}
    if "class_tokens" in counts:
        out["class_tokens"] = counts["class_tokens"]
    for name in ("first", "second", "either"):
        out[name] = counts[name].double() / counts["tokens"].clamp_min(1)[:, None]
        if "class_tokens" in counts:
            out["class_" + name] = (counts["class_" + name].double()
                                    / counts["class_tokens"].clamp_min(1)[..., None])
    return out


def param_counts(module: nn.Module) -> tuple[int, int]:
    """(total, active) parameter counts, the paper's "sparse expression".

    active = what one token uses: every parameter except, in each SparseExperts layer, the
    N - K experts that the token does not run.
    """
    total = sum(p.numel() for p in module.parameters())
    idle = sum((m.num_experts - m.top_k) * sum(p.numel() for p in m.experts[0].parameters())
               for m in module.modules() if isinstance(m, SparseExperts))
    return total, total - idle


# --------------------------------------------------------------------------- benchmark


def dense_forward(layer: SparseExperts, x: Tensor) -> Tensor:
    """The same output as `layer(x)` (no padding) computed densely: all N experts on every token,
    gates zero outside the top-K. What the sparse dispatch avoids. x: (B, Q, D) -> (B, Q, D)."""
    r = route(layer.router(layer.jitter(x)), layer.top_k, torch.ones(x.shape[:2], dtype=torch.bool,
                                                                      device=x.device))
    gates = torch.zeros_like(r.logits).scatter(-1, r.topk_idx, r.topk_weight)    # (B, Q, N)
    return sum(gates[..., i, None] * e(x) for i, e in enumerate(layer.experts))


@dataclass
class BenchConfig:
    """Sizes of `--bench`. The claim "cost independent of N" is about compute; it shows when each
    expert still gets enough tokens (2 * tokens / N) for its matrix products to dominate its fixed
    per-call costs (kernel calls, its weights and fresh weight gradients): the "paper" preset. At
    the "toy" preset's 400 tokens an expert of N = 32 sees ~25 tokens and those costs show."""

    tokens: int = 2048                  # tokens per call (B * Q); a few batches of decoder queries
    dim: int = 256                      # token width (MapTracker / StreamMapNet decoder embed dim)
    hidden: int = 512                   # SwiGLU hidden width (their decoder FFN width)
    top_k: int = 2                      # K, the paper's setting
    experts: tuple[int, ...] = (4, 8, 16, 32)   # the N values compared
    warmup: int = 2                     # untimed calls first (allocator, caches)
    repeats: int = 7                    # timed calls; the median is reported
    threads: int = 1                    # torch.set_num_threads, fixed so the figures compare


BENCH_PRESETS = {
    "paper": BenchConfig(),                                   # paper-like widths: compute dominates
    "toy": BenchConfig(tokens=400, dim=128, hidden=256),      # the toy model's decoder (B*Q ~ 400)
}


def _fwd_bwd_seconds(fn, x: Tensor, grad: Tensor, module: nn.Module) -> float:
    """CPU seconds of one forward + backward of fn(x), with fresh gradients as in a training step.

    Process CPU time, not wall time: on a shared machine the time spent descheduled would
    otherwise land on whichever configuration happened to be running.
    """
    module.zero_grad(set_to_none=True)
    x.grad = None
    t0 = time.process_time()
    fn(x).backward(grad)
    return time.process_time() - t0


def bench(cfg: BenchConfig) -> dict:
    """Forward + backward time of the sparse layer and of the dense all-experts computation.

    The configurations are timed round-robin (one call of each per round), so slow drifts of
    the machine hit them all alike; each figure is the median over the timed rounds.
    """
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    print(f"bench: {cfg.tokens} tokens, dim {cfg.dim}, hidden {cfg.hidden}, K={cfg.top_k}, "
          f"{cfg.threads} thread(s), fwd+bwd CPU time, median of {cfg.repeats} rounds after "
          f"{cfg.warmup} warm-up")
    x = torch.randn(1, cfg.tokens, cfg.dim, requires_grad=True)
    grad = torch.randn(1, cfg.tokens, cfg.dim)
    layers = {n: SparseExperts(cfg.dim, cfg.hidden, n, cfg.top_k).eval() for n in cfg.experts}
    runs = {}
    for n, layer in layers.items():
        with torch.no_grad():   # the two paths must agree before their times mean anything
            torch.testing.assert_close(layer(x)[0], dense_forward(layer, x), rtol=1e-4, atol=1e-5)
        layer.train()           # timed as in training: jitter on
        runs[("sparse", n)] = lambda v, m=layer: m(v)[0]
        runs[("dense", n)] = lambda v, m=layer: dense_forward(m, v)
    times = {key: [] for key in runs}
    t_start = time.perf_counter()
    rounds = cfg.warmup + cfg.repeats
    for i in range(rounds):
        for (kind, n), fn in runs.items():
            t = _fwd_bwd_seconds(fn, x, grad, layers[n])
            if i >= cfg.warmup:
                times[(kind, n)].append(t)
        eta = (time.perf_counter() - t_start) / (i + 1) * (rounds - i - 1)
        print(f"  round {i + 1}/{rounds}  ETA {eta:.0f} s", flush=True)
    sparse = {n: statistics.median(times[("sparse", n)]) for n in cfg.experts}
    dense = {n: statistics.median(times[("dense", n)]) for n in cfg.experts}
    for n, layer in layers.items():
        total, active = param_counts(layer)
        print(f"  N={n:2d}  sparse {sparse[n] * 1e3:8.2f} ms  dense {dense[n] * 1e3:8.2f} ms  "
              f"dense/sparse {dense[n] / sparse[n]:5.2f}x  params total {total:,} active {active:,}")
    lo, hi = min(cfg.experts), max(cfg.experts)
    mid = 16 if 16 in cfg.experts else hi
    result = {"sparse": sparse, "dense": dense, "growth": sparse[hi] / sparse[lo],
              "speedup": dense[mid] / sparse[mid]}
    print(f"sparse N={hi} / N={lo} = {result['growth']:.2f} (target <= 1.25); "
          f"dense / sparse at N={mid} = {result['speedup']:.2f}x (target >= 3)")
    return result


def main() -> None:
    p = argparse.ArgumentParser(description="Sparse map-element experts (MapExpert Eq. 4-10). "
                                "--bench times the sparse layer against the dense all-experts computation.")
    p.add_argument("--bench", action="store_true", help="run the forward+backward timing benchmark")
    p.add_argument("--preset", choices=sorted(BENCH_PRESETS), default="paper",
                   help="bench sizes: 'paper' (2048 tokens, dim 256, hidden 512) or 'toy' "
                        "(400 tokens, dim 128, hidden 256)")
    p.add_argument("--tokens", type=int, help="override the preset's token count")
    p.add_argument("--threads", type=int, help="override torch.set_num_threads (preset: 1)")
    p.add_argument("--repeats", type=int, help="override the number of timed calls (preset: 7)")
    args = p.parse_args()
    if not args.bench:
        p.print_help()
        return
    cfg = BENCH_PRESETS[args.preset]
    overrides = {k: v for k, v in vars(args).items() if k in ("tokens", "threads", "repeats") and v}
    bench(BenchConfig(**{**cfg.__dict__, **overrides}))


if __name__ == "__main__":
    main()
