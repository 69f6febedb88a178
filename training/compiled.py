"""train.compile=on: torch.compile of the image backbone, the part whose shapes stay fixed.

The backbone (ResNet + FPN) sees images of one size at every step. The BEV encoder does not (how many
cells a camera sees, and so its attention's length, changes every frame, and Inductor failed on that
dynamic shape); the decoder's sparse experts split their tokens by a data-dependent count, and its
compiled layers ran slower than eager ones, as did the fusion and the segmentation head. The
backbone is compiled in place (nn.Module.compile), so the parameter names, the checkpoints and the
numbers stay those of the eager model, within float32 rounding. Compilation happens at its first
call, so the first step of a run is the slow one; the progress line says how long it took.
docs/benchmarks.md ("The training step") has the compile time and what it saves; it is off in every
preset, as it does not pay on the toy model on a CPU.

On the CPU Inductor builds C++, so a machine without a C++ compiler runs eagerly, with a message.
"""
from __future__ import annotations

import shutil

from torch import nn

COMPILED_PARTS = ("backbone",)        # the model's attributes that compile_parts compiles


def cpp_compiler() -> str | None:
    """The C++ compiler Inductor would call for CPU code (its config's cpp.cxx, else c++, g++, clang++),
    or None."""
    from torch._inductor import config
    named = config.cpp.cxx[0] if isinstance(config.cpp.cxx, tuple) else config.cpp.cxx
    return next((c for c in (named, "c++", "g++", "clang++") if c and shutil.which(c)), None)


def compile_parts(model: nn.Module, device_type: str, log=print) -> list[str]:
    """Compile COMPILED_PARTS of the model in place; returns the names compiled (none without a C++
    compiler on a CPU run: then log says so and the model stays eager)."""
    if device_type == "cpu" and cpp_compiler() is None:
        log("train.compile=on: no C++ compiler (c++, g++ or clang++) was found, which torch.compile needs "
            "on the CPU; training eagerly (install g++ to compile)")
        return []
    names = [n for n in COMPILED_PARTS if getattr(model, n, None) is not None]
    for n in names:
        getattr(model, n).compile()
    return names
