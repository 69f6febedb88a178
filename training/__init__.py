"""What train.py is built on, beside the model: the run's bookkeeping.

- `stages.py`: a training stage set up (what trains, its AdamW and schedule, its clips), and the
  upcycling lever's switch in the loop;
- `run.py`: a run's state, built fresh (from scratch or `--init` weights) or from a checkpoint;
- `checkpoint.py`: what a run saves (atomically) and how train.py --resume and eval.py read it
  back, weights files included; `weights.py`: weights files written, and `--init`;
- `data_order.py`: the resumable clip order of each stage; `signals.py`: Ctrl-C, SIGTERM, SIGHUP;
- `schedule.py`: the warm-up cosine schedule and the --minutes budget that fits it;
- `distributed.py`: the process group of torchrun (DDP);
- `progress.py`: the progress line and train.jsonl;
- `learning_curve.py`: --eval-every, the model evaluated while it trains;
- `memory.py`: glibc's heap kept between steps; `compiled.py`: train.compile.
"""
