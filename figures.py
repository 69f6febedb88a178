"""Figures of frames: what the cameras see with map elements projected into them, beside the BEV.

Two figures share one layout (the camera images on the left, BEV panels on the right, classes in
data.CLASS_COLORS): `plot_frame_truth` (a frame's ground truth, `python -m tools.toy_data --preview`) and
`plot_frame_predictions` (a model's predictions beside the ground truth; eval.py draws a few
evenly spread frames of every evaluation). Map elements are drawn on the ground (z = 0).
`plot_routing` draws the paper's Fig. 4 from experts.routing_stats; `plot_curves` the training
loss and its Eq. 11 terms from train.py's log; `plot_scene_map` the paper's Fig. 7 (evaluation/scene_maps.py);
`animate_scene` a scene's BEV predictions with their track ids beside the truth, frame after frame
(tools/animate.py); `plot_study` the bar chart of tools/study.py.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import matplotlib
import numpy as np

from data import CLASS_COLORS, CLASSES, NUM_POINTS, ego2img, rasterize, resample_polylines


def _figure(frame, bev_cols: int, width: float, height: float):
    """A figure with a grid: the cameras in up to 3 columns, then `bev_cols` columns for BEV panels."""
    matplotlib.use("Agg")                         # files only, no display (set here, not at import)
    import matplotlib.pyplot as plt

    n = frame.images.shape[0]
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig = plt.figure(figsize=(width * cols + 4.5 * bev_cols, height * rows + 0.8))
    return fig, fig.add_gridspec(rows, cols + bev_cols), cols


def _draw_cameras(fig, grid, cols: int, frame, lines: list[tuple[int, np.ndarray]], names=None) -> None:
    """Each camera image with `lines` [(class, (P, 2) ego metres)] projected through ego2img."""
    proj = ego2img(frame.intrinsics, frame.cam2ego).numpy()                  # (N, 4, 4)
    h, w = frame.images.shape[2:]
    dense = [(cls, resample_polylines(np.asarray(pts, dtype=np.float64)[None], 100)[0]) for cls, pts in lines]
    for c in range(frame.images.shape[0]):
        ax = fig.add_subplot(grid[c // cols, c % cols])
        ax.imshow(frame.images[c].permute(1, 2, 0).numpy(), extent=(0, w, h, 0), interpolation="nearest")
        for cls, pts in dense:
            hom = np.c_[pts, np.zeros(len(pts)), np.ones(len(pts))] @ proj[c].T    # (100, 4)
            with np.errstate(divide="ignore", invalid="ignore"):               # behind: not drawn
                uv = np.where(hom[:, 2:3] > 0.1, hom[:, :2] / hom[:, 2:3], np.nan)
            ax.plot(uv[:, 0], uv[:, 1], color=CLASS_COLORS[cls], lw=1.2)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(names[c] if names else f"camera {c}", fontsize=7)
        ax.axis("off")


def _bev_axes(ax, frame, title: str, roi) -> None:
    ax.plot([0], [0], "k>", ms=7)                                              # the ego, facing +x
    ax.set_xlim(-roi[0] / 2, roi[0] / 2)
    ax.set_ylim(-roi[1] / 2, roi[1] / 2)
    ax.set_aspect("equal")
    ax.set_title(f"{title}\n{frame.scene} frame {frame.frame} (x forward, y left)", fontsize=8)
    ax.tick_params(labelsize=6)


def _save(fig, path: str) -> str:
    handles = [matplotlib.lines.Line2D([], [], color=c, label=name)
               for name, c in zip(CLASSES, CLASS_COLORS, strict=True)]
    fig.legend(handles=handles, fontsize=7, loc="lower right", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    matplotlib.pyplot.close(fig)
    return path


def plot_frame_truth(frame, roi, seg_shape, path: str, names=None) -> str:
    """The camera images with the ground truth projected, and the BEV ground truth: polylines,
    their 20 arc-length samples, instance ids, over the segmentation raster (data.rasterize) and
    the LiDAR sweep where the frame has one (coloured by intensity)."""
    fig, grid, cols = _figure(frame, 2, 4.0, 2.6)
    _draw_cameras(fig, grid, cols, frame, [(e.cls, e.points) for e in frame.elements], names)
    ax = fig.add_subplot(grid[:, cols:])
    seg = rasterize(frame.elements, roi, seg_shape)
    rgb = np.ones((*seg_shape, 3))
    for k, colour in enumerate(CLASS_COLORS):
        rgb[seg[k] > 0] = 0.6 + 0.4 * np.array(matplotlib.colors.to_rgb(colour))
    ax.imshow(rgb, extent=(-roi[0] / 2, roi[0] / 2, -roi[1] / 2, roi[1] / 2))
    if frame.lidar is not None:                                                # (P, 4) x, y, z, intensity
        pts = frame.lidar.numpy()
        ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 3], s=0.5, cmap="viridis", vmin=0, vmax=1, linewidths=0)
    for el in frame.elements:
        fixed = resample_polylines(np.asarray(el.points, dtype=np.float64)[None], NUM_POINTS)[0]
        ax.plot(el.points[:, 0], el.points[:, 1], color=CLASS_COLORS[el.cls], lw=1.5)
        ax.plot(fixed[:, 0], fixed[:, 1], ".", color=CLASS_COLORS[el.cls], ms=3)
        ax.text(*fixed[NUM_POINTS // 2], str(el.instance_id), fontsize=6)
    _bev_axes(ax, frame, "BEV ground truth", roi)
    return _save(fig, path)


def plot_frame_predictions(frame, preds: list[dict], gts: list, roi, out_dir, draw_thr: float = 0.4) -> str:
    """One figure per frame: the camera images with the predictions of score >= draw_thr
    projected, and the BEV prediction beside the BEV ground truth. Returns the PNG's path."""
    shown = [(p["cls"], np.asarray(p["points"])) for p in preds if p["score"] >= draw_thr]
    fig, grid, cols = _figure(frame, 4, 3.2, 2.2)
    _draw_cameras(fig, grid, cols, frame, shown)
    panels = [(f"prediction (score >= {draw_thr:.2f})", shown),
              ("ground truth", [(e.cls, np.asarray(e.points)) for e in gts])]
    for k, (title, lines) in enumerate(panels):
        ax = fig.add_subplot(grid[:, cols + 2 * k:cols + 2 * k + 2])
        for cls, pts in lines:
            ax.plot(pts[:, 0], pts[:, 1], "-", color=CLASS_COLORS[cls], lw=1.5, marker=".", ms=3)
        _bev_axes(ax, frame, title, roi)
    os.makedirs(out_dir, exist_ok=True)
    return _save(fig, os.path.join(str(out_dir), f"frame_{frame.scene}_{frame.frame:03d}.png"))


def plot_routing(stats: dict, classes, path) -> str:
    """The paper's Fig. 4: per decoder layer (rows), the share of queries whose first choice,
    second choice, or either choice (columns) is each expert, overall (black) and per predicted
    class (class colours). stats: experts.routing_stats / merge_routing_stats."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    L, N = stats["first"].shape
    fig, axes = plt.subplots(L, 3, figsize=(11, 1.9 * L + 0.6), squeeze=False, sharey="col")
    x = np.arange(N)
    width = 0.8 / (1 + len(classes))
    for layer in range(L):
        for col, name in enumerate(("first", "second", "either")):
            ax = axes[layer, col]
            ax.bar(x - 0.4 + width / 2, stats[name][layer].numpy(), width, color="k", label="all")
            if "class_" + name in stats:
                for c, cls in enumerate(classes):
                    ax.bar(x - 0.4 + width * (c + 1.5), stats["class_" + name][layer, c].numpy(), width,
                           color=CLASS_COLORS[c], label=cls)
            ax.set_xticks(x)
            ax.tick_params(labelsize=6)
            ax.set_title(f"layer {layer}: {name} choice", fontsize=8)
    axes[0, 0].legend(fontsize=6)
    fig.supxlabel("expert", fontsize=8)
    fig.supylabel("share of queries", fontsize=8)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.6 / fig.get_figheight(), top=0.95, hspace=0.45,
                        wspace=0.12)                # fixed margins: tight_layout costs as much as drawing
    fig.savefig(path, dpi=110)
    matplotlib.pyplot.close(fig)
    return str(path)


def plot_curves(log: Path, png: Path, parts) -> None:
    """The loss and its Eq. 11 terms (`parts`, losses.PARTS) against the step, from train.py's JSONL
    log (resumed runs included), a dotted line where a training stage ends; a term that is zero all
    along (a lever that is off) is left out; nothing is drawn for an empty log."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = log_records(log, "loss")                     # not the learning curve's records
    if not recs:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [r["step"] for r in recs]
    for key in ("loss", *parts):
        if any(r.get(key, 0.0) for r in recs):
            ax.plot(steps, [r.get(key) or math.nan for r in recs], label=key,     # gaps where a term is
                    lw=1 + (key == "loss"))                             # off (stage 1's vector terms)
    for a, b in zip(recs, recs[1:], strict=False):
        if a.get("stage") != b.get("stage"):
            ax.axvline(a["step"], color="k", ls=":", lw=0.8)
    ax.set(xlabel="step", ylabel="loss (weighted Eq. 11 terms)", yscale="log", title="MapExpert training")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.subplots_adjust(left=0.11, right=0.98, bottom=0.12, top=0.92)   # fixed: every run draws it
    fig.savefig(png, dpi=120)
    plt.close(fig)


def log_records(log: Path, key: str) -> list[dict]:
    """The records of a train.jsonl log that have `key` ("loss": training, "curve": evaluations)."""
    recs = [json.loads(line) for line in Path(log).read_text().splitlines() if line.strip()]
    return [r for r in recs if key in r]


def plot_learning_curves(logs: dict, png: Path) -> None:
    """mAP (solid), cmAP (dashed) and the segmentation's mIoU (dotted) against minutes of training,
    from the "curve" records of one or more train.jsonl logs (`logs`: label -> path, label "" for a
    single run's own figure); a thin vertical line where a training stage begins (its number above)."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    frames = set()
    for k, (label, log) in enumerate(logs.items()):
        recs = log_records(log, "curve")
        for metric, style in (("mAP", "o-"), ("cmAP", "x--"), ("seg_mIoU", ".:")):
            kept = [r for r in recs if r["curve"].get(metric) is not None]   # no mAP before a vector path
            ax.plot([r["train_s"] / 60 for r in kept], [r["curve"][metric] for r in kept], style,
                    color=f"C{k}", label=f"{label} {metric.replace('_', ' ')}".strip())
        for r in log_records(log, "stage_start")[1:]:
            ax.axvline(r["train_s"] / 60, color=f"C{k}", lw=0.6)
            ax.text(r["train_s"] / 60, 0, f" {r['stage_start']['stage']}", color=f"C{k}", fontsize=7)
        frames |= {r["curve"]["frames"] for r in recs}
    ax.set(xlabel="minutes of training", ylabel="AP, IoU", ylim=(0, None),
           title=f"learning curve ({', '.join(map(str, sorted(frames)))} val frames)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_scene_map(scene_map, path) -> str:
    """The paper's Fig. 7 for one scene (scene_maps.SceneMap, scene frame): the accumulated per-frame
    predictions, the predictions merged by track id, and the ground-truth map, with the ego's path."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(f"accumulated per-frame predictions ({len(scene_map.accumulated)})", scene_map.accumulated),
              (f"merged by track id ({len(scene_map.merged)})", scene_map.merged),
              (f"ground truth by instance id ({len(scene_map.truth)})",
               [{"cls": e.cls, "points": e.points} for e in scene_map.truth])]
    every = np.concatenate([scene_map.trajectory] + [np.asarray(p["points"]) for _, ps in panels for p in ps])
    lo, hi = every.min(0) - 5, every.max(0) + 5
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.5), sharex=True, sharey=True)
    for ax, (title, lines) in zip(axes, panels, strict=True):
        ax.plot(*scene_map.trajectory.T, "k--", lw=0.8)
        ax.plot(*scene_map.trajectory[0], "k>", ms=6)                          # where the ego starts
        for p in lines:
            pts = np.asarray(p["points"])
            ax.plot(pts[:, 0], pts[:, 1], "-", color=CLASS_COLORS[p["cls"]], lw=1.0, alpha=0.8)
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal")
        ax.set_title(f"{title}\nscene {scene_map.scene} (m, global axes)", fontsize=8)
        ax.tick_params(labelsize=6)
    return _save(fig, str(path))


def plot_study(labels: list[str], ours: list[float], spread: list[float], paper: list, title: str,
               path) -> str:
    """tools/study.py's bar chart: mAP (%) per row on the toy world (error bars: the spread over the
    seeds) beside the paper's mAP per row where it gives one (None: no bar)."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("toy world (this study)", ours, spread), ("paper (nuScenes)", paper, None)]
    shown = [k for k, (_, values, _) in enumerate(panels) if any(v is not None for v in values)]
    fig, axes = plt.subplots(1, len(shown), figsize=(5 + 0.45 * len(labels) * len(shown), 4.5), squeeze=False)
    y = np.arange(len(labels))
    for ax, k in zip(axes[0], shown, strict=True):
        name, values, err = panels[k]
        ax.barh(y, [np.nan if v is None else v for v in values], xerr=err,
                color="tab:blue" if k == 0 else "0.6")
        ax.set_yticks(y, labels if ax is axes[0, 0] else [""] * len(labels), fontsize=7)
        ax.invert_yaxis()
        ax.set(xlabel="mAP (%)", title=name)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def animate_scene(frames: list[tuple], roi, path, draw_thr: float = 0.4, fps: float = 2.0) -> str:
    """An animated GIF of a scene in the BEV, one frame of the GIF per frame of the scene: the
    predictions of score >= draw_thr, each labelled with its track id (a kept id keeps the colour of
    its label), beside the ground truth, each element labelled with its instance id. frames: per
    scene frame (scene, frame index, prediction dicts, ground-truth MapElements). Pillow writes it."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, axes = plt.subplots(1, 2, figsize=(9, 2.9))

    def draw(k: int):
        scene, index, preds, gts = frames[k]
        shown = [(p["cls"], np.asarray(p["points"]), p["track_id"]) for p in preds if p["score"] >= draw_thr]
        truth = [(e.cls, np.asarray(e.points), e.instance_id) for e in gts]
        panels = [(f"prediction (score >= {draw_thr:.2f}, track ids)", shown),
                  ("ground truth (instance ids)", truth)]
        for ax, (title, lines) in zip(axes, panels, strict=True):
            ax.cla()
            for cls, pts, ident in lines:
                ax.plot(pts[:, 0], pts[:, 1], "-", color=CLASS_COLORS[cls], lw=1.5)
                if ident >= 0:
                    mid = pts[len(pts) // 2]
                    ax.text(mid[0], mid[1], str(ident), fontsize=6, color=f"C{ident % 10}",
                            ha="center", va="center", bbox=dict(boxstyle="round,pad=0.1", fc="white", lw=0))
            ax.plot([0], [0], "k>", ms=6)                                      # the ego, facing +x
            ax.set(xlim=(-roi[0] / 2, roi[0] / 2), ylim=(-roi[1] / 2, roi[1] / 2), aspect="equal")
            ax.set_title(f"{title}\n{scene} frame {index} (x forward, y left)", fontsize=7)
            ax.tick_params(labelsize=6)
        return list(axes)

    fig.tight_layout()
    FuncAnimation(fig, draw, frames=len(frames)).save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return str(path)
