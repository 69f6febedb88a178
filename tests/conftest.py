"""Shared test helpers: the repository on the import path, the tiny configurations, the oracles
and fixtures that more than one test file uses. Test files import from here (`from conftest
import ...`), never from each other.

- the toy model's geometry and an exact distance to a polyline (test_data, test_toy_world, test_toy_lidar);
- the toy model on the tiny toy world: a world, a batch of clips, a small model, hand-made ego
  poses (the model's test files: test_bev_encoder, test_decoder, test_denoising, test_slice_head,
  test_mapexpert);
- tiny training runs through train.py's command line, and the checks of what they write
  (test_train, test_learning_curve, test_lidar, test_mapexpert, test_scene_maps, test_study);
- straight hand-made polylines as predictions and ground truths (test_eval, test_consistency).
The pipeline's modules are imported where a helper runs, so collecting a test file that needs
none of them imports nothing of train.py.
"""
import hashlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))          # the flat top-level modules, without an install step

import data  # noqa: E402
from config import model_config, toy_config  # noqa: E402
from datasets import toy_world  # noqa: E402
from mapexpert import MapExpert  # noqa: E402

# --------------------------------------------------------------------------- geometry

ROI, SEG = (60.0, 30.0), (50, 100)  # the toy model's ROI (x, y metres) and raster (Hs, Ws)


def seg_dist(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Exact distance of points (K, 2) to a polyline (P, 2), brute force over segments."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
    return np.linalg.norm(p[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(1)


# --------------------------------------------------------------------------- the experts


def swiglu_ref(x, expert):
    """An expert's w2(silu(x w1) * (x w3)) from its raw weights (w13 holds w1 over w3) (test_experts,
    test_upcycling)."""
    w1, w3 = expert.w13.weight.chunk(2, dim=0)
    return (torch.nn.functional.silu(x @ w1.T) * (x @ w3.T)) @ expert.w2.weight.T


# --------------------------------------------------------------------------- the model on the tiny toy world

TINY_IMAGES = dict(image_size=(32, 56))      # the toy model on the toy world's "tiny" images


@pytest.fixture(scope="module")
def world():
    return toy_world.ToyWorld(toy_config("tiny"), "train", roi=ROI, **TINY_IMAGES)


@pytest.fixture(scope="module")
def clip(world):
    """A batch of 2 clips x 2 frames of the tiny toy world."""
    (s0, _), (s1, _) = world.scenes()[:2]
    return data.collate_clips([[world.frame(s0, 0), world.frame(s0, 1)],
                               [world.frame(s1, 2), world.frame(s1, 3)]], ROI, SEG)


def run_clip(model, batch, state=None):
    """The model over every frame of a Batch -> list of FrameOutput, last State."""
    outs = []
    for t in range(batch.images.shape[1]):
        out, state = model(batch.images[:, t], batch.ego2img[:, t], batch.ego2global[:, t], batch.scenes,
                           state)
        outs.append(out)
    return outs, state


def small_model(**over):
    """The toy preset on tiny images, seeded, in eval mode; `over` overrides ModelConfig fields."""
    torch.manual_seed(0)
    return MapExpert(model_config("toy", **TINY_IMAGES, **over)).eval()


def planar_pose(x: float, y: float, yaw: float) -> torch.Tensor:
    """ego2global (4, 4) float64 of a pose on the ground plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)


# two hand-made ego motions (frame 0 -> frame 1): sample 0 drives 3 m forward, sample 1 turns
# 90 degrees left in place; each from an arbitrary global pose. (2, 2, 4, 4): sample, frame
HAND_POSES = torch.stack([
    torch.stack([planar_pose(5, 6, 0.3), planar_pose(5, 6, 0.3) @ planar_pose(3, 0, 0)]),
    torch.stack([planar_pose(-2, 1, 1.0), planar_pose(-2, 1, 1.0) @ planar_pose(0, 0, math.pi / 2)])])


# --------------------------------------------------------------------------- training runs (tiny toy world)

TINY = ["model.image_size=(32,56)", "model.num_cams=2", "toy.cameras=('CAM_FRONT','CAM_BACK')",
        "model.bev_h=10", "model.bev_w=20", "model.seg_shape=(10,20)", "model.backbone_width=8",
        "model.bev_dim=16", "model.encoder_heads=2", "model.encoder_ffn_dim=32", "model.dec_dim=32",
        "model.dec_heads=2", "model.decoder_layers=2", "model.num_queries=16", "model.max_tracks=4",
        "model.num_experts=4", "model.expert_hidden=32", "model.seg_dim=8", "toy.supersample=1",
        "toy.train_scenes=3", "toy.val_scenes=1", "toy.frames_per_scene=4", "toy.cache_scenes=3",
        "train.batch_size=2", "train.warmup_steps=3", "train.log_every=1", "train.num_workers=0"]


def cli(out, *args, sets=(), **kw):
    """train.main on the tiny toy run into `out`, one thread, no final evaluation; `sets` are
    more --set arguments, `kw` train.main's keywords."""
    import train
    argv = ["--preset", "toy", "--out", str(out), "--no-eval", "--threads", "1"]
    for s in (*TINY, *sets):
        argv += ["--set", s]
    return train.main(argv + list(args), **kw)


def fake_clock(monkeypatch, step_seconds=lambda step: 1.0, frames: int = 3):
    """A clock that only moves when a training step starts: by step_seconds(step) seconds (steps
    counted from 1 by the frames the loss sees), so no test depends on the machine's speed."""
    import train
    now, calls, original = [0.0], [0], train.frame_loss

    def timed(*a, **k):
        if calls[0] % frames == 0:
            now[0] += step_seconds(calls[0] // frames + 1)
        calls[0] += 1
        return original(*a, **k)
    monkeypatch.setattr(train, "frame_loss", timed)
    return lambda: now[0]


def params(ckpt_path) -> dict:
    """The model parameters (no buffers) saved in a checkpoint, by name."""
    from training import checkpoint
    ck = checkpoint.load_checkpoint(ckpt_path)
    names = {n for n, _ in MapExpert(ck["config"].model).named_parameters()}
    return {k: v for k, v in ck["model"].items() if k in names}


def snapshot(folder: Path) -> dict:
    """File name -> sha256 of every file in a folder."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def check_metrics(metrics: dict, ckpt_path: Path) -> None:
    """An evaluation of a checkpoint against oracles: the validation frames and their ground truth
    counted from the source, the means that make the mAP, and the AP table of the saved weights."""
    import eval as ev
    from data import CLASSES, clip_elements
    from datasets import make_dataset
    from training import checkpoint
    model, ck = checkpoint.load_model(ckpt_path)
    cfg = ck["config"]
    source = make_dataset(cfg, "val").source
    frames = [source.frame(name, i) for name, n in source.scenes() for i in range(n)]
    counts = [0] * len(CLASSES)
    for f in frames:
        for el in clip_elements(f.elements, cfg.model.roi):
            counts[el.cls] += 1
    assert metrics["step"] == ck["step"] and metrics["num_frames"] == len(frames) == 4
    assert metrics["num_gts"] == dict(zip(CLASSES, counts, strict=True)) and sum(counts) > 0
    for name in CLASSES:
        row = metrics["AP"][name]
        thr = metrics["thresholds"]
        assert row["mean"] == pytest.approx(sum(row[str(t)] for t in thr) / len(thr), abs=1e-12)
    assert metrics["mAP"] == pytest.approx(sum(metrics["AP"][c]["mean"] for c in CLASSES) / len(CLASSES),
                                           abs=1e-12)
    again = ev.evaluate(model, source, cfg.model, metrics["thresholds"])   # the saved weights
    assert again["AP"] == metrics["AP"] and again["cmAP"] == metrics["cmAP"]


# --------------------------------------------------------------------------- hand-made evaluation cases

DIV = 1                                   # the class of the hand-made cases (divider)


def hline(y, x0=-10.0, x1=10.0):
    """A straight open polyline along x at height y: (2, 2)."""
    return np.array([[x0, y], [x1, y]])


def pred(y, score, track_id=-1, cls=DIV):
    return {"cls": cls, "points": hline(y), "score": score, "track_id": track_id}


def gt(y, iid=0, cls=DIV):
    return data.MapElement(cls, hline(y), False, iid)


# --------------------------------------------------------------------------- the levers' switches

def with_and_without(switch: str, batch, **fields):
    """The toy model built (seed 0) and run in training on frame 0 of `batch` (seed 1 for the
    router jitter) with ModelConfig.<switch> off and on. Checks that the switch changes no shared
    parameter and no prediction (its module is built last and feeds nothing back); returns
    (model, FrameOutput) with it on."""
    import torch

    from config import model_config
    from mapexpert import MapExpert
    runs = []
    for on in (False, True):
        torch.manual_seed(0)
        model = MapExpert(model_config("toy", **fields, **{switch: on})).train()
        torch.manual_seed(1)
        runs.append((model, model(batch.images[:, 0], batch.ego2img[:, 0], batch.ego2global[:, 0],
                                  batch.scenes)[0]))
    (off, out_off), (on, out_on) = runs
    params_off = dict(off.named_parameters())
    shared = {n: p for n, p in on.named_parameters() if n in params_off}
    assert shared.keys() == params_off.keys() and len(shared) < len(list(on.parameters()))
    assert all(torch.equal(p, params_off[n]) for n, p in shared.items())
    for a, b in zip(out_off.layers, out_on.layers, strict=True):
        assert torch.equal(a["logits"], b["logits"]) and torch.equal(a["points"], b["points"])
    return on, out_on, sorted(n for n, _ in on.named_parameters() if n not in params_off)
