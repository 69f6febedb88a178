"""tools/animate.py on a tiny trained model: one GIF frame per scene frame, each the BEV drawing of
that frame; a scene that is not there is refused by name."""
import pytest
from conftest import cli
from PIL import Image

from tools import animate


@pytest.mark.slow
def test_the_animation_has_one_frame_per_scene_frame(tmp_path):
    run = cli(tmp_path / "run", "--steps", "1")
    gif = animate.main(["--ckpt", run["checkpoint"], "--out", str(tmp_path / "new" / "scene.gif")])   # made
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 4          # the tiny toy world's scenes: 4 frames
        first = im.convert("RGB").tobytes()
        im.seek(3)
        assert im.convert("RGB").tobytes() != first              # the frames differ (the ego moves)
    with Image.open(animate.main(["--ckpt", run["checkpoint"], "--out", str(tmp_path / "two.gif"),
                                  "--frames", "2"])) as im:
        assert im.n_frames == 2
    with pytest.raises(SystemExit, match="--scene 9: the val split has scenes 0 .. 0"):
        animate.main(["--ckpt", run["checkpoint"], "--out", str(tmp_path / "x.gif"), "--scene", "9"])
