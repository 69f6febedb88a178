"""tools/profile_step.py on the tiny model: a component's forward FLOPs equal the count worked out by
hand, the components' FLOPs add up to the forward's, and the times and calls are attributed."""
import torch
from conftest import TINY
from torch.utils.flop_counter import FlopCounterMode

from tools import profile_step

SETS = [a for s in TINY for a in ("--set", s)]


def test_the_profile_attributes_flops_time_and_calls_to_the_components(capsys):
    got = profile_step.main(["--steps", "1", "--depth", "2", "--top", "3", *SETS])
    out = capsys.readouterr().out
    # the class head, Linear(32 -> 3) on 2 samples x (4 track slots + 16 queries), in each of the
    # 2 decoder layers of each of the clip's 3 frames: 2 * M * K * N multiply-adds, no bias
    assert got["forward_flops"]["decoder.cls_head"] == 2 * (2 * 20) * 32 * 3 * 2 * 3
    v = profile_step.Variant("check", TINY, "toy")
    data = profile_step.batches(v, 1)
    counter = FlopCounterMode(display=False)
    with counter:
        profile_step.step_loss(v, data[0], torch.full((v.clip_len,), 1.0))
    assert sum(got["forward_flops"].values()) == counter.get_total_flops()
    assert got["flops"] > 2 * counter.get_total_flops()                   # the backward costs about twice
    for part in ("backbone.resnet", "encoder", "decoder", "losses", "optimizer"):
        assert got["forward_us"][part] > 0, part
    for part in ("backbone.resnet", "encoder", "decoder", "losses"):
        assert got["backward_us"][part] > 0, part
    assert 0 < got["step_s"] and 0 < got["matmul"] and got["calls"] > 1000
    assert "GFLOP (forward + backward)" in out and "decoder.cls_head" in out and "Self CPU" in out
