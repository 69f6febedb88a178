"""tools/readme_figures.py: the README's pictures are the shipped model's and a quick start's own
figures, recorded with what made them."""
import pytest
from conftest import cli

import eval as ev


@pytest.mark.slow
def test_readme_figures_come_from_the_runs_and_say_what_made_them(tmp_path, monkeypatch):
    from tools import animate, readme_figures, ship
    for name in ("a", "q"):
        cli(tmp_path / name, "--steps", "2", "--eval-every", "1", "--eval-frames", "2")
    ev.evaluate_checkpoint(tmp_path / "a" / "ckpt.pt", tmp_path / "shipped", figures=1)
    ev.evaluate_checkpoint(tmp_path / "q" / "ckpt.pt", tmp_path / "q" / "eval", figures=1)
    animate.main(["--ckpt", str(tmp_path / "a" / "ckpt.pt"), "--out", str(tmp_path / "shipped" / "scene.gif")
                  ])
    ship.merged_curve([tmp_path / "a"], tmp_path / "curve.jsonl")
    monkeypatch.chdir(tmp_path)                                   # folders named as a user names them
    written = readme_figures.main(["--shipped", "shipped", "--quick", "q", "--curve", "curve.jsonl",
                                   "--out", "pics"])
    assert sorted(p.name for p in written) == ["figures.md", "learning_curve.png", "quick_prediction.png",
                                              "routing.png", "scene.gif", "shipped_prediction.png",
                                              "toy_frame.png"]
    first = sorted((tmp_path / "q" / "eval").glob("frame_*.png"))[0]
    assert (tmp_path / "pics" / "quick_prediction.png").read_bytes() == first.read_bytes()
    assert (tmp_path / "pics" / "scene.gif").read_bytes() == (tmp_path / "shipped" / "scene.gif").read_bytes()
    record = (tmp_path / "pics" / "figures.md").read_text()
    assert "python -m tools.readme_figures --shipped shipped --quick q" in record
    assert "- quick: `q`, preset toy, stages 'joint', init 'none'" in record
    assert first.stem.removeprefix("frame_").rsplit("_", 1)[0] in record
    with pytest.raises(SystemExit):                               # an unevaluated run is named
        readme_figures.main(["--shipped", "shipped", "--quick", "nope", "--curve", "curve.jsonl",
                             "--out", "pics"])
