"""tools/ship.py on two tiny stages (the second started with --init from the first): the files and
their sha256 as the card says, each stage's steps and processes, the learning curve going on from
one stage to the next, the BEV file holding the BEV path alone, and the card's figures of the first
frames equal to an evaluation of the shipped file."""
import hashlib
import json

import pytest
from conftest import cli

from tools import ship
from training.checkpoint import load_model, read_weights


@pytest.mark.slow
def test_the_card_describes_the_files_and_stages_it_ships(tmp_path):
    a = cli(tmp_path / "a", "--steps", "2", "--eval-every", "1")
    cli(tmp_path / "b", "--steps", "3", "--eval-every", "1", "--init", a["checkpoint"])
    out = tmp_path / "checkpoints"
    card = ship.main(["--stage", str(tmp_path / "a"), "python train.py A", "c0ffee0",
                      "--stage", str(tmp_path / "b"), "python train.py B", "beef123", "--out", str(out)])
    assert json.loads((out / "card.json").read_text()) == json.loads(json.dumps(card))
    for f in card["files"]:
        assert hashlib.sha256((out / f["name"]).read_bytes()).hexdigest() == f["sha256"], f["name"]
        assert (out / f["name"]).stat().st_size == f["bytes"]
    assert [(r["steps"], r["processes"], r["commit"]) for r in card["stages"]] == [(2, 1, "c0ffee0"),
                                                                                   (3, 1, "beef123")]
    text = (out / "README.md").read_text()
    assert "`python train.py B`" in text and "beef123" in text and card["files"][0]["sha256"] in text
    whole, bev = read_weights(out / "toy.pt"), read_weights(out / "toy_bev.pt")
    assert whole["parts"] == ["model"] and whole["step"] == 3
    assert bev["parts"] == ["backbone", "encoder", "fusion", "seg_head"]
    assert all(k.split(".")[0] in bev["parts"] for k in bev["model"])
    curve = [json.loads(line) for line in (out / "curve.jsonl").read_text().splitlines()]
    first = [r for r in curve if r["sitting"] == 1 and "curve" in r]
    second = [r for r in curve if r["sitting"] == 2 and "curve" in r]
    assert first and second and min(r["train_s"] for r in second) > max(r["train_s"] for r in first)
    model, ck = load_model(out / "toy.pt")
    check = ship.summary(ship.scores(model, ck["config"], ship.CHECK_FRAMES))
    assert check["mAP"] == pytest.approx(card["check"]["figures"]["mAP"], abs=1e-12)


@pytest.mark.slow
def test_a_stage_after_a_shipped_model_goes_on_from_its_card_and_curve(tmp_path):
    """--after the folder it writes into: the earlier card's stages and curve come first, read before
    they are overwritten, and the new stage's curve goes on from their training seconds and stages."""
    cli(tmp_path / "a", "--steps", "2", "--eval-every", "1")
    out = tmp_path / "checkpoints"
    first = ship.main(["--stage", str(tmp_path / "a"), "python train.py A", "c0ffee0", "--out", str(out)])
    before = [json.loads(line) for line in (out / "curve.jsonl").read_text().splitlines()]
    cli(tmp_path / "c", "--steps", "3", "--eval-every", "1", "--init", str(out / "toy.pt"))
    card = ship.main(["--after", str(out), "--stage", str(tmp_path / "c"), "python train.py C", "abc1234",
                      "--out", str(out)])
    assert card["stages"][0] == first["stages"][0]
    assert [(r["steps"], r["commit"]) for r in card["stages"]] == [(2, "c0ffee0"), (3, "abc1234")]
    curve = [json.loads(line) for line in (out / "curve.jsonl").read_text().splitlines()]
    assert curve[:len(before)] == before
    added = curve[len(before):]
    assert added and {r["sitting"] for r in added} == {2}
    assert [r["stage_start"]["stage"] for r in curve if "stage_start" in r] == [1, 2]
    assert min(r["train_s"] for r in added) >= first["stages"][0]["minutes"] * 60
    assert "`python train.py A`" in (out / "README.md").read_text()


def test_after_a_folder_without_a_card_is_refused_by_name(tmp_path, capsys):
    for name in ("ckpt.pt", "train.jsonl"):        # a stage folder as far as the check looks
        (tmp_path / name).touch()
    with pytest.raises(SystemExit):
        ship.main(["--after", str(tmp_path), "--stage", str(tmp_path), "python train.py", "abc1234"])
    assert f"--after {tmp_path}: not a shipped model's card.json" in capsys.readouterr().err
