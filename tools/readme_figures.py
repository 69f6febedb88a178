"""The README's pictures, made from the shipped model and a quick start, each recorded with the
command and the commit that made it.

    python eval.py --ckpt checkpoints/toy.pt --out runs/shipped
    python -m tools.animate --ckpt checkpoints/toy.pt --out runs/shipped/scene.gif
    python -m tools.readme_figures --shipped runs/shipped --quick runs/toy --curve checkpoints/curve.jsonl \\
        --out docs/figures

Writes into --out: `toy_frame.png` (a toy validation frame with its ground truth: the six cameras
and the BEV, as `python -m tools.toy_data --preview` draws it), `shipped_prediction.png` and
`quick_prediction.png` (the same validation frame predicted by the shipped model and by the quick
start, beside the ground truth: eval.py's frame figure), `scene.gif` (the shipped model over a val
scene, tools.animate), `routing.png` (the paper's Fig. 4 of the shipped model's router),
`learning_curve.png` (the shipped model's training, stage after stage: tools.ship's curve.jsonl)
and `figures.md` (what made each picture: this command, the commit, the runs).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from config import make_config
from datasets import make_dataset
from figures import plot_frame_truth, plot_learning_curves


def first_frame_figure(evaluated: Path) -> Path:
    """The first of an evaluation's frame figures (eval.py draws the same frames for every model)."""
    found = sorted(evaluated.glob("frame_*.png"))
    if not found:
        raise FileNotFoundError(f"{evaluated}: no frame figure; evaluate the model with eval.py first")
    return found[0]


def commit() -> str:
    """The repository's commit (and whether the tree has changes), for the record."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + (" with local changes" if dirty else "")


def main(argv=None) -> list[Path]:
    p = argparse.ArgumentParser(prog="python -m tools.readme_figures", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shipped", required=True, type=Path,
                   help="eval.py's output folder of the shipped model (frames, routing.png, scene.gif)")
    p.add_argument("--quick", required=True, type=Path, help="a quick start's run folder (evaluated)")
    p.add_argument("--curve", required=True, type=Path, help="the shipped model's curve.jsonl (tools.ship)")
    p.add_argument("--out", required=True, type=Path, help="folder of the pictures")
    args = p.parse_args(argv)
    try:
        frames = {"shipped": first_frame_figure(args.shipped),
                  "quick": first_frame_figure(args.quick / "eval")}
        copied = {name: args.shipped / name for name in ("routing.png", "scene.gif")}
        missing = [str(path) for path in (*copied.values(), args.curve) if not path.is_file()]
        if missing:
            raise FileNotFoundError(f"missing {missing} (eval.py draws routing.png, tools.animate scene.gif, "
                                    f"tools.ship curve.jsonl)")
    except FileNotFoundError as e:
        p.error(str(e))
    made_at = commit()                           # before the pictures below change the tree
    args.out.mkdir(parents=True, exist_ok=True)
    scene, index = frames["quick"].stem.removeprefix("frame_").rsplit("_", 1)
    run = make_config("toy")                                           # the toy world the models evaluate on
    source = make_dataset(run, "val").source
    written = [Path(plot_frame_truth(source.frame(scene, int(index)), run.model.roi, run.model.seg_shape,
                                     str(args.out / "toy_frame.png"), run.toy.cameras))]
    for name, path in frames.items():
        written.append(Path(shutil.copyfile(path, args.out / f"{name}_prediction.png")))
    for name, path in copied.items():
        written.append(Path(shutil.copyfile(path, args.out / name)))
    plot_learning_curves({"": args.curve}, args.out / "learning_curve.png")
    written.append(args.out / "learning_curve.png")
    shipped = json.loads((args.shipped / "metrics.json").read_text())
    quick = json.loads((args.quick / "eval" / "metrics.json").read_text())["mAP"]   # beside its frames
    cfg = json.loads((args.quick / "config.json").read_text())
    lines = ["# The README's pictures", "", f"Made at commit {made_at} by", "",
             "    python -m tools.readme_figures " + " ".join(argv if argv is not None else sys.argv[1:]), "",
             f"from the validation frame {scene} {index} (toy world):", "",
             f"- shipped: `{args.shipped}`, the evaluation of `{shipped['checkpoint']}` (step "
             f"{shipped['step']}), mAP {shipped['mAP']:.3f} on {shipped['num_frames']} val frames",
             f"- quick: `{args.quick}`, preset {cfg['preset']}, stages {cfg['train']['stages']!r}, "
             f"init {cfg['train']['init'] or 'none'!r}, mAP {quick:.3f} on the val scenes",
             f"- learning curve: `{args.curve}`"]
    (args.out / "figures.md").write_text("\n".join(lines) + "\n")
    written.append(args.out / "figures.md")
    for path in written:
        print(f"wrote {path}")
    return written


if __name__ == "__main__":
    main()
