"""Where a training step's time goes: its FLOPs, its CPU time forward and backward per component,
the aten calls, the attained GFLOP/s against a matrix product timed in the same process, and the
top operators by self time.

    python -m tools.profile_step                                  # the toy preset's joint step
    python -m tools.profile_step --stages maptracker --stage 2    # stage 2 of MapTracker's plan
    python -m tools.profile_step --depth 2 --top 30               # finer components, more operators

The step is tools.bench_train's (train.clip_loss forward, backward, gradient clipping, AdamW) on the
preset's batch, one thread. Components are the model's modules at --depth (1: backbone, encoder,
fusion, seg_head, decoder, slice_head); "model" is the model's own code between them, "losses" the
matching and Eq. 11 outside the model, "optimizer" the clipping and the AdamW step. Forward time is
that of each component's calls (forward hooks open a profiler scope); backward time is that of the
autograd nodes its forward created (matched by the profiler's sequence numbers). The profiler slows
every operator a little, so the per-component times add up to more than the unprofiled step; the
step's time, its GFLOP/s and the ratio to the matrix product are measured without it.
"""
from __future__ import annotations

import argparse
import collections
import resource
import time

import torch
from torch.autograd.profiler import record_function
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from tools.bench_train import Variant, batches
from training.memory import keep_freed_memory

SCOPE = "component::"


def matmul_rate(seconds: float = 2.0, n: int = 512) -> float:
    """FLOP/s of an n x n float32 matrix product on this process's threads (CPU time)."""
    x, y = torch.randn(n, n), torch.randn(n, n)
    x @ y
    t, count = time.process_time(), 0
    while time.process_time() - t < seconds:
        x @ y
        count += 1
    return 2 * n ** 3 * count / (time.process_time() - t)


def components(model: torch.nn.Module, depth: int) -> dict[str, torch.nn.Module]:
    """The model's modules down to `depth` levels, by dotted name. An operator belongs to the
    innermost of them that it runs in, so each one's figures are its own code's, without those of
    the components inside it."""
    return {name: mod for name, mod in model.named_modules() if name and len(name.split(".")) <= depth}


def add_scopes(model: torch.nn.Module, parts: dict[str, torch.nn.Module]) -> list:
    """A profiler scope around every call of the model and of each component (forward hooks)."""
    handles, open_scopes = [], collections.defaultdict(list)
    for name, mod in {"model": model, **parts}.items():
        def enter(m, args, name=name):
            scope = record_function(SCOPE + name)
            scope.__enter__()
            open_scopes[name].append(scope)

        def leave(m, args, out, name=name):
            open_scopes[name].pop().__exit__(None, None, None)
        handles += [mod.register_forward_pre_hook(enter), mod.register_forward_hook(leave)]
    return handles


def attribute(events) -> tuple[dict, dict, dict]:
    """Forward and backward CPU microseconds and aten calls (forward + backward) per component from
    the profiler's events. An operator
    belongs to its innermost scope; a backward node to the scope of the forward operator with its
    sequence number; forward work outside the model is "losses", the optimizer's is "optimizer"."""
    def scope_of(e):
        while e is not None and not e.name.startswith(SCOPE):
            e = e.cpu_parent
        return e.name[len(SCOPE):] if e is not None else None

    fwd, bwd, calls, seq = collections.Counter(), collections.Counter(), collections.Counter(), {}
    for e in events:
        top = e.cpu_parent is None or e.cpu_parent.name.startswith(SCOPE)   # not inside another operator
        if e.name.startswith("autograd::engine::evaluate_function"):
            continue
        if e.name.startswith("Optimizer.") or e.name == "clip_grad_norm":
            fwd["optimizer"] += e.cpu_time_total
            continue
        owner = scope_of(e)
        if e.sequence_nr >= 0 and not e.name.startswith(SCOPE):
            seq.setdefault(e.sequence_nr, owner or "losses")
        if top and not e.name.startswith(SCOPE) and owner != "optimizer" and _in_forward(e):
            fwd[owner or "losses"] += e.cpu_time_total
    for e in events:
        if e.name.startswith("autograd::engine::evaluate_function"):
            owner = seq.get(e.sequence_nr, "losses")
            bwd[owner] += e.cpu_time_total
            calls[owner] += _aten_calls(e)
        elif e.cpu_parent is None and not e.name.startswith(("phase::", "Optimizer.", "clip_grad_norm")):
            calls.update(_forward_calls(e, scope_of))
    return fwd, bwd, calls


def _aten_calls(e) -> int:
    """aten operators called inside an event, itself included."""
    return e.name.startswith("aten::") + sum(_aten_calls(c) for c in e.cpu_children)


def _forward_calls(e, scope_of) -> collections.Counter:
    """aten calls under a top-level forward event, by the scope each is called in."""
    out, todo = collections.Counter(), [e]
    while todo:
        x = todo.pop()
        if x.name.startswith("aten::"):
            out[scope_of(x) or "losses"] += 1
        todo += x.cpu_children
    return out


def _in_forward(e) -> bool:
    """An operator called by the forward pass (not by the backward engine or the optimizer)."""
    while e is not None:
        if e.name.startswith(("autograd::engine", "Optimizer.", "clip_grad_norm", "phase::backward")):
            return False
        e = e.cpu_parent
    return True


def step_loss(v: Variant, batch, num_pos: torch.Tensor) -> torch.Tensor:
    """The forward of a variant's step: train.clip_loss on one batch (num_pos (T,))."""
    from train import clip_loss
    return clip_loss(v.model, batch, num_pos, v.cfg.loss, v.stage)[0]


def profiled_step(v: Variant, batch, num_pos: torch.Tensor) -> None:
    """Variant.step with the backward and the optimizer's part marked for the profiler."""
    v.optimizer.zero_grad(set_to_none=True)
    loss = step_loss(v, batch, num_pos)
    with record_function("phase::backward"):
        loss.backward()
    params = [p for g in v.optimizer.param_groups for p in g["params"]]
    with record_function("clip_grad_norm"):
        torch.nn.utils.clip_grad_norm_(params, v.cfg.train.grad_clip)
    v.optimizer.step()


def flops(v: Variant, batch, num_pos: torch.Tensor, parts: dict) -> tuple[float, dict[str, float]]:
    """(FLOPs of a whole step, forward FLOPs per component) by torch.utils.flop_counter."""
    counter = FlopCounterMode(display=False)
    with counter:
        step_loss(v, batch, num_pos)
    per = counter.get_flop_counts()
    root = type(v.model).__name__
    inclusive = {name: sum(per.get(f"{root}.{name}" if name else root, {}).values()) for name in ["", *parts]}
    fwd = dict(inclusive)
    for name in parts:                             # each component's own: less the components inside it
        if name in per_name(per, root):
            up = name.rpartition(".")[0]
            while up and up not in per_name(per, root):   # containers that are never called
                up = up.rpartition(".")[0]
            fwd[up] -= inclusive[name]
    fwd["model"] = fwd.pop("")
    fwd["losses"] = sum(per.get("Global", {}).values()) - inclusive[""]
    counter = FlopCounterMode(display=False)
    with counter:
        step_loss(v, batch, num_pos).backward()
    v.optimizer.zero_grad(set_to_none=True)
    return counter.get_total_flops(), fwd


def per_name(per: dict, root: str) -> set[str]:
    """The dotted component names that FlopCounterMode saw called."""
    return {k[len(root) + 1:] for k in per if k.startswith(root + ".")}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="toy", help="configuration preset (default toy)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a field (repeatable), as train.py's --set")
    p.add_argument("--stages", metavar="PLAN", default=None, help="the stage plan (default: the preset's)")
    p.add_argument("--stage", type=int, default=1, help="which stage of the plan, 1-based (default 1)")
    p.add_argument("--depth", type=int, default=1, help="module depth of the components (default 1)")
    p.add_argument("--steps", type=int, default=6, help="timed steps after two warm-up steps (default 6)")
    p.add_argument("--top", type=int, default=20, help="operators listed by self time (default 20)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    if min(args.stage, args.depth, args.steps, args.threads) < 1 or args.top < 0:
        p.error("--stage, --depth, --steps and --threads must be >= 1, --top >= 0")
    torch.set_num_threads(args.threads)
    keep_freed_memory()                      # as train.py does
    sets = args.sets + ([f"train.stages={args.stages}"] if args.stages else [])
    try:
        v = Variant("profile", sets, args.preset, args.stage - 1)
    except (ValueError, IndexError) as e:
        p.error(f"{e}" if isinstance(e, ValueError) else f"--stage {args.stage}: the plan has fewer stages")
    data = batches(v, 2)
    num_pos = torch.full((v.clip_len,), float(data[0].gt_mask.sum(-1).float().mean()))
    parts = components(v.model, args.depth)
    for k in range(2):
        v.step(data[k % 2], num_pos)
    t, faults = time.process_time(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for k in range(args.steps):
        v.step(data[k % 2], num_pos)
    step = (time.process_time() - t) / args.steps
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / args.steps
    total, fwd_flops = flops(v, data[0], num_pos, parts)
    peak = matmul_rate()
    handles = add_scopes(v.model, parts)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        profiled_step(v, data[1], num_pos)
    for h in handles:
        h.remove()
    fwd, bwd, per_calls = attribute(prof.events())
    table = prof.key_averages()
    calls = sum(e.count for e in table if e.key.startswith("aten::"))
    print(f"{args.preset}, stage {args.stage} ({v.stage.name}): {v.batch} clips x {v.clip_len} frames per "
          f"step, {args.threads} thread(s), torch {torch.__version__}")
    print(f"step: {total / 1e9:.2f} GFLOP (forward + backward) in {step:.3f} CPU-s = "
          f"{total / step / 1e9:.1f} GFLOP/s; a 512 x 512 float32 matmul: {peak / 1e9:.1f} GFLOP/s; "
          f"ratio {total / step / peak:.2f}; {calls} aten calls; {faults:.0f} page faults")
    print_components(fwd, bwd, per_calls, fwd_flops)
    if args.top:
        print("\n" + table.table(sort_by="self_cpu_time_total", row_limit=args.top, max_name_column_width=40))
    return {"flops": total, "step_s": step, "matmul": peak, "calls": calls, "faults": faults,
            "forward_us": dict(fwd), "backward_us": dict(bwd), "forward_flops": fwd_flops}


def print_components(fwd: dict, bwd: dict, calls: dict, fwd_flops: dict) -> None:
    """The per-component table, largest first."""
    print("\nper component (ms under the profiler; forward GFLOP and GFLOP/s):")
    print(f"{'component':24s} {'forward':>9s} {'backward':>9s} {'share':>6s} {'GFLOP':>7s} {'GFLOP/s':>8s} "
          f"{'aten calls':>10s}")
    spent = sum(fwd.values()) + sum(bwd.values())
    for n in sorted(set(fwd) | set(bwd), key=lambda n: -(fwd[n] + bwd[n])):
        f, b, g = fwd[n] / 1e3, bwd[n] / 1e3, fwd_flops.get(n, 0.0) / 1e9
        rate = f"{g / (f / 1e3):8.1f}" if g and f else f"{'':8s}"
        print(f"{n:24s} {f:9.1f} {b:9.1f} {100 * (f + b) * 1e3 / spent:5.1f}% {g:7.3f} {rate} {calls[n]:10d}")
    print(f"{'all':24s} {sum(fwd.values()) / 1e3:9.1f} {sum(bwd.values()) / 1e3:9.1f}")


if __name__ == "__main__":
    main()
