"""Labelling on several worker processes (``--jobs``): frames per second with 1, 2, ... jobs (prints only).

Sessions: ``--sessions`` synthetic right-index tap sessions with views and masks
(``autolabel.synth``), labelled by :func:`autolabel.label.label_sessions` in this process
with ``RunSettings(jobs=J)``. Each figure is a *marginal* rate: the sessions are labelled
at ``--short`` and at ``--long`` frames each, and the rate is the extra frames over the
extra seconds, so that spawning the workers, their JAX import and their compilation (from
the persistent cache, warmed by one run first) cancel. The total rate of the long run,
start-up included, is printed beside it. With fewer cores than jobs, or cores shared with
other work, the figures say so rather than measuring the scheduler.

    python benchmarks/bench_jobs.py [--sessions 2] [--short 8] [--long 24] [--jobs 1 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import jax

from autolabel import synth
from autolabel.label import LabelSettings, RunSettings, label_sessions


def seconds(paths: list[Path], out: Path, jobs: int) -> tuple[float, int]:
    """Wall-clock seconds of labelling ``paths`` into ``out`` with ``jobs`` workers, and the workers used."""
    t0 = time.perf_counter()
    rep = label_sessions(paths, out, LabelSettings(chunk=8), progress=False, run=RunSettings(jobs=jobs))
    return time.perf_counter() - t0, rep.workers


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sessions", type=int, default=2)
    p.add_argument("--short", type=int, default=8, help="frames per session of the short run")
    p.add_argument("--long", type=int, default=24, help="frames per session of the long run")
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_jobs-"))
    jax.config.update("jax_compilation_cache_dir", str(tmp / "jax-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    runs = {}
    for name, n in (("short", args.short), ("long", args.long)):
        runs[name] = [synth.make_session(tmp / f"{name}{k}", "right", "index", "tap", n, rgb=True, seed=k).path
                      for k in range(args.sessions)]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"{args.sessions} sessions of {args.short} and {args.long} frames, chunks of 8; {cores} cores, "
          f"JAX on {jax.default_backend()}")
    seconds(runs["short"], tmp / "warm.parquet", max(args.jobs))  # fill the compilation cache
    print(f"{'jobs':>4} {'workers':>7} {'short s':>8} {'long s':>8} {'marginal frames/s':>18} {'total frames/s':>15}")
    for jobs in args.jobs:
        t_short, _ = seconds(runs["short"], tmp / f"short-{jobs}.parquet", jobs)
        t_long, workers = seconds(runs["long"], tmp / f"long-{jobs}.parquet", jobs)
        extra = args.sessions * (args.long - args.short)
        print(f"{jobs:>4} {workers:>7} {t_short:>8.1f} {t_long:>8.1f} {extra / (t_long - t_short):>18.2f} "
              f"{args.sessions * args.long / t_long:>15.2f}")


if __name__ == "__main__":
    main()
