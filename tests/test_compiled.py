"""train.compile (training/compiled.py): a compiled run trains as the eager one does, and a machine
without a C++ compiler trains eagerly, saying so; the heap settings of training/memory.py."""
import ctypes.util
import platform
import subprocess
import sys

import pytest
import torch
from conftest import REPO, cli

from training import compiled

torch.set_num_threads(1)


@pytest.mark.slow
def test_a_compiled_run_gives_the_eager_loss(tmp_path, capsys):
    eager = cli(tmp_path / "eager", "--steps", "2")
    on = cli(tmp_path / "on", "--steps", "2", sets=["train.compile=on"])
    printed = capsys.readouterr().out
    assert "train.compile=on: step 1 took" in printed and "compilation included" in printed
    assert on["loss"] == pytest.approx(eager["loss"], rel=1e-4)


def test_without_a_cpp_compiler_the_run_is_eager_with_a_message(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(compiled, "cpp_compiler", lambda: None)
    eager = cli(tmp_path / "eager", "--steps", "2")
    fallback = cli(tmp_path / "off", "--steps", "2", sets=["train.compile=on"])
    assert "no C++ compiler" in capsys.readouterr().out
    assert fallback["loss"] == eager["loss"]                          # the eager path, bit for bit


def test_a_bad_compile_setting_is_named():
    from config import make_config
    with pytest.raises(ValueError, match="TrainConfig.compile must be off or on"):
        make_config("toy", ["train.compile=yes"])


FAULTS = """
import resource, sys, torch
sys.path.insert(0, {repo!r})
from training.memory import keep_freed_memory
if {keep}:
    assert keep_freed_memory()
torch.set_num_threads(1)
from tools.bench_train import Variant, batches
v = Variant("toy", [], "toy")
data = batches(v, 2)
num_pos = torch.full((v.clip_len,), 3.0)
for i in range(3):
    v.step(data[i % 2], num_pos)
for i in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    v.step(data[i % 2], num_pos)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.slow
@pytest.mark.skipif(platform.system() != "Linux" or "libc.so" not in str(ctypes.util.find_library("c")),
                    reason="glibc's mallopt")
def test_with_the_heap_settings_a_training_step_does_not_fault_its_memory_in_again():
    """The kernel's count of minor page faults in each of 8 toy training steps after 3: thousands in
    every step under glibc's defaults (freed blocks go back to the kernel), none in most once
    keep_freed_memory keeps them in the heap. The fewest of a step, since faults only add up: a
    step now and then grows the heap once (up to ~5,000 faults), and other processes can make the
    kernel move this one's pages (seen beside the suite's other tests), whatever the settings."""
    def fewest_faults(keep: bool) -> int:
        code = FAULTS.format(repo=str(REPO), keep=keep)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        return min(int(n) for n in out.stdout.split())
    assert fewest_faults(False) > 2000
    assert fewest_faults(True) < 200
