"""The shipped model (checkpoints/, written by tools.ship): its files are the ones its card
describes, and it scores on the first val frames what the card recorded there, within the card's
stated tolerance (another CPU rounds float32 a little differently)."""
import hashlib
import json

import pytest
import torch
from conftest import REPO

from training.checkpoint import load_model, read_weights

SHIPPED = REPO / "checkpoints"
CARD = json.loads((SHIPPED / "card.json").read_text())


def test_the_files_are_the_ones_the_card_describes():
    for f in CARD["files"]:
        data = (SHIPPED / f["name"]).read_bytes()
        assert len(data) == f["bytes"] and hashlib.sha256(data).hexdigest() == f["sha256"], f["name"]
    assert (SHIPPED / "toy.pt").stat().st_size <= 6 * 2**20                   # small enough to ship in git
    assert read_weights(SHIPPED / "toy_bev.pt")["parts"] == ["backbone", "encoder", "fusion", "seg_head"]
    assert CARD["files"][0]["sha256"] in (SHIPPED / "README.md").read_text()


@pytest.mark.slow
def test_the_shipped_model_scores_what_its_card_says():
    from tools import ship
    torch.set_num_threads(1)
    model, info = load_model(SHIPPED / "toy.pt")
    want = CARD["check"]
    got = ship.summary(ship.scores(model, info["config"], want["frames"]))
    for key in ("mAP", "cmAP", "C-mAP"):
        assert got[key] == pytest.approx(want["figures"][key], abs=want["tolerance"]), key
    assert got["seg_iou"]["mIoU"] == pytest.approx(want["figures"]["seg_iou"]["mIoU"], abs=want["tolerance"])
