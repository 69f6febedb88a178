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
  renormalise" (docs/conventions.md, "Readings of the paper"). With K = 1 the weight is exactly
  1, so only the balance loss then trains the router.
- Eq. 9: f_i is the fraction of (real) tokens whose top-K contains expert i, so sum_i f_i = K;
  P_i is the mean of the FULL softmax over experts (Eq. 10), which is what carries gradient to
  the logits of experts that were not chosen. At uniform routing (f_i = K/N, P_i = 1/N) the
  loss is alpha * K.
- Several decoder layers: `balance_loss` is one layer's loss, and training (losses.py) SUMS the
  per-layer losses (the paper adds "an auxiliary loss ... for the sparse expert transformer
  layer", one per such layer), so at uniform routing the total is alpha * K * (number of layers).
- alpha: the paper gives no value. It is config.TrainConfig.balance_alpha = 0.01, the Switch
  Transformer value (arXiv 2101.03961; Mesh-TF `moe.py` `loss_coef=1e-2`, docs/references.md
  §7), which uses the same N * sum f_i P_i form. Eq. 11's beta_4 multiplies it again in the
  total loss.
- Jitter (Table 8, "jitter ratio"): Gaussian noise relative to the input,
  x_r = x * (1 + sigma * eps), eps ~ N(0, 1), on a router-only copy: the experts always see
  the clean x (as in Mesh-TF's Switch jitter, unlike the in-place HF versions). It is on in
  training, off at evaluation unless `jitter_at_eval` is set (the robustness sweep). The
  default sigma = 1e-3 is the best column of Table 8.
- Padding: padded tokens route nowhere (`topk_idx = -1`, `topk_weight = 0`), output zero, and
  count nowhere in the balance loss or the routing statistics.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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


def balance_loss(r: RouterOutput, alpha: float) -> Tensor:
    """Eq. 8-10 for one layer: L = alpha * N * sum_i f_i * P_i.

    f_i (Eq. 9): fraction of real tokens whose top-K contains expert i (sum_i f_i = K).
    P_i (Eq. 10): mean over real tokens of the full softmax probability of expert i.
    At uniform routing L = alpha * K; under collapse onto K experts it tends to alpha * N.
    alpha: config.TrainConfig.balance_alpha (the paper gives none).
    """
    if alpha < 0:
        raise ValueError(f"balance_loss: alpha must be >= 0, got {alpha}")
    N = r.logits.shape[-1]
    m = r.mask.reshape(-1)                                          # (T,) real tokens
    T = m.sum().clamp_min(1)                                        # no real token -> loss 0
    dtype = torch.promote_types(r.logits.dtype, torch.float32)       # fp32 at least under autocast
    probs = r.logits.reshape(-1, N).softmax(-1, dtype=dtype) * m[:, None]        # (T, N) p_i(x)
    idx = r.topk_idx.reshape(m.shape[0], -1)                        # (T, K), -1 on padding
    chosen = (F.one_hot(idx.clamp_min(0), N).sum(1) * m[:, None]).to(dtype)      # (T, N) OneHot(TopK)
    f = chosen.sum(0) / T                                           # Eq. 9
    P = probs.sum(0) / T                                            # Eq. 10
    return alpha * N * (f * P).sum()                                # Eq. 8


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
