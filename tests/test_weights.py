"""training/weights.py: --init loads the file's parts and leaves the rest as a fresh model of the run's
seed, refuses a file that does not fit naming the tensor, reads a checkpoint's weights alone and
skips the stages whose BEV path the file brings; a float16 weights file evaluates as its float32
model does, within the stated tolerance."""
import pytest
import torch
from conftest import TINY, cli, run_clip, small_model

import config
from mapexpert import MapExpert
from training.checkpoint import load_model, read_weights
from training.run import build_run
from training.weights import bev_parts, load_into, part_of, without_trained_stages, write_weights

torch.set_num_threads(1)
CPU = torch.device("cpu")
HALF_TOL = 2e-3       # float16 storage: the rebuilt float32 model's logits and [0, 1] points, relative and
                      # absolute (float16 keeps 11 bits: 5e-4 of each weight)


def tiny(*sets, seed=0):
    cfg = config.make_config("toy", [*TINY, f"train.seed={seed}", *sets])
    torch.manual_seed(seed)
    return cfg, MapExpert(cfg.model)


def test_init_takes_the_files_parts_and_a_fresh_model_of_the_seed_elsewhere(tmp_path):
    cfg, trained = tiny(seed=5)
    parts = bev_parts(trained)
    assert parts == ["backbone", "encoder", "fusion", "seg_head"]
    write_weights(tmp_path / "bev.pt", cfg, trained, parts, half=False, step=7, last_stage=0)
    run_cfg, fresh = tiny(seed=0)
    run_cfg.train.init = str(tmp_path / "bev.pt")
    run = build_run(run_cfg, None, tmp_path / "ckpt.pt", 0, 1, CPU, 4)
    want, fresh_state = trained.state_dict(), fresh.state_dict()
    for name, t in run.model.state_dict().items():
        expect = want[name] if part_of(name, parts) else fresh_state[name]
        torch.testing.assert_close(t, expect, rtol=0, atol=0, msg=name)
    assert any(not torch.equal(want[n], fresh_state[n]) for n in want if part_of(n, parts))    # not a no-op


def test_a_file_of_another_shape_is_refused_with_the_tensor_named(tmp_path):
    cfg, other = tiny("model.bev_dim=8")
    write_weights(tmp_path / "other.pt", cfg, other, ["model"], half=False, step=1, last_stage=0)
    _, model = tiny()
    with pytest.raises(ValueError, match=r"tensor backbone\.fpn\.lateral\.0\.weight is \(8, 16, 1, 1\) "
                                         r"in the file, \(16, 16, 1, 1\) in this model"):
        load_into(model, tmp_path / "other.pt")
    with pytest.raises(SystemExit, match="junk.pt: cannot be read"):
        (tmp_path / "junk.pt").write_bytes(b"not a file of torch")
        cli(tmp_path / "run", "--steps", "1", "--init", str(tmp_path / "junk.pt"))


def test_a_checkpoint_given_to_init_brings_its_weights_only(tmp_path):
    first = cli(tmp_path / "first", "--steps", "2")
    again = cli(tmp_path / "again", "--steps", "1", "--init", first["checkpoint"])
    assert again["step"] == 1                                  # a new run, not a resumed one
    ck = torch.load(again["checkpoint"], weights_only=True)
    assert ck["config"]["train"]["init"] == first["checkpoint"]
    model, _ = load_model(first["checkpoint"])
    _, fresh = tiny()
    cfg, _ = tiny()
    cfg.train.init = first["checkpoint"]
    run = build_run(cfg, None, tmp_path / "x.pt", 0, 1, CPU, 4)
    for name, t in run.model.state_dict().items():
        torch.testing.assert_close(t, model.state_dict()[name], rtol=0, atol=0, msg=name)


def test_a_trained_bev_skips_the_stages_that_train_it_alone(tmp_path, capsys):
    cfg, model = tiny("train.stages=maptracker")
    write_weights(tmp_path / "bev.pt", cfg, model, bev_parts(model), half=False, step=3, last_stage=0)
    write_weights(tmp_path / "dec.pt", cfg, model, ["decoder"], half=False, step=3, last_stage=0)
    kept, skipped = without_trained_stages(cfg, tmp_path / "bev.pt")
    assert skipped == ["bev"] and [s.name for s in kept.stages] == ["warmup", "joint"]
    assert without_trained_stages(cfg, tmp_path / "dec.pt")[1] == []          # no BEV in the file: all stages
    out = cli(tmp_path / "run", "--steps", "3", "--init", str(tmp_path / "bev.pt"),
              sets=["train.stages=maptracker"])
    assert "stage(s) ['bev'] are skipped" in capsys.readouterr().out and out["step"] == 3
    assert [s["name"] for s in torch.load(out["checkpoint"], weights_only=True)["config"]["stages"]] == \
        ["warmup", "joint"]


def test_float16_storage_evaluates_as_the_float32_model(tmp_path, clip):
    cfg = config.make_config("toy", ["model.image_size=(32,56)"])
    model = small_model()
    with torch.no_grad():                                      # weights of a trained size, not the init's
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    model.eval()
    write_weights(tmp_path / "half.pt", cfg, model, ["model"], half=True, step=10, last_stage=0)
    stored = torch.load(tmp_path / "half.pt", weights_only=True)["model"].values()
    assert all(t.dtype == torch.float16 for t in stored if t.is_floating_point())
    rebuilt, info = load_model(tmp_path / "half.pt")
    assert info["step"] == 10 and read_weights(tmp_path / "half.pt")["parts"] == ["model"]
    with torch.no_grad():
        for a, b in zip(run_clip(model, clip)[0], run_clip(rebuilt, clip)[0], strict=True):
            for key in ("logits", "points"):
                torch.testing.assert_close(a.layers[-1][key], b.layers[-1][key], rtol=HALF_TOL, atol=HALF_TOL)
            torch.testing.assert_close(a.seg, b.seg, rtol=HALF_TOL, atol=HALF_TOL)
