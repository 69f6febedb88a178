"""train.py's stages (MapTracker's BEV pretraining, frozen-BEV warm-up, joint fine-tuning): what
each stage runs and trains, the backbone's gradient frames, the lr groups, the --minutes budget
split over the stages, resuming across a stage boundary, and the upcycling lever in the loop."""
import json

import pytest
import torch
from conftest import TINY, cli, fake_clock, params

import config
import eval as ev
import train
from training import checkpoint, schedule
from training.run import build_run, plan_stages
from training.schedule import WarmupCosine
from training.stages import adamw, param_groups, start_stage, upcycle

torch.set_num_threads(1)
STAGED = [*TINY, "train.stages=maptracker"]


def staged_run(tmp_path, sets=(), stage=0):
    """A tiny staged run of 6 steps (plan [2, 1, 3]) set up at the start of stage `stage`."""
    cfg = config.make_config("toy", [*STAGED, "train.total_steps=6", *sets])
    run = build_run(cfg, None, tmp_path / "ckpt.pt", 0, 1, torch.device("cpu"), cfg.train.total_steps)
    run.step = run.first(stage)
    start_stage(run, stage)
    run.engine = train.ClipLoss(run.model, cfg.loss)
    return run


def step(run, tracks=True):
    return train.train_step(run, [next(run.loader)], run.cfg.stages[run.stage], tracks)


def test_the_plans_split_the_budget_by_their_shares_and_stages_take_overrides():
    cfg = config.make_config("toy", [*STAGED, "train.total_steps=100", "stage2.batch_size=4"])
    assert [s.name for s in cfg.stages] == ["bev", "warmup", "joint"] and cfg.stages[1].batch_size == 4
    assert plan_stages(cfg.stages, 100, 0, 2, 1) == [30, 20, 50]
    # the paper presets: MapTracker's epochs at MapTracker's batches (8 GPUs: 8, 48, 16 clips a step)
    paper = config.make_config("nuscenes", dataroot="/data").stages
    assert [s.epochs for s in paper] == [18, 4, 48] and [s.batch_size for s in paper] == [1, 6, 2]
    assert plan_stages(paper, None, 27968, 2, 8) == [62928, 2331, 83904]
    assert config.make_config("toy").stages == (config.Stage(),)                  # joint: one stage
    with pytest.raises(ValueError, match="has 1 stage"):
        config.make_config("toy", ["stage2.share=1"])
    with pytest.raises(ValueError, match="Stage.trains must be one of"):
        config.make_config("toy", ["stage1.trains=heads"])
    with pytest.raises(ValueError, match="stage plans are"):
        config.make_config("toy", ["train.stages=curriculum"])


def test_stage1_never_runs_the_decoder_and_trains_only_the_bev_path(tmp_path):
    run = staged_run(tmp_path)
    calls = []
    run.model.decoder.register_forward_hook(lambda *a: calls.append(1))
    parts, _ = step(run)
    paths = run.model.paths()
    vector = [p for m in paths["vector"] for p in m.parameters()]
    bev = [p for m in paths["bev"] for p in m.parameters()]
    assert calls == [] and all(p.grad is None for p in vector)
    assert all(p.grad is not None for p in bev)          # in the graph (zero-initialised layers: zeros)
    cls, reg = (train.PARTS.index(k) for k in ("cls", "reg"))
    assert parts[cls] == parts[reg] == 0 and parts[train.PARTS.index("seg")] > 0


def test_stage2_leaves_the_bev_path_bit_identical_and_trains_the_vector_path(tmp_path):
    run = staged_run(tmp_path, stage=1)
    paths = run.model.paths()
    bev = {id(t): t.clone() for m in paths["bev"] for t in [*m.parameters(), *m.buffers()]}
    vector = {id(p): p.clone() for m in paths["vector"] for p in m.parameters()}
    for _ in range(3):
        step(run)
    now = {id(t): t for m in paths["bev"] for t in [*m.parameters(), *m.buffers()]}
    assert all(torch.equal(now[k], v) for k, v in bev.items())      # BatchNorm statistics too
    moved = [not torch.equal(p, vector[id(p)]) for m in paths["vector"] for p in m.parameters()]
    assert sum(moved) > 0.8 * len(moved)
    assert run.model.training and not any(m.training for m in paths["bev"])   # frozen: held in eval mode
    run.model.train()                                                         # as the learning curve does
    assert not any(m.training for m in paths["bev"])


def test_lr_groups_have_the_multipliers_at_a_hand_checked_step(tmp_path):
    mults = "stage3.lr_mults=(('backbone.resnet',0.1),('encoder',0.5))"
    run = staged_run(tmp_path, [mults], stage=2)
    by_name = dict(run.model.named_parameters())
    lr = {id(p): g["lr"] for g in run.optimizer.param_groups for p in g["params"]}
    step(run)
    step(run)
    # after 2 of the stage's steps: warm-up of 3 steps from 1/3: factor 1/3 + 2/3 * 2/3 = 7/9
    got = {id(p): g["lr"] for g in run.optimizer.param_groups for p in g["params"]}
    for name, mult in (("backbone.resnet.stem.0.0.weight", 0.1), ("encoder.layers.0.mix.0.weight", 0.5),
                       ("backbone.fpn.lateral.0.weight", 1.0), ("decoder.cls_head.weight", 1.0)):
        p = by_name[name]
        assert lr[id(p)] == pytest.approx(1e-3 * mult * (1 / 3), rel=1e-12)
        assert got[id(p)] == pytest.approx(1e-3 * mult * 7 / 9, rel=1e-12)
    assert run.schedule(2) == pytest.approx(7 / 9, rel=1e-12) and isinstance(run.schedule, WarmupCosine)


@pytest.mark.parametrize("rule, frames", [("last", {2}), ("first_last", {0, 2})])
def test_the_backbone_gradient_comes_from_the_chosen_frames_only(tmp_path, rule, frames):
    """On a 3-frame clip, the backbone's gradient equals that of the same clip run with every frame's
    backbone output but `frames` detached, and differs from the all-frames one; the encoder still
    gets the gradient of every frame in both."""
    run = staged_run(tmp_path, stage=2)
    batch = next(run.loader)
    num_pos = torch.ones(3)
    stage = config.Stage(backbone_frames=rule)
    forward = run.model.backbone.forward

    def grads(stage, detach_others):
        calls = []

        def backbone(x):
            out = forward(x)
            calls.append(1)
            return [f.detach() for f in out] if detach_others and len(calls) - 1 not in frames else out
        run.model.backbone.forward = backbone
        run.model.zero_grad(set_to_none=True)
        torch.manual_seed(5)
        loss, _ = train.clip_loss(run.model, batch, num_pos, run.cfg.loss, stage)
        loss.backward()
        return {n: p.grad.clone() for n, p in run.model.named_parameters() if p.grad is not None}

    chosen, reference = grads(stage, False), grads(config.Stage(), True)
    every = grads(config.Stage(), False)
    backbone = [n for n in reference if n.startswith("backbone.")]
    encoder = [n for n in reference if n.startswith("encoder.")]
    assert backbone and encoder and set(chosen) == set(reference)
    assert all(torch.allclose(chosen[n], reference[n], rtol=1e-5, atol=1e-8) for n in backbone + encoder)
    assert not all(torch.allclose(chosen[n], every[n], rtol=1e-3, atol=1e-6) for n in backbone)


@pytest.mark.slow
def test_minutes_are_split_over_the_stages_each_fitted_to_its_share(tmp_path, monkeypatch, capsys):
    # 1 s a step, 30 s, shares 0.3 / 0.2 / 0.5: the stages end by 9, 15 and 30 s. Fits after a
    # stage's 3rd and 5th step (and every 2nd after), from the speed since the stage's first step:
    # stage 1 at step 3 (3 s): 1 step/s -> 3 + int(0.97 * 6) = 8 (again 8 at its steps 5 and 7);
    # stage 2 (from 8 s) at its step 3 (11 s): 3 + int(0.97 * 4) = 6; stage 3 (from 14 s) at its
    # step 3 (17 s): 3 + int(0.97 * 13) = 15, and at its 15th step (29 s, 1 s left) a fit keeps room
    # for one more: 16 steps, the last ending as the minutes run out (30 s). The later stages' lengths
    # are estimated at each fit's speed: stage 1's first fit plans int(0.97 * 6) = 5 and 14 after it.
    monkeypatch.setattr(schedule, "FIT_AT", (2, 4))
    monkeypatch.setattr(schedule, "FIT_EVERY", 2)
    clock = fake_clock(monkeypatch)
    cli(tmp_path, "--minutes", "0.5", "--eval-every", "5", "--eval-frames", "2",
        sets=["train.stages=maptracker"], clock=clock)
    printed = capsys.readouterr().out
    fitted = [int(line.rsplit("-> ", 1)[1].split()[0]) for line in printed.splitlines() if "fitted" in line]
    ck = checkpoint.load_checkpoint(tmp_path / "ckpt.pt")
    assert fitted == [8, 8, 6, 6, 15, 15, 16] and ck["plan"] == [8, 6, 16] and ck["step"] == 30
    records = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["stage"] for r in steps] == [1] * 8 + [2] * 6 + [3] * 16      # log_every 1
    assert "stage 1/3 bev (no vector path) | step 3/27 |" in printed                   # 8 + 5 + 14
    starts = [(r["step"], r["stage_start"]["name"]) for r in records if "stage_start" in r]
    assert starts == [(0, "bev"), (8, "warmup"), (14, "joint")]
    curve = [r for r in records if "curve" in r]                          # stage 1 has no vector path yet
    assert curve[0]["stage"] == 1 and curve[0]["curve"]["mAP"] is None and curve[-1]["curve"]["mAP"] >= 0
    tc, stage3 = ck["config"].train, ck["config"].stages[2]        # each stage's lr ends at its floor
    floor = tc.min_lr_ratio if stage3.min_lr_ratio < 0 else stage3.min_lr_ratio
    assert ck["scheduler"]["_last_lr"][0] == pytest.approx(tc.lr * floor, rel=1e-12)
    assert sorted(p.name for p in tmp_path.glob("ckpt_stage*.pt")) == [
        "ckpt_stage1_bev.pt", "ckpt_stage2_warmup.pt", "ckpt_stage3_joint.pt"]


SIX_STEPS = ["train.stages=maptracker", "train.total_steps=6", "data.span=3", "toy.frames_per_scene=6"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A staged run of 6 steps (2 / 1 / 3) without a stop."""
    out = tmp_path_factory.mktemp("straight")
    cli(out, "--steps", "6", sets=SIX_STEPS)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("stop", [1, 2])      # inside stage 1; at its end (the checkpoint at the boundary)
def test_resume_across_a_stage_boundary_continues_bit_exactly(tmp_path, straight, stop):
    split = tmp_path / "split"
    cli(split, "--steps", str(stop), sets=[*SIX_STEPS, "train.num_workers=1"])
    assert checkpoint.load_checkpoint(split / "ckpt.pt")["step"] == stop
    assert train.main(["--resume", str(split / "ckpt.pt"), "--no-eval", "--threads", "1"])["step"] == 6
    a, b = params(straight / "ckpt.pt"), params(split / "ckpt.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    ka, kb = (checkpoint.load_checkpoint(p / "ckpt.pt") for p in (straight, split))
    assert ka["plan"] == kb["plan"] == [2, 1, 3]
    assert all(torch.equal(x, y) for x, y in zip(ka["model"].values(), kb["model"].values(), strict=True))


@pytest.mark.slow
def test_a_stage1_checkpoint_is_evaluated_by_its_segmentation(tmp_path, capsys):
    cli(tmp_path, "--steps", "2", sets=["train.stages=maptracker", "train.total_steps=6"])
    capsys.readouterr()
    m = ev.evaluate_checkpoint(tmp_path / "ckpt.pt", tmp_path / "eval", figures=0)
    printed = capsys.readouterr().out
    assert "no vector head was trained yet (the checkpoint is of stage 1, bev)" in printed
    assert m["mAP"] is None and set(m["seg_iou"]) == {"ped_crossing", "divider", "boundary", "mIoU"}
    assert "seg IoU" in printed and "(no vector head trained yet)" in printed


@pytest.mark.slow
def test_upcycling_in_the_loop_switches_once_and_resumes_exactly(tmp_path, capsys):
    sets = ["model.use_experts=false", "train.upcycle_share=0.5", "train.total_steps=4"]
    cli(tmp_path / "straight", "--steps", "4", sets=sets)
    assert "step 2: the decoder's dense FFNs upcycled, 4 experts each" in capsys.readouterr().out
    records = [json.loads(line) for line in (tmp_path / "straight" / "train.jsonl").read_text().splitlines()]
    assert [r["balance"] > 0 for r in records] == [False, False, True, True]   # experts from step 3 on
    ck = checkpoint.load_checkpoint(tmp_path / "straight" / "ckpt.pt")
    assert ck["config"].model.use_experts and any(".experts." in k for k in ck["model"])
    cli(tmp_path / "early", "--steps", "1", sets=sets)                    # stopped before the switch
    train.main(["--resume", str(tmp_path / "early" / "ckpt.pt"), "--no-eval", "--threads", "1"])
    cli(tmp_path / "late", "--steps", "3", sets=sets)                     # after it, and resumed with
    cli(tmp_path / "late", "--resume", str(tmp_path / "late" / "ckpt.pt"), sets=sets)   # the same flags
    a = params(tmp_path / "straight" / "ckpt.pt")
    for b in (params(tmp_path / "early" / "ckpt.pt"), params(tmp_path / "late" / "ckpt.pt")):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # staged (plan 2 / 1 / 3): the share counts the 4 steps of the vector path, which starts at step 2
    cli(tmp_path / "staged", "--steps", "6",
        sets=[*SIX_STEPS, "model.use_experts=false", "train.upcycle_share=0.5"])
    assert "step 4: the decoder's dense FFNs upcycled" in capsys.readouterr().out
    records = [json.loads(line) for line in (tmp_path / "staged" / "train.jsonl").read_text().splitlines()]
    assert [r["balance"] > 0 for r in records if "loss" in r] == [False] * 4 + [True] * 2    # from step 5


def test_upcycling_carries_each_copy_its_dense_parameters_adam_state(tmp_path):
    cfg = config.make_config("toy", [*TINY, "model.use_experts=false", "train.total_steps=10"])
    run = build_run(cfg, None, tmp_path / "ckpt.pt", 0, 1, torch.device("cpu"), 10)
    start_stage(run, 0)
    run.engine = train.ClipLoss(run.model, cfg.loss)
    step(run)
    step(run)
    dense = run.model.decoder.layers[0].ffn.w2.weight
    before = {k: v.clone() for k, v in run.optimizer.state[dense].items()}
    lr = run.scheduler.get_last_lr()
    upcycle(run, 0)
    layer = run.model.decoder.layers[0].ffn
    assert run.cfg.model.use_experts and len(layer.experts) == cfg.model.num_experts
    for e in layer.experts:
        assert all(torch.equal(run.optimizer.state[e.w2.weight][k], v) for k, v in before.items())
    assert layer.router.weight not in run.optimizer.state
    assert [g["lr"] for g in run.optimizer.param_groups] == lr and run.scheduler.last_epoch == 2


def test_the_fused_adamw_makes_the_updates_of_the_loop_over_parameters(tmp_path):
    """training.stages.adamw (one fused kernel) against torch's AdamW looping over the parameters
    (foreach=False, the reference implementation): the same parameters after three steps of the same
    gradients, with the stage's lr groups and weight decay. Each gradient has its parameter's memory
    layout (channels last in the backbone), as autograd writes it."""
    cfg = config.make_config("toy", [*STAGED, "train.total_steps=6"])
    run = build_run(cfg, None, tmp_path / "ckpt.pt", 0, 1, torch.device("cpu"), 6)
    stage = cfg.stages[2]
    loop = build_run(cfg, None, tmp_path / "ckpt.pt", 0, 1, torch.device("cpu"), 6).model
    fused, plain = adamw(run.model, stage, cfg.train), torch.optim.AdamW(
        param_groups(loop, stage, cfg.train.lr), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
        foreach=False)
    assert fused.defaults["fused"]
    assert [g["lr"] for g in fused.param_groups] == [g["lr"] for g in plain.param_groups]
    torch.manual_seed(0)
    for _ in range(3):
        for p, q in zip(run.model.parameters(), loop.parameters(), strict=True):
            p.grad = torch.randn_like(p)                               # the parameter's memory layout
            q.grad = p.grad.clone()
        fused.step()
        plain.step()
    for (name, p), q in zip(run.model.named_parameters(), loop.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7, msg=name)
