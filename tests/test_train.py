"""train.py: overfitting, resume, bad input, DDP, the state carried between frames, the CLI."""
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY, check_metrics, cli, fake_clock, params, snapshot

import config
import train
from training import checkpoint, schedule, signals

torch.set_num_threads(1)


# --------------------------------------------------------------------------- training runs (tiny toy world)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_tiny_model_overfits_one_clip(tmp_path):
    one_clip = ["toy.train_scenes=1", "toy.frames_per_scene=3", "train.batch_size=1", "train.lr=1e-2",
                "train.warmup_steps=5",            # and no pose noise on the tracks: one clip, memorised
                "model.track_noise_yaw=0", "model.track_noise_xy=0"]
    cli(tmp_path, "--steps", "60", sets=one_clip)
    losses = [json.loads(line)["loss"] for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    assert len(losses) == 60 and all(map(math.isfinite, losses))
    assert losses[0] / min(losses) > 10, (losses[0], min(losses))
    assert (tmp_path / "loss.png").stat().st_size > 0


def interrupt_at(monkeypatch, step: int, frames: int):
    """Send SIGINT to this process during training step `step` (frame_loss runs once per frame)."""
    calls = {"n": 0}
    original = train.frame_loss

    def wrapped(*a, **k):
        calls["n"] += 1
        if calls["n"] == step * frames:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*a, **k)
    monkeypatch.setattr(train, "frame_loss", wrapped)


@pytest.mark.slow
def test_resume_after_a_budget_stop_and_a_ctrl_c_equals_a_straight_run(tmp_path, monkeypatch, capsys):
    # the split run also loads its clips in a DataLoader worker, which must not change them
    straight, split = tmp_path / "straight", tmp_path / "split"
    cli(straight, "--steps", "6")
    cli(split, "--steps", "2", sets=["train.total_steps=6", "train.num_workers=1"])   # stopped by the budget
    assert checkpoint.load_checkpoint(split / "ckpt.pt")["step"] == 2
    interrupt_at(monkeypatch, 2, frames=3)                              # Ctrl-C in the 2nd resumed step
    with pytest.raises(SystemExit) as stopped:                          # and no evaluation after it
        train.main(["--resume", str(split / "ckpt.pt"), "--threads", "1"])
    printed = capsys.readouterr().out
    assert stopped.value.code == 128 + signal.SIGINT and "stopped by SIGINT at step 4" in printed
    assert f"python eval.py --ckpt {split / 'ckpt.pt'}" in printed and not (split / "eval").exists()
    monkeypatch.undo()
    assert train.main(["--resume", str(split / "ckpt.pt"), "--no-eval", "--threads", "1"])["step"] == 6
    a, b = params(straight / "ckpt.pt"), params(split / "ckpt.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    ka, kb = (checkpoint.load_checkpoint(p / "ckpt.pt") for p in (straight, split))
    assert all(torch.equal(x, y) for x, y in zip(ka["model"].values(), kb["model"].values(), strict=True))
    steps = [json.loads(line)["step"] for line in (split / "train.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]


@pytest.mark.slow
def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = train.frame_loss

    def poisoned(*a, **k):
        calls["n"] += 1
        loss, parts, assigned = original(*a, **k)
        return (loss * math.nan, parts, assigned) if calls["n"] > 3 * 3 else (loss, parts, assigned)
    monkeypatch.setattr(train, "frame_loss", poisoned)
    with pytest.raises(SystemExit, match=r"non-finite loss .* at step 4 .* good checkpoint .*\(step 2\)"):
        cli(tmp_path, "--steps", "6", sets=["train.ckpt_every=2"])
    assert checkpoint.load_checkpoint(tmp_path / "ckpt.pt")["step"] == 2
    assert not (tmp_path / "ckpt.pt.tmp").exists()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cli(out, "--steps", "1")
    return out


@pytest.mark.slow
def test_missing_or_corrupt_checkpoint_is_a_clear_error_and_changes_nothing(finished_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt: no such file"):
        checkpoint.load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(SystemExit, match="nope.pt: no such file"):
        train.main(["--resume", str(tmp_path / "nope.pt"), "--no-eval"])
    good = (finished_run / "ckpt.pt").read_bytes()
    for name, data in (("garbage.pt", b"not a checkpoint"), ("truncated.pt", good[: len(good) // 2])):
        (tmp_path / name).write_bytes(data)
        before = snapshot(tmp_path)
        with pytest.raises(ValueError, match=f"{name}: cannot be read, the file is corrupt"):
            checkpoint.load_checkpoint(tmp_path / name)
        with pytest.raises(SystemExit, match="corrupt"):
            train.main(["--resume", str(tmp_path / name), "--no-eval"])
        assert snapshot(tmp_path) == before
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match=f"foreign.pt: not a {checkpoint.CKPT_FORMAT} checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "foreign.pt")


@pytest.mark.slow
def test_checkpoint_from_another_config_is_a_clear_error_and_changes_nothing(finished_run, tmp_path):
    before = snapshot(finished_run)
    with pytest.raises(SystemExit, match=r"another configuration .*model\.dec_dim: 32 != 64"):
        train.main(["--resume", str(finished_run / "ckpt.pt"), "--no-eval", "--preset", "toy"]
                   + [a for s in (*TINY, "model.dec_dim=64") for a in ("--set", s)])
    # a checkpoint whose configuration this code does not know (another version of ModelConfig)
    ck = torch.load(finished_run / "ckpt.pt", weights_only=True)
    ck["config"]["model"]["hidden_size"] = 7
    torch.save(ck, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other.pt: its configuration does not fit .*hidden_size"):
        checkpoint.load_model(tmp_path / "other.pt")
    with pytest.raises(SystemExit, match="exists: continue with --resume"):
        cli(finished_run, "--steps", "1")                                      # would overwrite the run
    other = tmp_path / "other_run"
    other.mkdir()
    (other / "ckpt.pt").write_bytes((finished_run / "ckpt.pt").read_bytes())
    with pytest.raises(SystemExit, match="exists: continue with --resume"):    # a resume into another run
        train.main(["--resume", str(finished_run / "ckpt.pt"), "--out", str(other), "--no-eval"])
    assert snapshot(finished_run) == before and snapshot(other) == {"ckpt.pt": before["ckpt.pt"]}


@pytest.mark.slow
def test_load_model_gives_the_trained_weights_in_eval_mode(finished_run):
    model, ck = checkpoint.load_model(finished_run / "ckpt.pt")
    assert not model.training and ck["step"] == 1 and ck["last_stage"] == 0
    saved = torch.load(finished_run / "ckpt.pt", weights_only=True)["model"]
    assert all(torch.equal(v, saved[k]) for k, v in model.state_dict().items())


def test_unknown_preset_data_source_or_field_is_a_clear_error(tmp_path):
    out = tmp_path / "never"
    for argv, message in (
            (["--preset", "nope"], "unknown preset 'nope'"),
            (["--set", "data.source=carla"], "unknown data source 'carla'"),
            (["--data", "nuscenes"], "needs --dataroot PATH"),
            (["--set", "train.lrr=1"], "TrainConfig has no field 'lrr'|field 'lrr' is in no section"),
            (["--set", "train.lr=fast"], "TrainConfig.lr is float"),
            (["--set", "model.num_cams=3"], "model.num_cams=3 but the toy world has 6 cameras"),
            (["--data", "av2", "--dataroot", str(tmp_path / "no_av2")], "no_av2: Argoverse 2 dataroot not")):
        with pytest.raises(SystemExit, match=message):
            train.main(argv + ["--out", str(out), "--no-eval"])
    with pytest.raises(SystemExit):                                            # argparse: invalid choice
        train.main(["--data", "carla", "--out", str(out)])
    assert not out.exists()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_cpu_processes_equal_one_process_with_the_same_global_batch(tmp_path):
    sets = ["train.batch_size=1", "model.jitter_std=0.0"]       # jitter draws differ per process
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--nnodes=1",
           f"--master_port={free_port()}", str(REPO / "train.py"), "--preset", "toy", "--out",
           str(tmp_path / "ddp"), "--no-eval", "--threads", "1", "--steps", "3", "--device", "cpu",
           "--eval-every", "3", "--eval-frames", "2"]
    cmd += [a for s in (*TINY, *sets) for a in ("--set", s)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)  # a hang guard
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "2 process(es) on cpu; stages 'joint': joint 3 steps of 2 clips" in proc.stdout
    cli(tmp_path / "one", "--steps", "3", "--device", "cpu", sets=[*sets, "train.accum_steps=2"])
    ddp, one = params(tmp_path / "ddp" / "ckpt.pt"), params(tmp_path / "one" / "ckpt.pt")
    assert max((ddp[k] - one[k]).abs().max().item() for k in ddp) < 1e-6
    assert len(checkpoint.load_checkpoint(tmp_path / "ddp" / "ckpt.pt")["rng"]) == 2  # one RNG per process
    log = [json.loads(line) for line in (tmp_path / "ddp" / "train.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "stage_start" in r] == [0]       # rank 0 records it, once
    assert [r["step"] for r in log if "curve" in r] == [3]


def test_state_carried_between_frames_holds_no_graph():
    from mapexpert import MapExpert
    cfg = config.make_config("toy", TINY).model
    model = MapExpert(cfg)
    images = torch.rand(1, cfg.num_cams, 3, *cfg.image_size)
    ego2img = torch.eye(4).expand(1, cfg.num_cams, 4, 4)
    out, state = model(images, ego2img, torch.eye(4, dtype=torch.float64)[None], ["s"], None)
    out, state = model(images, ego2img, torch.eye(4, dtype=torch.float64)[None], ["s"], state)

    def tensors(obj):
        if isinstance(obj, torch.Tensor):
            yield obj
        elif hasattr(obj, "__dataclass_fields__"):
            for name in obj.__dataclass_fields__:
                yield from tensors(getattr(obj, name))
        elif isinstance(obj, (list, tuple)):
            for x in obj:
                yield from tensors(x)
    assert any(t.requires_grad for t in tensors(state))      # the fused BEV memory keeps its graph ...
    kept = train.detached(state)
    assert not any(t.requires_grad for t in tensors(kept))   # ... until the trainer detaches it
    assert len(list(tensors(kept))) == len(list(tensors(state)))


def fitted_totals(printed: str) -> list[int]:
    return [int(line.rsplit("-> ", 1)[1].split()[0]) for line in printed.splitlines() if "fitted" in line]


@pytest.mark.slow
def test_main_command_trains_for_its_minutes_then_evaluates_and_draws(tmp_path, monkeypatch, capsys):
    # 1 s a step, 18 s: fitted after 10 steps (n = 10, at step 11, 11 s) at 10 steps / 10 s = 1 step/s
    # to 11 + int(0.97 * 1 * 7) = 17 steps, which end at 17 s, before the deadline
    clock = fake_clock(monkeypatch, lambda step: 1.0)
    argv = ["--preset", "toy", "--minutes", "0.3", "--out", str(tmp_path), "--threads", "1"]
    result = train.main(argv + [a for s in TINY for a in ("--set", s)], clock=clock)
    printed = capsys.readouterr().out
    ck = checkpoint.load_checkpoint(tmp_path / "ckpt.pt")
    assert fitted_totals(printed) == [17] and "1.00 steps/s" in printed and "used" not in printed
    assert ck["step"] == sum(ck["plan"]) == 17 and clock() == 17.0
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert written == json.loads(json.dumps(result["eval"]))
    check_metrics(written, tmp_path / "ckpt.pt")
    assert all(Path(p).stat().st_size > 0 for p in result["eval"]["figures"]) and result["eval"]["figures"]
    assert (tmp_path / "loss.png").stat().st_size > 0


@pytest.mark.slow
def test_minutes_schedule_follows_a_slowdown_to_end_with_the_budget(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(schedule, "FIT_AT", (3, 6))
    monkeypatch.setattr(schedule, "FIT_EVERY", 3)
    clock = fake_clock(monkeypatch, lambda step: 0.25 if step < 10 else 1.0)   # 4x slower from step 10
    cli(tmp_path, "--minutes", "0.2", clock=clock)                             # 12 s
    ck = checkpoint.load_checkpoint(tmp_path / "ckpt.pt")
    # fits (speed since the previous fit, from the end of step 1 at 0.25 s; total = step +
    # int(0.97 * rate * time left)): step 4 at 1 s: 4 steps/s -> 4 + int(42.68) = 46; step 7 at
    # 1.75 s: 46 again (printed: a first fit); step 10 at 3.25 s: 2 steps/s -> 10 + int(16.975) = 26;
    # step 13 at 6.25 s: 1 step/s -> 13 + int(5.5775) = 18; step 16 at 9.25 s: 18 (not printed).
    # Without the periodic refits the run would run into the deadline at step 19 with total 46.
    assert fitted_totals(capsys.readouterr().out) == [46, 46, 26, 18]
    assert ck["step"] == sum(ck["plan"]) == 18 and clock() == 11.25
    tc = ck["config"].train                                  # the lr has come down to the cosine's end
    assert ck["scheduler"]["_last_lr"][0] == pytest.approx(tc.lr * tc.min_lr_ratio, rel=1e-12)


@pytest.mark.slow
def test_oracle_bev_diagnostic_trains_and_evaluates_from_the_raster(tmp_path):
    """--set model.bev_source=oracle: training feeds each frame's ground-truth raster to the model,
    and so does the evaluation (the model raises without it); no image parameters are saved."""
    result = cli(tmp_path, "--steps", "2", sets=["model.bev_source=oracle"])
    assert result["step"] == 2
    names = checkpoint.load_checkpoint(tmp_path / "ckpt.pt")["model"].keys()
    assert any(n.startswith("truth_bev.") for n in names)
    assert not any(n.startswith(("backbone.", "encoder.")) for n in names)
    import eval as ev
    check_metrics(ev.evaluate_checkpoint(tmp_path / "ckpt.pt", tmp_path / "eval", figures=0),
                  tmp_path / "ckpt.pt")


def test_show_config_lines_are_set_arguments_that_reproduce_it(capsys):
    train.main(["--print-config", "--set", "train.lr=2e-3", "--set", "model.fusion=stack"])
    shown = capsys.readouterr().out
    lines = [line for line in shown.splitlines() if not line.startswith("#")]
    assert "train.lr=0.002" in lines and "model.fusion=stack" in lines and len(lines) > 60
    train.main(["--print-config"] + [a for line in lines for a in ("--set", line)])
    assert capsys.readouterr().out == shown


# --------------------------------------------------------------------------- faults: signals, workers, disks

def live_pids() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every live process (/proc; zombies count as ended)."""
    procs = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue                                                    # it just ended
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if state != "Z":
            procs[int(entry.name)] = (int(ppid), cmdline)
    return procs


def children(pid: int) -> list[int]:
    return [p for p, (ppid, _) in live_pids().items() if ppid == pid]


def wait_until(condition, what: str, timeout: float = 120.0):
    """Poll `condition` (a hang guard, not a speed test: generous for a busy 2-core machine)."""
    end = time.monotonic() + timeout
    while not (result := condition()):
        assert time.monotonic() < end, f"waited {timeout:g} s for {what}"
        time.sleep(0.05)
    return result


class Training:
    """`python train.py` in a subprocess (its own process group, so a failing test can end all of it),
    its output read line by line in a thread."""

    def __init__(self, *args, workers: int = 1):
        cmd = [sys.executable, str(REPO / "train.py"), *args, "--threads", "1"]
        cmd += [a for s in (*TINY, f"train.num_workers={workers}") for a in ("--set", s)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True,
                                     env={**os.environ, "OMP_NUM_THREADS": "1"})
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self.reader.start()

    def wait_for(self, prefix: str) -> None:
        def seen():
            return any(prefix in line for line in self.lines)
        wait_until(lambda: seen() or self.proc.poll() is not None, f"a line {prefix!r}")
        assert seen(), self.output()

    def finish(self, timeout: float = 120.0) -> int:
        rc = self.proc.wait(timeout)
        self.reader.join(timeout)
        return rc

    def output(self) -> str:
        return "".join(self.lines)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)


def run_processes(out: Path) -> list[int]:
    """The live processes of a run: its --out folder is in their command line (DataLoader workers
    are forks of the training process: the same command line)."""
    return [p for p, (_, cmd) in live_pids().items() if f"--out {out} " in cmd]


def test_each_stop_signal_is_noted_in_the_steps_and_raised_outside_them():
    """Ctrl-C, SIGTERM and SIGHUP: inside the steps (Interrupt) the first is noted and the second
    raises Stopped with its number; outside them (StopSignals) SIGTERM and SIGHUP raise at once;
    each `with` puts the handlers it found back."""
    before = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        with signals.Interrupt() as interrupt:
            os.kill(os.getpid(), sig)
            assert interrupt.signum == sig
            with pytest.raises(signals.Stopped) as again:
                os.kill(os.getpid(), sig)
        assert again.value.signum == sig and signals.stop_signal(again.value) == sig
    for sig in (signal.SIGTERM, signal.SIGHUP):
        with pytest.raises(signals.Stopped) as stopped, signals.StopSignals():
            os.kill(os.getpid(), sig)
        assert stopped.value.signum == sig
    assert signals.stop_signal(KeyboardInterrupt()) == signal.SIGINT
    assert {s: signal.getsignal(s) for s in signals.STOP_SIGNALS} == before


@pytest.mark.slow
def test_a_stop_signal_saves_ends_every_process_and_resume_continues(tmp_path):
    """SIGTERM (`kill`) to a training process with a DataLoader worker; SIGHUP takes the same path
    (the test above)."""
    out = tmp_path / "run"
    run = Training("--preset", "toy", "--steps", "1000", "--out", str(out))
    try:
        run.wait_for("step 1/")
        assert len(children(run.proc.pid)) == 1                         # its DataLoader worker
        run.proc.send_signal(signal.SIGTERM)
        rc = run.finish()                   # torchrun's SIGKILL follows in 30 s; this model needs ~1 s
    finally:
        run.kill()
    printed = run.output()
    assert rc == 128 + signal.SIGTERM, printed
    step = checkpoint.load_checkpoint(out / "ckpt.pt")["step"]
    assert step > 0 and f"stopped by SIGTERM at step {step}" in printed
    assert f"python train.py --resume {out / 'ckpt.pt'}" in printed and "eval: " not in printed
    wait_until(lambda: not run_processes(out), "the run's processes to end")
    assert not (out / "ckpt.pt.tmp").exists()
    assert train.main(["--resume", str(out / "ckpt.pt"), "--steps", "1", "--no-eval", "--threads", "1"])[
        "step"] == step + 1


@pytest.mark.slow
def test_the_workers_die_with_a_killed_parent(tmp_path):
    run = Training("--preset", "toy", "--steps", "1000", "--out", str(tmp_path), "--no-eval")
    try:
        run.wait_for("step 1/")
        workers = children(run.proc.pid)
        assert len(workers) == 1
        run.proc.send_signal(signal.SIGKILL)                            # no handler, no cleanup
        run.finish()
        wait_until(lambda: not set(workers) & set(live_pids()), "the orphaned worker to end")
    finally:
        run.kill()


@pytest.mark.slow
def test_an_exception_in_the_loop_ends_the_workers_and_a_second_ctrl_c_aborts(tmp_path, monkeypatch, capsys):
    calls, original = {"n": 0}, train.frame_loss

    def failing(*a, **k):                                  # in step 2: a bug, then (2nd run) 2 Ctrl-C
        calls["n"] += 1
        if calls["n"] == 2 * 3 and calls["fault"] == "bug":
            raise RuntimeError("a bug in the loss")
        if calls["n"] == 3 * 3 and calls["fault"] == "ctrl-c twice":
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return original(*a, **k)
    monkeypatch.setattr(train, "frame_loss", failing)
    calls["fault"] = "bug"
    with pytest.raises(RuntimeError, match="a bug in the loss"):
        cli(tmp_path / "bug", "--steps", "5", sets=["train.num_workers=1"])
    assert wait_until(lambda: not children(os.getpid()), "the workers to end")
    # two Ctrl-C in one step: the second aborts at once, with what is on disk, and a stop status
    calls.update(n=0, fault="ctrl-c twice")
    with pytest.raises(SystemExit) as aborted:
        cli(tmp_path / "abort", "--steps", "5", sets=["train.num_workers=1", "train.ckpt_every=2"])
    assert aborted.value.code == 128 + signal.SIGINT
    assert "SIGINT: stopped before a step ended; the last good checkpoint is" in capsys.readouterr().out
    assert checkpoint.load_checkpoint(tmp_path / "abort" / "ckpt.pt")["step"] == 2
    assert wait_until(lambda: not children(os.getpid()), "the workers to end")


@pytest.mark.slow
def test_ctrl_c_during_the_evaluation_ends_with_a_message(tmp_path, monkeypatch, capsys):
    import eval as ev

    def interrupted(*a, **k):
        os.kill(os.getpid(), signal.SIGINT)
        raise AssertionError("SIGINT was not delivered")              # not reached
    monkeypatch.setattr(ev, "evaluate", interrupted)
    argv = ["--preset", "toy", "--out", str(tmp_path), "--threads", "1", "--steps", "1"]
    with pytest.raises(SystemExit) as stopped:
        train.main(argv + [a for s in TINY for a in ("--set", s)])
    printed = capsys.readouterr().out
    assert stopped.value.code == 128 + signal.SIGINT
    assert f"SIGINT: evaluation stopped; checkpoint {tmp_path / 'ckpt.pt'} is saved" in printed
    assert f"python eval.py --ckpt {tmp_path / 'ckpt.pt'} --out {tmp_path / 'eval'}" in printed
    assert checkpoint.load_checkpoint(tmp_path / "ckpt.pt")["step"] == 1


@pytest.mark.slow
def test_a_full_disk_is_a_clear_error_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    # from step 3 on, the checkpoint's temporary file is /dev/full: every write fails with ENOSPC
    calls, original = {"n": 0}, train.frame_loss

    def filling(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3 * 3:
            (tmp_path / "ckpt.pt.tmp").symlink_to("/dev/full")
        return original(*a, **k)
    monkeypatch.setattr(train, "frame_loss", filling)
    with pytest.raises(SystemExit, match=r"cannot write checkpoint .*ckpt.pt \(No space left on device\)"
                                         r".* at step 4: the last good checkpoint is .*ckpt.pt \(step 2\)"):
        cli(tmp_path, "--steps", "6", sets=["train.ckpt_every=2"])
    assert checkpoint.load_checkpoint(tmp_path / "ckpt.pt")["step"] == 2
    assert not (tmp_path / "ckpt.pt.tmp").is_symlink() and not (tmp_path / "ckpt.pt.tmp").exists()


def test_an_unwritable_out_is_a_clear_error_before_any_work(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match=r"--out .*file/run: .*file is not a folder"):
        cli(tmp_path / "file" / "run", "--steps", "1")
    if os.geteuid() != 0:                                     # root writes anywhere but read-only mounts
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(SystemExit, match=r"--out .*locked/run: cannot write in .*locked"):
            cli(locked / "run", "--steps", "1")
        assert list(locked.iterdir()) == []


@pytest.mark.slow
def test_default_is_one_thread_on_cpu(tmp_path):
    """The toy model gains nothing from a second intra-op thread and loses 4x when another process
    takes a core (docs/experiments.md, "Threads and processes"), so a CPU run without --threads uses one."""
    torch.set_num_threads(2)
    try:
        train.main(["--preset", "toy", "--out", str(tmp_path), "--no-eval", "--steps", "1"]
                   + [a for s in TINY for a in ("--set", s)])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)
