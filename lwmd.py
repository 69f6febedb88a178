"""BEV temporal fusion: ego-motion alignment, stacking (Eq. 1), its solved weights (Eq. 2-3), the
MapTracker concat-and-conv baseline, and Learnable Weighted Moving Descent (LWMD, Eq. 7).

Paper: "MapExpert", section "Dominance of Outdated Historical Data in the Current Frame" (Eq. 1-3)
and section "Learnable Weighted Moving Descent" (Eq. 7).

Every fusion module is called frame by frame as

    fused, memory = fusion(bev (B, C, H, W), ego2global (B, 4, 4) float64, memory)

with memory None at the first frame of a scene; `fusion.reset(memory, keep (B,) bool)` gives "no
history" (zeros, as design.md reads Eq. 1) to the samples with keep=False. The memory (`History`)
keeps each previous fused BEV in the ego frame it was computed in, with its pose, and warps it
straight into the current frame when it is used, so each is resampled once per use (MapTracker's
`g2e_hist @ e2g_curr`, reference/anchors.md), never re-warped from frame to frame.

What the numbers of Eq. 1-3 show (`stacking_weights`, `python lwmd.py --table`): unrolling
Eq. 1 gives C_t = sum_n w_n F_{t-n} with w_0 = 1/S and, inside the window (1 <= n <= S-1),
w_n = (S+1)^(n-1) / S^(n+1): the history weights GROW with age by (S+1)/S, so for S >= 3 the
oldest frame of the window outweighs the previous one (w_2 = (S+1)/S^3 > w_1 = 1/S^2) and the
largest history weight sits at n = S-1. The weights sum to 1, so the history holds 1 - 1/S of
C_t (more than the current frame for S >= 3), and the mean age of what C_t holds is
S(S-1)/2 frames (10 for MapTracker's S = 5). Eq. 3's three coefficients are exact, but its
remainders are not small: R2 holds 1 - (S+1)^2/S^3 of the weight (R1: 1/8 for S = 2; R2: 11/27,
39/64, 89/125 for S = 3..5), more than the three written terms together for S >= 4.

LWMD with the linear f(F, C) = gamma * C is an exponential moving average: weights beta * gamma^n,
largest at the current frame and falling with age for 0 < gamma < 1; beta = gamma = 1/2 is S = 2
stacking exactly. At the same current share and total weight as S-stacking (beta = 1/S,
gamma = 1 - 1/S) its mean age is S - 1 frames instead of S(S-1)/2.

Readings of the paper where it is ambiguous (this project's choices):
- Eq. 1 exactly as written, over warped history; missing history (first frames, cells outside
  the previous view) is zero. `stacking_weights` returns the full coefficient w_n of F_{t-n}
  (the paper's Eq. 2 pulls out 1/S, so its W_{t-n} = S * w_n).
- Eq. 7: f(F_t, C_{t-1}) = gamma * C_{t-1} + g(F_t, C_{t-1}, valid), where C_{t-1} is warped
  into the current frame, gamma is a learnable decay (the linear special case of the issue) and
  g is two 3x3 convs that also see the warp's valid mask (so it can tell "no history" from
  "zero history"). beta and gamma are scalars (the paper's "learnable parameter") or
  per-channel. Init: beta = 1, gamma = 0.2, g's output conv zero, so training starts as an exact
  moving average dominated by the current frame (weights 1, 0.2, 0.04, ...; feature scale
  1 -> 1.25 over a clip) and g learns from the first step on (its output layer gets gradient).
- The concat baseline is MapTracker's TemporalNet (reference/anchors.md): concat of the current
  BEV and the S-1 warped previous fused BEVs, conv3x3 (SC -> C) + BN + ReLU, one ResBlock, added
  to the current BEV. MapTracker applies it after each encoder layer; here it runs once, where
  LWMD runs ("after the BEV encoder", the paper's ablation).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from fractions import Fraction

import torch
import torch.nn.functional as F
from torch import Tensor, nn

DEFAULT_ROI = (60.0, 30.0)   # (rx, ry) metres, design.md

# ---------------------------------------------------------------------------------------------
# Ego-motion alignment (design.md: W along x from -rx/2, H along y from +ry/2, cell centres)
# ---------------------------------------------------------------------------------------------


def cell_centres(roi, H: int, W: int, dtype=torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """Cell centres x_j = -rx/2 + (j+0.5) rx/W (W,) and y_i = ry/2 - (i+0.5) ry/H (H,), metres."""
    rx, ry = roi
    x = -rx / 2 + (torch.arange(W, dtype=dtype, device=device) + 0.5) * (rx / W)
    y = ry / 2 - (torch.arange(H, dtype=dtype, device=device) + 0.5) * (ry / H)
    return x, y


def _check_pose(name: str, pose: Tensor, B: int) -> None:
    if pose.shape != (B, 4, 4):
        raise ValueError(f"{name}: expected shape ({B}, 4, 4), got {tuple(pose.shape)}")


def relative_pose(prev_ego2global: Tensor, curr_ego2global: Tensor) -> Tensor:
    """prev2curr (B, 4, 4) float64 = inv(curr_ego2global) @ prev_ego2global: maps points in the
    previous ego frame into the current one. Both inputs (B, 4, 4)."""
    if prev_ego2global.shape != curr_ego2global.shape or prev_ego2global.shape[-2:] != (4, 4):
        raise ValueError(f"relative_pose: poses must both be (B, 4, 4), got "
                         f"{tuple(prev_ego2global.shape)} and {tuple(curr_ego2global.shape)}")
    return torch.linalg.solve(curr_ego2global.double(), prev_ego2global.double())


def align_bev(prev: Tensor, prev_ego2global: Tensor, curr_ego2global: Tensor,
              roi=DEFAULT_ROI) -> tuple[Tensor, Tensor]:
    """Warp a previous BEV into the current ego frame.

    prev (B, C, H, W) computed at prev_ego2global (B, 4, 4); curr_ego2global (B, 4, 4).
    Returns warped (B, C, H, W) and valid (B, 1, H, W) bool, True where the current cell centre
    lies inside the previous view. Each current cell centre is mapped into the previous frame
    (curr2prev = inv(prev2curr), float64) and sampled bilinearly with grid_sample's
    align_corners=False, whose pixel centres are exactly design.md's cell centres, so a pure
    translation by k cells moves the map by exactly k cells. Outside the previous view the
    samples are zero (within half a cell of its edge they blend with that zero).
    """
    if prev.dim() != 4:
        raise ValueError(f"align_bev: prev must be (B, C, H, W), got {tuple(prev.shape)}")
    B, _, H, W = prev.shape
    _check_pose("align_bev: prev_ego2global", prev_ego2global, B)
    _check_pose("align_bev: curr_ego2global", curr_ego2global, B)
    rx, ry = roi
    curr2prev = torch.linalg.inv(relative_pose(prev_ego2global, curr_ego2global))  # (B, 4, 4)
    x, y = cell_centres(roi, H, W, device=prev.device)
    yy, xx = torch.meshgrid(y, x, indexing="ij")                                    # (H, W)
    pts = torch.stack([xx, yy, torch.zeros_like(xx), torch.ones_like(xx)], -1)     # (H, W, 4)
    p = torch.einsum("bij,hwj->bhwi", curr2prev.to(prev.device), pts)              # (B, H, W, 4)
    grid = torch.stack([p[..., 0] / (rx / 2), -p[..., 1] / (ry / 2)], -1)          # (B, H, W, 2)
    valid = (grid.abs() <= 1).all(-1)[:, None]                                      # (B, 1, H, W)
    warped = F.grid_sample(prev, grid.to(prev.dtype), mode="bilinear", padding_mode="zeros",
                           align_corners=False)
    return warped, valid


# ---------------------------------------------------------------------------------------------
# Eq. 1-3: what stacking does to the weights of past frames (exact fractions)
# ---------------------------------------------------------------------------------------------


def stacking_weights(S: int, T: int) -> list[Fraction]:
    """Eq. 2 solved exactly: the coefficient w_n of F_{t-n} in C_t, n = 0..T-1 (T frames seen).

    Eq. 1, C_t = F_t / S + (1/S) sum_{n=1}^{S-1} C_{t-n} with zero history before the first
    frame, is linear and time-invariant, so C_t = sum_n w_n F_{t-n} with
        w_0 = 1/S,   w_k = (1/S) sum_{n=1}^{S-1} w_{k-n}   (w_j = 0 for j < 0).
    The paper's Eq. 2 writes C_t = F_t/S + (1/S) sum W_{t-n} F_{t-n}, i.e. W_{t-n} = S * w_n.
    """
    if S < 2:
        raise ValueError(f"stacking_weights: S must be >= 2 (paper: S >= 2), got {S}")
    if T < 1:
        raise ValueError(f"stacking_weights: T must be >= 1, got {T}")
    w = [Fraction(1, S)]
    for k in range(1, T):
        w.append(Fraction(1, S) * sum(w[k - n] for n in range(1, S) if k - n >= 0))
    return w


def eq3_coefficients(S: int) -> tuple[Fraction, Fraction, Fraction]:
    """Eq. 3 as printed: the coefficients of F_t, F_{t-1}, F_{t-2}."""
    if S < 2:
        raise ValueError(f"eq3_coefficients: S must be >= 2, got {S}")
    if S == 2:
        return Fraction(1, S), Fraction(1, S**2), Fraction(1, S**3)        # Eq. 3, S = 2
    return Fraction(1, S), Fraction(1, S**2), Fraction(S + 1, S**3)        # Eq. 3, S > 2


@dataclass
class StackingSummary:
    """The numbers behind the paper's claim for one S, exact (see the module docstring)."""
    S: int
    weights: list[Fraction]      # w_0..w_{T-1}, Eq. 2
    current: Fraction            # w_0, the current frame's share (= 1/S)
    history: Fraction            # sum_{n=1}^{T-1} w_n at horizon T
    history_limit: Fraction      # T -> inf: 1 - 1/S (the weights sum to 1)
    eq3: tuple[Fraction, Fraction, Fraction]   # Eq. 3's printed coefficients
    eq3_ok: tuple[bool, bool, bool]            # each equals w_0, w_1, w_2
    remainder: Fraction          # weight left in R1 (S = 2) / R2 (S > 2): sum_{n>=3} w_n, horizon T
    remainder_limit: Fraction    # T -> inf: 1 - (w_0 + w_1 + w_2)
    mean_age: Fraction           # T -> inf: sum_n n w_n = S(S-1)/2 frames


def stacking_summary(S: int, T: int = 30) -> StackingSummary:
    """Summary of Eq. 1-3 for S at horizon T (T >= 3). The limits use the generating function
    W(z) = (1/S) / (1 - (1/S) sum_{n=1}^{S-1} z^n): W(1) = 1 and W'(1) = S(S-1)/2."""
    if T < 3:
        raise ValueError(f"stacking_summary: T must be >= 3 to hold Eq. 3's terms, got {T}")
    w = stacking_weights(S, T)
    eq3 = eq3_coefficients(S)
    return StackingSummary(
        S=S, weights=w, current=w[0], history=sum(w[1:], Fraction(0)),
        history_limit=1 - Fraction(1, S), eq3=eq3,
        eq3_ok=tuple(c == wn for c, wn in zip(eq3, w[:3], strict=True)),
        remainder=sum(w[3:], Fraction(0)), remainder_limit=1 - sum(w[:3]),
        mean_age=Fraction(S * (S - 1), 2))


def lwmd_linear_weights(beta: float, gamma: float, T: int) -> list[float]:
    """Weights of F_{t-n} in C_t for LWMD with f(F, C) = gamma * C: C_t = beta F_t + gamma C_{t-1}
    unrolls to beta * gamma^n (Eq. 7, linear special case); n = 0..T-1."""
    return [beta * gamma**n for n in range(T)]


# ---------------------------------------------------------------------------------------------
# Fusion modules: memory, Eq. 1, the MapTracker baseline, LWMD (Eq. 7)
# ---------------------------------------------------------------------------------------------


@dataclass
class History:
    """The memory of every fusion module: K previous fused BEVs, each in its own ego frame.
    K = S-1 for stacking and concat, K = 1 for LWMD (one BEV whatever the sequence length)."""
    bevs: Tensor          # (B, K, C, H, W), slot 0 = C_{t-1}; zero where there is no history
    ego2global: Tensor    # (B, K, 4, 4) float64, the pose each slot was computed at
    present: Tensor       # (B, K) bool, False for slots before the first frame or after a reset


class _HistoryFusion(nn.Module):
    """Shared memory handling: warp the K slots into the current frame, push the new fused BEV."""

    def __init__(self, slots: int, roi):
        super().__init__()
        if slots < 1:
            raise ValueError(f"fusion: the number of history slots must be >= 1, got {slots}")
        self.slots = slots
        self.roi = tuple(float(r) for r in roi)

    def _warped_history(self, bev: Tensor, ego2global: Tensor,
                        memory: History | None) -> tuple[Tensor, Tensor, History]:
        """-> warped (B, K, C, H, W), valid (B, K, 1, H, W) (in view and present), and the
        memory (no history if None)."""
        if bev.dim() != 4:
            raise ValueError(f"fusion: bev must be (B, C, H, W), got {tuple(bev.shape)}")
        B, C, H, W = bev.shape
        _check_pose("fusion: ego2global", ego2global, B)
        K = self.slots
        if memory is None:   # first frame: zero history, posed at the current frame
            memory = History(bev.new_zeros(B, K, C, H, W),
                             ego2global.double()[:, None].expand(B, K, 4, 4).clone(),
                             torch.zeros(B, K, dtype=torch.bool, device=bev.device))
        elif memory.bevs.shape != (B, K, C, H, W):
            raise ValueError(f"fusion: memory.bevs has shape {tuple(memory.bevs.shape)}, expected "
                             f"{(B, K, C, H, W)} (batch or BEV size changed without a reset?)")
        curr = ego2global.double()[:, None].expand(B, K, 4, 4).reshape(B * K, 4, 4)
        warped, valid = align_bev(memory.bevs.reshape(B * K, C, H, W),
                                  memory.ego2global.reshape(B * K, 4, 4), curr, self.roi)
        valid = valid.view(B, K, 1, H, W) & memory.present.view(B, K, 1, 1, 1).to(valid.device)
        return warped.view(B, K, C, H, W), valid, memory

    def _push(self, memory: History, fused: Tensor, ego2global: Tensor) -> History:
        bevs = torch.cat([fused[:, None], memory.bevs[:, :-1]], 1)
        poses = torch.cat([ego2global.double()[:, None], memory.ego2global[:, :-1]], 1)
        present = torch.cat([torch.ones_like(memory.present[:, :1]), memory.present[:, :-1]], 1)
        return History(bevs, poses, present)

    def reset(self, memory: History | None, keep: Tensor) -> History | None:
        """keep (B,) bool: samples with keep=False lose their history (zeros, marked absent)."""
        if memory is None:
            return None
        if keep.shape != memory.bevs.shape[:1]:
            raise ValueError(f"reset: keep must be ({memory.bevs.shape[0]},) bool, "
                             f"got {tuple(keep.shape)}")
        k = keep.to(device=memory.bevs.device, dtype=torch.bool)
        bevs = torch.where(k.view(-1, 1, 1, 1, 1), memory.bevs, torch.zeros_like(memory.bevs))
        return History(bevs, memory.ego2global, memory.present & k[:, None])


class NoFusion(nn.Module):
    """The "none" ablation: fused = bev, no memory."""

    def forward(self, bev: Tensor, ego2global: Tensor, memory=None) -> tuple[Tensor, None]:
        return bev, None

    def reset(self, memory, keep: Tensor):
        return None


class StackFusion(_HistoryFusion):
    """Eq. 1 exactly as written, over warped history; keeps the S-1 previous fused BEVs:

        C_t = F_t / S + (1/S) sum_{n=1}^{S-1} warp(C_{t-n})        (Eq. 1)
    """

    def __init__(self, S: int, roi=DEFAULT_ROI):
        if S < 2:
            raise ValueError(f"StackFusion: S must be >= 2 (paper: S >= 2), got {S}")
        super().__init__(S - 1, roi)
        self.S = S

    def forward(self, bev: Tensor, ego2global: Tensor,
                memory: History | None) -> tuple[Tensor, History]:
        """bev (B, C, H, W), ego2global (B, 4, 4) -> fused (B, C, H, W), memory."""
        warped, _, memory = self._warped_history(bev, ego2global, memory)
        fused = (bev + warped.sum(1)) / self.S                     # Eq. 1
        return fused, self._push(memory, fused, ego2global)


class _ResBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN + identity, ReLU (MapTracker's MyResBlock, no downsample)."""

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.body(x))


class ConcatConvFusion(_HistoryFusion):
    """MapTracker's TemporalNet, the practical stacking baseline (reference/anchors.md):

        C_t = F_t + ResBlock(ReLU(BN(conv3x3([F_t, warp(C_{t-1}), ..., warp(C_{t-S+1})]))))

    S BEVs concatenated (S*C channels), missing history zero-padded; keeps S-1 fused BEVs.
    """

    def __init__(self, channels: int, S: int, roi=DEFAULT_ROI):
        if S < 2:
            raise ValueError(f"ConcatConvFusion: S must be >= 2, got {S}")
        super().__init__(S - 1, roi)
        self.S = S
        self.reduce = nn.Sequential(nn.Conv2d(S * channels, channels, 3, padding=1, bias=False),
                                    nn.BatchNorm2d(channels), nn.ReLU(inplace=True))
        self.res = _ResBlock(channels)

    def forward(self, bev: Tensor, ego2global: Tensor,
                memory: History | None) -> tuple[Tensor, History]:
        """bev (B, C, H, W), ego2global (B, 4, 4) -> fused (B, C, H, W), memory."""
        warped, _, memory = self._warped_history(bev, ego2global, memory)
        x = torch.cat([bev, warped.flatten(1, 2)], 1)                # (B, S*C, H, W)
        fused = bev + self.res(self.reduce(x))
        return fused, self._push(memory, fused, ego2global)


class LWMD(_HistoryFusion):
    """Learnable Weighted Moving Descent (Eq. 7); keeps ONE previous fused BEV:

        C_t = beta * F_t + f(F_t, C_{t-1}),                               (Eq. 7)
        f(F_t, C_{t-1}) = gamma * C_{t-1} + g([F_t, C_{t-1}, valid])      (this project's f)

    C_{t-1} warped into the current frame; g = conv3x3(2C+1 -> hidden), ReLU, conv3x3(hidden -> C),
    its output conv zero at init; hidden = 0 drops g (the linear special case, weights
    beta * gamma^n). per_channel makes beta and gamma (C,) vectors instead of scalars.
    """

    def __init__(self, channels: int, roi=DEFAULT_ROI, hidden: int | None = None,
                 per_channel: bool = False, beta_init: float = 1.0, gamma_init: float = 0.2):
        super().__init__(1, roi)
        if channels < 1:
            raise ValueError(f"LWMD: channels must be >= 1, got {channels}")
        hidden = max(channels // 2, 1) if hidden is None else hidden
        if hidden < 0:
            raise ValueError(f"LWMD: hidden must be >= 0 (0 = linear f), got {hidden}")
        shape = (channels, 1, 1) if per_channel else ()
        self.beta = nn.Parameter(torch.full(shape, float(beta_init)))
        self.gamma = nn.Parameter(torch.full(shape, float(gamma_init)))
        self.g = None
        if hidden > 0:
            self.g = nn.Sequential(nn.Conv2d(2 * channels + 1, hidden, 3, padding=1),
                                   nn.ReLU(inplace=True),
                                   nn.Conv2d(hidden, channels, 3, padding=1))
            nn.init.zeros_(self.g[2].weight)    # start as the exact moving average
            nn.init.zeros_(self.g[2].bias)

    def forward(self, bev: Tensor, ego2global: Tensor,
                memory: History | None) -> tuple[Tensor, History]:
        """bev (B, C, H, W), ego2global (B, 4, 4) -> fused (B, C, H, W), memory."""
        warped, valid, memory = self._warped_history(bev, ego2global, memory)
        prev, valid = warped[:, 0], valid[:, 0].to(bev.dtype)        # (B, C, H, W), (B, 1, H, W)
        f = self.gamma * prev
        if self.g is not None:
            f = f + self.g(torch.cat([bev, prev, valid], 1))
        fused = self.beta * bev + f                                  # Eq. 7
        return fused, self._push(memory, fused, ego2global)


FUSION_KINDS = ("none", "stack", "concat", "lwmd")


def make_fusion(kind: str, channels: int, S: int = 5, roi=DEFAULT_ROI) -> nn.Module:
    """The fusion module for ModelConfig.fusion; S = stacked frames (stack, concat), current
    frame included (MapTracker: 4 history + current = 5). LWMD ignores S."""
    if kind == "none":
        return NoFusion()
    if kind == "stack":
        return StackFusion(S, roi)
    if kind == "concat":
        return ConcatConvFusion(channels, S, roi)
    if kind == "lwmd":
        return LWMD(channels, roi)
    raise ValueError(f"make_fusion: kind must be one of {FUSION_KINDS}, got {kind!r}")


# ---------------------------------------------------------------------------------------------
# Influence analysis: the effective weight of each past frame in the current output
# ---------------------------------------------------------------------------------------------


def influence(fusion: nn.Module, bevs: Tensor, ego2global: Tensor | None = None,
              probes: int | None = 16, seed: int = 0) -> dict[str, Tensor]:
    """Effective weight of each past frame in the last output of `fusion`, from its Jacobians.

    bevs (T, B, C, H, W): the inputs F_1..F_T; ego2global (T, B, 4, 4) float64, identity (a
    static ego) when None. With J_n = dC_T / dF_{T-n} (per sample D x D, D = C*H*W), returns
    tensors (T,) float64 indexed by the age n = 0..T-1 (n = 0 is the current frame):
      "rms":   ||J_n||_F / sqrt(D), the RMS gain of frame T-n, unsigned;
      "trace": tr(J_n) / D, the mean coefficient of a cell-channel on itself, signed (only
               meaningful with a static ego: motion moves the map, so J_n is a shift).
    Both are exactly w_n for a module whose output is sum_n w_n F_{t-n} (Eq. 1, LWMD with linear
    f), which is what lets a trained LWMD stand beside Eq. 2. probes=None: exact, with one
    backward pass per unit vector (B*D passes, small grids only); otherwise Hutchinson
    estimates from `probes` Rademacher vectors, already exact when J_n = w_n * identity.
    The module runs in eval mode (BatchNorm on running statistics); its mode is restored.
    """
    if bevs.dim() != 5:
        raise ValueError(f"influence: bevs must be (T, B, C, H, W), got {tuple(bevs.shape)}")
    T, B = bevs.shape[:2]
    if ego2global is None:
        ego2global = torch.eye(4, dtype=torch.float64, device=bevs.device).expand(T, B, 4, 4)
    if ego2global.shape != (T, B, 4, 4):
        raise ValueError(f"influence: ego2global must be ({T}, {B}, 4, 4), got "
                         f"{tuple(ego2global.shape)}")
    if probes is not None and probes < 1:
        raise ValueError(f"influence: probes must be >= 1 or None (exact), got {probes}")
    inputs = bevs.detach().clone().requires_grad_(True)
    training = fusion.training
    fusion.eval()
    try:
        with torch.enable_grad():
            memory = None
            for t in range(T):
                out, memory = fusion(inputs[t], ego2global[t], memory)
            n_out = out.numel()                                       # B * D
            gen = torch.Generator().manual_seed(seed)
            count = n_out if probes is None else probes
            sq = torch.zeros(T, dtype=torch.float64)
            tr = torch.zeros(T, dtype=torch.float64)
            for p in range(count):
                if probes is None:                                    # unit vector e_p
                    v = torch.zeros(n_out, dtype=out.dtype)
                    v[p] = 1
                else:                                                 # Rademacher +-1
                    v = torch.randint(0, 2, (n_out,), generator=gen).to(out.dtype) * 2 - 1
                v = v.view_as(out).to(out.device)
                (g,) = torch.autograd.grad(out, inputs, v, retain_graph=p < count - 1)
                sq += g.double().pow(2).flatten(1).sum(1).cpu()       # ||v^T J_n||^2 per frame
                tr += (g * v).double().flatten(1).sum(1).cpu()       # v^T J_n v per frame
    finally:
        fusion.train(training)
    scale = 1.0 if probes is None else 1.0 / probes                    # sum over basis, mean over probes
    rms = (sq * scale / n_out).sqrt()
    return {"rms": rms.flip(0), "trace": (tr * scale / n_out).flip(0)}   # frame index -> age


# ---------------------------------------------------------------------------------------------
# Command line: the table of Eq. 1-3 and the plot beside LWMD
# ---------------------------------------------------------------------------------------------


def format_table(S_values=(2, 3, 4, 5), shown: int = 6) -> str:
    """The `--table` text: exact weights, shares, Eq. 3 checks and remainders for each S."""
    def mark(ok: bool) -> str:
        return "\u2713" if ok else "\u2717"

    rows = ["Eq. 2 solved: weight w_n of F_(t-n) in C_t, exact (shares and mean age: T -> inf;"
            " the paper's W_(t-n) = S w_n)",
            f"{'S':>2} | " + " ".join(f"{'n=' + str(n):>9}" for n in range(shown))
            + f" | {'current':>7} {'history':>7} | {'mean age':>8}"]
    sums = {S: stacking_summary(S, max(shown, 3)) for S in S_values}
    for S, s in sums.items():
        rows.append(f"{S:>2} | " + " ".join(f"{str(w):>9}" for w in s.weights[:shown])
                    + f" | {str(s.current):>7} {str(s.history_limit):>7} | {str(s.mean_age):>8}")
    rows += ["", "Eq. 3 as printed vs the exact weights (\u2713 = equal) and the weight left in "
             "its remainder (T -> inf)",
             f"{'S':>2} | {'F_t':>8} {'F_(t-1)':>9} {'F_(t-2)':>11} | remainder"]
    for S, s in sums.items():
        cells = [f"{str(c)} {mark(ok)}" for c, ok in zip(s.eq3, s.eq3_ok, strict=True)]
        name = "R1" if S == 2 else "R2"
        rows.append(f"{S:>2} | {cells[0]:>8} {cells[1]:>9} {cells[2]:>11} | {name} = "
                    f"{s.remainder_limit} = {float(s.remainder_limit):.3f}")
    rows += ["", "For S >= 3 the history (1 - 1/S) outweighs the current frame, the history "
             "weights grow with age up to n = S-1, and for S >= 4 the remainder outweighs "
             "Eq. 3's three terms."]
    return "\n".join(rows)


def load_lwmd(path: str) -> list[tuple[str, LWMD, tuple[int, int]]]:
    """Every LWMD in a train.py checkpoint {"model": state_dict, "model_cfg": dict}, found by the
    suffixes "beta"/"gamma" of its parameters -> [(prefix, module, (bev_h, bev_w))]."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)  # own train.py files only
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise ValueError(f"--ckpt {path}: not a train.py checkpoint (a dict with keys 'model' and "
                         f"'model_cfg'), got {type(ckpt).__name__}"
                         + (f" with keys {sorted(ckpt)}" if isinstance(ckpt, dict) else ""))
    sd, cfg = ckpt["model"], ckpt.get("model_cfg") or {}
    prefixes = sorted(k[:-4] for k in sd if (k == "beta" or k.endswith(".beta"))
                      and k[:-4] + "gamma" in sd)
    if not prefixes:
        raise ValueError(f"--ckpt {path}: no LWMD parameters found (looked for '<prefix>beta' "
                         f"beside '<prefix>gamma' among {len(sd)} tensors); model_cfg.fusion is "
                         f"{cfg.get('fusion', '(not recorded)')!r}. Train with fusion='lwmd', or "
                         f"leave out --ckpt to plot the linear special cases.")
    found = []
    for p in prefixes:
        sub = {k[len(p):]: v for k, v in sd.items() if k.startswith(p)}
        sub = {k: v for k, v in sub.items() if k in ("beta", "gamma") or k.startswith("g.")}
        per_channel = sub["beta"].dim() > 0
        if "g.0.weight" in sub:
            hidden, channels = sub["g.0.weight"].shape[0], (sub["g.0.weight"].shape[1] - 1) // 2
        else:
            hidden, channels = 0, (sub["beta"].shape[0] if per_channel else 1)
        module = LWMD(channels, cfg.get("roi", DEFAULT_ROI), hidden=hidden, per_channel=per_channel)
        module.load_state_dict(sub)
        found.append((p, module, (int(cfg.get("bev_h", 50)), int(cfg.get("bev_w", 100)))))
    return found


def plot(out_path: str, ckpt: str | None = None, frames: int = 16, probes: int = 4) -> None:
    """Eq. 2's weights for S = 2..5 beside LWMD's effective weights (learned, or linear cases)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = list(range(frames))
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8))
    colours = {2: "tab:purple", 3: "tab:orange", 4: "tab:cyan", 5: "tab:brown"}
    for S, c in colours.items():
        ax0.plot(n, [float(w) for w in stacking_weights(S, frames)], "o-", color=c, ms=4,
                 label=f"S={S}: current 1/{S}, mean age {S * (S - 1) // 2}")
    ax0.set(title="Stacking, Eq. 1-2: weight of F(t-n) in C(t)", xlabel="age n (frames)",
            ylabel="weight", ylim=(0, 0.55))
    ax0.legend(fontsize=8)
    ax0.text(0.98, 0.55, "history weights grow with age\nup to n = S-1 (S >= 3)",
             transform=ax0.transAxes, ha="right", fontsize=8)
    for S, c in colours.items():   # Eq. 2 faintly behind, for comparison
        ax1.plot(n, [float(w) for w in stacking_weights(S, frames)], "-", color=c, alpha=0.25)
    if ckpt is None:
        ax1.plot(n, lwmd_linear_weights(0.5, 0.5, frames), "o", color=colours[2], ms=7, mfc="none",
                 label="beta=gamma=1/2: S=2 stacking exactly")
        for S in (3, 4, 5):
            ax1.plot(n, lwmd_linear_weights(1 / S, 1 - 1 / S, frames), "--", color=colours[S],
                     label=f"beta=1/{S}, gamma={S - 1}/{S}: same current share and total as S={S},"
                           f" mean age {S - 1}")
        ax1.set(title="LWMD, Eq. 7 with linear f = gamma C: weights beta gamma^n\n"
                      "(faint: Eq. 2 from the left panel)", ylim=(0, 0.55))
    else:
        for prefix, module, (H, W) in load_lwmd(ckpt):
            with torch.no_grad():
                beta, gamma = module.beta.double().flatten(), module.gamma.double().flatten()
            lin = beta[:, None] * gamma[:, None] ** torch.arange(frames, dtype=torch.float64)
            name = prefix.rstrip(".") or "lwmd"
            ax1.plot(n, lin.mean(0), "k--", label=f"{name}: beta gamma^n (beta={beta.mean():.3f}, "
                                                 f"gamma={gamma.mean():.3f}, channel mean)")
            if lin.shape[0] > 1:
                ax1.fill_between(n, lin.min(0).values, lin.max(0).values, color="k", alpha=0.15)
            if module.g is not None:   # the full f: measured on a static ego and N(0, 1) BEVs
                # on at most 25 x 50 cells (conv Jacobians are local: same per-cell weights, faster)
                C = module.g[0].in_channels // 2
                bevs = torch.randn(frames, 1, C, min(H, 25), min(W, 50),
                                   generator=torch.Generator().manual_seed(0))
                inf = influence(module, bevs, probes=probes)
                ax1.plot(n, inf["rms"], "ko-", ms=4, label=f"{name}: RMS Jacobian gain (N(0,1) input)")
                ax1.plot(n, inf["trace"], "x:", color="dimgray", ms=5, label=f"{name}: trace / D (signed)")
        ax1.set(title=f"LWMD from {ckpt}: effective weights\n(faint: Eq. 2 from the left panel)")
    ax1.set(xlabel="age n (frames)", ylabel="effective weight")
    ax1.legend(fontsize=7)
    ax1.text(0.98, 0.45, "LWMD's weights are not normalised:\nlinear f sums to beta/(1-gamma),"
             "\nand fall with age whenever 0 < gamma < 1", transform=ax1.transAxes, ha="right",
             fontsize=8)
    for ax in (ax0, ax1):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    print(f"wrote {out_path}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(
        description="The stacking analysis of Eq. 1-3 and LWMD (Eq. 7) of MapExpert. --table prints"
                    " the exact weights; --plot draws them beside LWMD's effective weights.")
    p.add_argument("--table", action="store_true",
                   help="print, for S = 2..5, the first six weights of Eq. 2 as exact fractions, the"
                        " current and history shares, and Eq. 3's coefficients checked")
    p.add_argument("--plot", metavar="OUT.png", help="write the weights plot to this PNG")
    p.add_argument("--ckpt", metavar="PATH", help="train.py checkpoint whose LWMD to plot (default: "
                   "the linear special cases f = gamma C)")
    p.add_argument("--frames", type=int, default=16, help="ages n = 0..frames-1 to plot (default 16)")
    p.add_argument("--probes", type=int, default=4,
                   help="Rademacher probes for a checkpoint's Jacobian estimates (default 4)")
    args = p.parse_args(argv)
    if not (args.table or args.plot):
        p.error("nothing to do: give --table and/or --plot OUT.png")
    if args.ckpt and not args.plot:
        p.error("--ckpt needs --plot OUT.png")
    if args.frames < 3:
        p.error(f"--frames must be >= 3, got {args.frames}")
    if args.table:
        print(format_table())
    if args.plot:
        try:
            plot(args.plot, args.ckpt, args.frames, args.probes)
        except (ValueError, FileNotFoundError) as e:
            p.error(str(e))


if __name__ == "__main__":
    main()
