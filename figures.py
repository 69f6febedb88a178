"""Figures of predictions: what a model sees and predicts in one frame, beside the ground truth.

The camera images with the predicted polylines projected onto the ground (z = 0), and the BEV
prediction beside the BEV ground truth, in the classes' colours (data.CLASS_COLORS). eval.py
draws a few evenly spread frames of every evaluation (`evaluate(..., figures_dir=...)`).
"""
from __future__ import annotations

import os

import numpy as np

from data import CLASS_COLORS, CLASSES, ego2img, resample_polylines


def plot_frame_predictions(frame, preds: list[dict], gts: list, roi, out_dir, draw_thr: float = 0.4) -> str:
    """One figure per frame: the camera images with the predictions of score >= draw_thr
    projected onto the ground (z = 0), and the BEV prediction beside the BEV ground truth.
    Class colours: data.CLASS_COLORS. Returns the PNG's path."""
    import matplotlib
    matplotlib.use("Agg")                                   # files only, no display
    import matplotlib.pyplot as plt

    shown = [p for p in preds if p["score"] >= draw_thr]
    n = frame.images.shape[0]
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig = plt.figure(figsize=(3.2 * cols + 9, 2.2 * rows + 0.8))
    grid = fig.add_gridspec(rows, cols + 4)
    proj = ego2img(frame.intrinsics, frame.cam2ego).numpy()                  # (N, 4, 4)
    h, w = frame.images.shape[2:]
    dense = [resample_polylines(np.asarray(p["points"])[None], 100)[0] for p in shown]
    for c in range(n):
        ax = fig.add_subplot(grid[c // cols, c % cols])
        ax.imshow(frame.images[c].permute(1, 2, 0).numpy(), extent=(0, w, h, 0), interpolation="nearest")
        for p, pts in zip(shown, dense, strict=True):
            hom = np.c_[pts, np.zeros(len(pts)), np.ones(len(pts))] @ proj[c].T    # (100, 4)
            with np.errstate(divide="ignore", invalid="ignore"):               # behind: not drawn
                uv = np.where(hom[:, 2:3] > 0.1, hom[:, :2] / hom[:, 2:3], np.nan)
            ax.plot(uv[:, 0], uv[:, 1], color=CLASS_COLORS[p["cls"]], lw=1.2)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(f"camera {c}", fontsize=7)
        ax.axis("off")
    panels = [("prediction (score >= %.2f)" % draw_thr,
               [(p["cls"], p["points"]) for p in shown]),
              ("ground truth", [(e.cls, np.asarray(e.points)) for e in gts])]
    for k, (title, lines) in enumerate(panels):
        ax = fig.add_subplot(grid[:, cols + 2 * k:cols + 2 * k + 2])
        for cls, pts in lines:
            ax.plot(pts[:, 0], pts[:, 1], "-", color=CLASS_COLORS[cls], lw=1.5, marker=".", ms=3)
        ax.plot([0], [0], "k>", ms=7)                                          # the ego, facing +x
        ax.set_xlim(-roi[0] / 2, roi[0] / 2)
        ax.set_ylim(-roi[1] / 2, roi[1] / 2)
        ax.set_aspect("equal")
        ax.set_title(f"{title}\n{frame.scene} frame {frame.frame} (x forward, y left)", fontsize=8)
        ax.tick_params(labelsize=6)
    handles = [matplotlib.lines.Line2D([], [], color=c, label=name)
               for name, c in zip(CLASSES, CLASS_COLORS, strict=True)]
    fig.legend(handles=handles, fontsize=7, loc="lower right", ncol=3)
    fig.tight_layout()
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(str(out_dir), f"frame_{frame.scene}_{frame.frame:03d}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
