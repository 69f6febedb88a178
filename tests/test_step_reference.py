"""The training step equals the step before its speed rewrites (tests/step_reference.py): on a fixed
batch of the toy preset and of a shrunk nuScenes preset, Eq. 11's terms, the last frame's outputs
and every parameter's gradient, each within a stated share of its size (float32 rounding)."""
import json

import pytest
from step_reference import CASES, REFERENCE, step

PARTS_RTOL = 1e-5     # Eq. 11's terms, relative
OUTPUT_RTOL = 1e-5    # an output's sum and random projection, relative to its sum of |x|
GRAD_RTOL = 1e-3      # a gradient's likewise: the backward's float32 rounding through ~40 layers


def close(got: list[float], want: list[float], rtol: float) -> bool:
    scale = max(abs(want[1]), 1e-12)
    return abs(got[1] - want[1]) <= rtol * scale and all(abs(g - w) <= rtol * scale
                                                         for g, w in zip(got[::2], want[::2], strict=True))


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_step_equals_the_reference_of_the_code_before_the_rewrites(case):
    want = json.loads(REFERENCE.read_text())["cases"][case]
    got = step(case)
    assert got["parts"] == pytest.approx(want["parts"], rel=PARTS_RTOL, abs=1e-9)
    for kind, rtol in (("outputs", OUTPUT_RTOL), ("grads", GRAD_RTOL)):
        assert set(got[kind]) == set(want[kind]), kind            # the same parameters get a gradient
        bad = [n for n in want[kind] if not close(got[kind][n], want[kind][n], rtol)]
        assert not bad, f"{kind} differ: {bad[:5]}"
