"""`python -m cpjax.train`: the whole pipeline in one command (cpjax.train.pipeline).

    python -m cpjax.train [--config cpu_tiny|gpu_small|paper] [--set section.field=value ...]
                          [--out runs/NAME] [--data DIR] [--resume] [--no-eval] [--video N]
                          [--coordinator HOST:PORT --num-processes N --process-id I]

Demos (generated and cached), training, validation on held-out demos, and an evaluation sweep
with the policy in the loop (see cpjax/train/pipeline.py).

Several hosts: run the same command on each with process 0's address as --coordinator, the
host count and each host's own id (cpjax.train.distributed); all their devices train one
data-parallel step and share the evaluation's environments, and process 0 writes the files.

Bad input (unknown preset, field, task or variant, malformed value, a missing or corrupt
dataset shard, a checkpoint from another config) prints one line naming it and exits 2; a
non-finite loss stops training with a diagnostic and exit 3, keeping the last good checkpoint.
"""

from __future__ import annotations

import argparse
import sys

import cpjax  # noqa: F401  (CPU XLA flags before JAX starts)
from cpjax import cli
from cpjax.train import pipeline


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpjax.train", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu_tiny", help="preset: cpu_tiny (default), gpu_small, paper")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override, e.g. train.steps=50")
    p.add_argument("--out", default=None, help="run directory (default runs/<config>)")
    p.add_argument("--data", default=None, help="demo dataset directory (generated there if absent)")
    p.add_argument("--cache", default="data", help="where generated demos, videos and pretrained GLCs are kept (default data)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation sweep")
    p.add_argument("--video", type=int, default=0, help="write this many evaluation rollouts a task as mp4")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="multi-host: process 0's address")
    p.add_argument("--num-processes", type=int, default=1, help="multi-host: how many processes (hosts)")
    p.add_argument("--process-id", type=int, default=0, help="multi-host: this process's id, 0..N-1")
    return cli.run(pipeline.run, p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
