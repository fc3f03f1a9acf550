"""End-to-end labelling speed: the CLI as a user runs it, and where its time goes (prints only).

Sessions: synthetic right-index tap sessions with views and masks (``autolabel.synth``), a
short and a long one. The end-to-end figure is the *marginal* rate of ``autolabel label``
run as a subprocess: ``(n_long − n_short) / (t_long − t_short)``, so start-up, the JAX
import and compilation cancel (the compilation cache is warmed by one run first). With
``--baseline DIR`` the same CLI of another checkout (e.g. ``git worktree add DIR <rev>``)
is timed in the same run, on the same sessions, with the same ``--jobs`` values.

The per-stage table comes from :func:`autolabel.label.label_sessions` in this process
(``LabelReport.stage_seconds``), on the long session after a warm-up on the short one:
ms per frame in each stage.

    python benchmarks/bench_label.py [--short 64] [--long 330] [--baseline DIR] [--jobs default,1] [--repeat 1]
                                      [--noise | --raw SCENE] [--fit-cost]

With ``--raw SCENE`` the sessions are raw frames (:func:`autolabel.synth.make_raw_session`,
e.g. ``desk``: a wooden desk, the rest of the hand, a shadow), which the CLI cuts into views
and segments with the built-in segmenter, as a user's raw capture is labelled.

Measured (2026-12-16, 2-core CPU, ``--short 64 --long 256``): 7.58 frames/s marginal with the
CLI's default (two workers, the session split between them), 4.41 with ``--jobs 1``; in this
process, one worker, 5.4 frames/s: fit 132 ms a frame (71 %), tips 31, targets 9, measure 7,
masks 5, write 1.5. (With a 16-frame short session, which one worker labels alone, the
default had looked slower than ``--jobs 1``, 3.8 against 5.1: the second worker's start-up
was in the difference.) A later run with ``--baseline`` (43647a6, before the tips stage
worked on the mask's bounding box): 8.28 → 10.14 frames/s with the defaults (1.22×), 7.53
with ``--jobs 1``; fit 90 ms a frame, tips 16. This machine's speed varied by ±15 % between
runs that day: compare rows of one run only. Since then ``--repeat`` interleaves the rows
round by round; single rounds still scatter by ±25 % (``--short 64 --long 192 --repeat 3``,
against 43647a6 again, after ``faces_per_tile`` 48 → 40): medians 6.73 → 7.32 frames/s with
the defaults (1.09×; rounds 6.65–8.99 and 6.14–10.42), 4.63 with ``--jobs 1``; in this
process fit 124 ms a frame (72 %), tips 24, targets 10, measure 6, masks 5, write 1.8.
After contour tiles (``SilhouetteSettings.contour_tiles``), against f29f9bf with the same
``--jobs`` values (``--repeat 2``): 9.01 → 10.36 frames/s with the defaults (1.15×; rounds
7.74–10.27 and 9.82–10.90), 6.89 → 6.77 with ``--jobs 1`` (rounds 6.20–7.59 and 6.65–6.89,
no gain shown); in this process fit 91 ms a frame (65 %), tips 26, targets 11, masks 6,
measure 4, write 1.6. Labelling a 128-frame session in one process, alternating the two
checkouts twice, the fit stage took 115–118 ms a frame before and 87–100 after. Until
2026-12-16 the start poses' scoring (``autolabel.init``, dispatched asynchronously) was
counted in the fit stage; the ``targets`` stage now waits for it: on that 128-frame session,
targets 33–36 ms a frame and fit 48–52 (before: 8 and 74–79), tips 18, masks 4, measure 4.
With that and one more start hypothesis (``InitSettings.typical_axis``), against 472a9b0
(``--repeat 2``, defaults): 11.37 → 10.79 frames/s (0.95×; rounds 11.33–11.41 and 10.65–10.93).
With the start hypotheses scored in the fit only where a warm start is in doubt
(``TrackingSettings.rescore_margin``) and each view's targets built on the part of the view
that holds the mask, against f8ce058 (``--repeat 2``, defaults): 11.90 → 15.33 frames/s
(1.29×; rounds 11.72–12.09 and 14.84–15.83); in this process fit 57.5 ms a frame (65 %),
tips 18.9, masks 4.4, measure 3.4, targets 2.8, write 1.3. Without a baseline
(``--jobs default,1``): 15.38 frames/s with the defaults, 7.93 with ``--jobs 1``.
On 2026-12-17 the same kind of machine ran about 3.4× slower (a pure-Python loop 2.9 s
where it had taken well under 1 s): with the tips stage's cleaning and crossings done once
for both θ passes, against a63314d (``--short 64 --long 256 --repeat 2``, defaults), 5.51 →
5.28 frames/s (0.96×; rounds 5.39–5.64 and 4.81–5.76: no change shown end to end); in this
process fit 170 ms a frame (65 %), tips 53 (77–80 before, the same day), masks 13,
targets 11, measure 9, write 4.
On 2026-12-24 (a fast day: a pure-Python loop 1.2–1.5 s), against c78ed7b with
``--repeat 2``, while the ``scaled-gn`` solver was briefly the default: 23.14 → 24.79
frames/s (1.07×) with the defaults and 15.24 → 15.28 with ``--jobs 1`` on clean masks;
with ``--noise`` 17.81 → 17.58 and 11.64 → 11.18, then 16.98 → 16.45 and 14.04 → 13.80
(rounds scattered by up to ±12 %: no change shown, while the fit stage in this process went
68–74 → 58–59 ms a frame on the same noisy session, both without a disk cache). The
rows of one checkout share a cache, so ``--jobs 1`` loaded the one-core executables of
the default's workers until the cache kept a folder per core count
(:mod:`autolabel.cache`): timed directly, ``autolabel label --jobs 1`` on a 192-frame
noisy session after a default run took 27.7–28.3 s with c78ed7b, 21.8 s with this code
(its first run, 28.1 s, compiled its own).
Frames that the front end's evidence already rejects left unfitted
(``LabelSettings.fit_refused`` off), against 2dbeed5 (``--raw desk --short 64 --long 192
--repeat 2``): 13.96 → 11.59 frames/s with the defaults and 11.27 → 14.38 with ``--jobs 1``,
rounds 10.08–17.84 and 9.25–18.75: the marginal rate of raw sessions, whose preprocessing and
segmentation add to the scatter, says nothing at this size. In one process instead
(``label_sessions``, ``jobs=1``), the 16 sessions of ``bench_raw.py --seed 13`` with its
learned segmenter, the two checkouts alternating twice: fit 86.0 and 114.5 → 61.5 and 78.5 ms
a frame (0.69–0.72×), 7.09 and 5.33 → 8.36 and 6.50 frames/s overall (1.18–1.22×); masks
(the network) 32–43 ms, tips 14–21.

With each tile's faces chosen by a bisected threshold instead of ``jax.lax.top_k``
(2026-12-25, an unsteady machine), against dd0dd28 (``--short 64 --long 256 --repeat 3``):
15.95 → 14.01 frames/s, but single rounds spread over 9.0–30.3 frames/s: no end-to-end
figure of that day is firm. Labelling a 160-frame session in one process with ``--jobs 1``,
alternating the checkouts twice, the fit stage took 71.0 and 85.8 → 56.8 and 68.1 ms a frame
(0.80×; 9.58 and 7.61 → 11.26 and 9.40 frames/s overall; tips 18–26 ms, masks 5–7). A
later run, the machine quieter (4bb202a against dd0dd28, ``--repeat 3``): 14.66 → 16.89
frames/s (1.15×; rounds 12.4–18.4 and 14.0–38.3); on raw frames of the flat scene (``--raw
flat --repeat 2``) 33.38 → 26.87, rounds 11.4–55.3 and 13.7–40.1: still no firm figure.

Where the fit stage's time goes (2026-12-25, e439956, a 160-frame session with masks,
``autolabel.track.fit_frames`` in one process, warm): fit 50–57 ms a frame for 6.0 solver
steps a frame, each step one Jacobian of the residuals (6.64 ms a frame for both views, under
``lax.map``; the residuals alone 2.50), so the steps take ~40 ms and the losses of the
tracked start and of the first start hypothesis, evaluated before every solve, ~5. Never
rescoring the hypotheses after a usable fit (``rescore_margin=1e9``) changed nothing
measurable (fit 57.3 and 50.1 against 52.2 and 54.3 ms). Tips 19–22 ms a frame: starting
``detect_tips``' second pass from the first pass's tip took 17.3 against 19.1 ms but moved
one rear tip of 320 by 5.3 px (1.6 → 3.9 px from the truth), so it was not taken.

The floor of that (2026-12-25, 2d141bf and after, a 96-frame session with masks, the method of
``--fit-cost``: ``fit_frames`` warm, the solver's step limit varied): ``max_steps`` 1 / 2 / 3
/ 15 gave 1.14 / 2.17 / 3.25 / 6.06 solver evaluations a fitted frame (the first evaluates the
start: 5 updates by default) and 17.8 / 21.1 / 33.9 / 57.2 ms a frame; the line through them,
**8.4 ms per evaluation** (residuals and Jacobian of both views) and 6.1 ms a frame besides.
The fit alone at 100 frames/s would need 10 ms a frame: one evaluation and a bit, on this
CPU. Lanes do not help on it (the same session, ``lanes`` 2 and 4: the fit 1.6× and 1.7×
slower; under ``vmap`` the skipped branches run). End to end the same day, ``--short 64
--long 256 --repeat 3``: 15.63 frames/s with the defaults (rounds 15.41–22.06; a single
round had given 30.5, its short run slow), 10.70 with ``--jobs 1``; in this process fit 59.0
ms a frame (65 %), tips 18.1, masks 5.4, targets 3.3, measure 2.7, write 1.7.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from autolabel import synth
from autolabel._progress import StageTimes
from autolabel.cache import usable_cores
from autolabel.label import LabelSettings, RunSettings, label_sessions
from autolabel.meshes import builtin
from autolabel.session import MaskSource, open_session
from autolabel.track import fit_frames

TARGET_FPS = 50.0


def cli_seconds(session: Path, out: Path, pythonpath: str | None, cache: Path, lanes: int,
                jobs: int | None = None) -> float:
    """Wall-clock seconds of one ``autolabel label`` subprocess (its output removed first)."""
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"), "AUTOLABEL_CACHE": str(cache)}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, "-m", "autolabel.cli", "label", str(session), "--out", str(out), "--quiet"]
    if lanes != 1:
        cmd += ["--lanes", str(lanes)]
    if jobs is not None:
        cmd += ["--jobs", str(jobs)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return seconds


def warm(short: Path, tmp: Path, pythonpath: str | None, lanes: int = 1, jobs: int | None = None) -> Path:
    """Run the CLI once so that its compilations are in its cache; return that cache."""
    cache = tmp / f"cache-{abs(hash(pythonpath))}"
    cli_seconds(short, tmp / "warm.parquet", pythonpath, cache, lanes, jobs)
    return cache


def marginal(short: Path, long: Path, n_short: int, n_long: int, tmp: Path, pythonpath: str | None,
             cache: Path, lanes: int = 1, jobs: int | None = None) -> tuple[float, float, float]:
    """``(frames/s, t_short, t_long)``: the marginal rate of one short and one long run."""
    t_short = cli_seconds(short, tmp / "short.parquet", pythonpath, cache, lanes, jobs)
    t_long = cli_seconds(long, tmp / "long.parquet", pythonpath, cache, lanes, jobs)
    return (n_long - n_short) / (t_long - t_short), t_short, t_long


def fit_cost(session: Path, settings: LabelSettings, limits=(1, 2, 3)) -> None:
    """Print the fit stage's ms a frame against the solver's step limit, and the line through them.

    Each limit's fit (:func:`autolabel.track.fit_frames`, the session's masks) is timed after a
    first, compiling call. The slope is the cost of one solver evaluation (the residuals and
    their Jacobian at one pose, both views), the intercept what a frame costs besides.
    """
    s = open_session(session)
    masks, problems = MaskSource(s, None).masks(s.stems)
    mesh, solver = builtin(s.digit), settings.fit.solver
    rows = []
    for limit in (*limits, solver.max_steps):
        fit = dataclasses.replace(settings.fit, solver=dataclasses.replace(solver, max_steps=limit))
        st = dataclasses.replace(settings, fit=fit)
        fit_frames(s, s.stems, masks, mesh, st, problems)
        times = StageTimes()
        out = fit_frames(s, s.stems, masks, mesh, st, problems, times=times)
        fitted = out.steps > 0
        rows.append((limit, float(out.steps[fitted].mean()), 1e3 * times.seconds["fit"] / len(s.stems)))
    evals, ms = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    per_eval, rest = np.polyfit(evals, ms, 1)
    print(f"\nthe fit against the solver's step limit ({len(s.stems)} frames, one process):")
    for limit, e, m in rows:
        print(f"  max_steps {limit:3d}: {e:5.2f} solver evaluations a fitted frame, fit {m:7.2f} ms/frame")
    print(f"  line: {per_eval:.2f} ms per evaluation + {rest:.2f} ms a frame besides; at the default's "
          f"{evals[-1]:.2f} evaluations, the fit alone {1e3 / ms[-1]:.1f} frames/s in one process")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=int, default=64, help="frames of the short session")
    ap.add_argument("--long", type=int, default=330, help="frames of the long session")
    ap.add_argument("--baseline", type=Path, help="another checkout whose CLI is timed too")
    ap.add_argument("--lanes", type=int, default=1)
    ap.add_argument("--jobs", default="default,1",
                    help="comma-separated --jobs values this checkout's CLI is timed with (default: its own default)")
    inputs = ap.add_mutually_exclusive_group()
    inputs.add_argument("--noise", action="store_true",
                        help="masks with a segmenter's kind of errors (synth.MaskNoise), as most users' masks have")
    inputs.add_argument("--raw", metavar="SCENE", choices=sorted(synth.SCENES),
                        help="raw sessions of this scene instead (synth.make_raw_session: frames only, no views "
                             "or masks), labelled as users label theirs: cut into views and segmented by the "
                             "built-in segmenter")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds; each times every row once, in turn, so that drifts of the machine's speed hit "
                         "all rows alike (the median is reported)")
    ap.add_argument("--fit-cost", action="store_true",
                    help="also time the fit against the solver's step limit (fit_cost): the cost of one solver "
                         "evaluation and of the rest of a frame")
    args = ap.parse_args(argv)
    jobs = [None if j == "default" else int(j) for j in args.jobs.split(",")]
    # A session is split between workers only in pieces of at least this many frames; a short session
    # with fewer workers than the long one would put the extra workers' start-up into the difference.
    split = 2 * LabelSettings().fit.tracking.restart_every
    workers = max(j or usable_cores() for j in jobs)  # the CLI's default: one worker per core
    if args.short < workers * split:
        print(f"note: --short {args.short} keeps fewer than {workers} workers busy (pieces of at least {split} "
              f"frames): the marginal rates of more workers then include their start-up; use --short "
              f"{workers * split} or more")
    tmp = Path(tempfile.mkdtemp(prefix="bench_label_"))
    t0 = time.perf_counter()
    noise = synth.MaskNoise() if args.noise else None
    if args.raw:
        short, long = (synth.make_raw_session(tmp / name, "right", "index", "tap", n, synth.SCENES[args.raw],
                                              seed=seed).path
                       for name, n, seed in (("short", args.short, 1), ("long", args.long, 2)))
        kind = f"raw frames of the {args.raw!r} scene"
    else:
        short = synth.make_session(tmp / "short", "right", "index", "tap", args.short, rgb=True, seed=1,
                                   noise=noise).path
        long = synth.make_session(tmp / "long", "right", "index", "tap", args.long, rgb=True, seed=2, noise=noise).path
        kind = f"views + {'noisy ' if noise else ''}masks"
    print(f"jax {jax.__version__} on {jax.devices()[0]}; sessions of {args.short} and {args.long} frames "
          f"({kind}) made in {time.perf_counter() - t0:.0f} s")

    rows = [(f"this checkout, --jobs {j or 'default'}", None, j) for j in jobs]
    if args.baseline:  # the baseline with the same --jobs values, first
        rows = [(f"baseline, --jobs {j or 'default'}", str(args.baseline.resolve()), j) for j in jobs] + rows
    caches = {name: warm(short, tmp, path, args.lanes, j) for name, path, j in rows}
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name, _, _ in rows}
    for _ in range(args.repeat):
        for name, path, j in rows:
            runs[name].append(marginal(short, long, args.short, args.long, tmp, path, caches[name], args.lanes, j))
    rates = {}
    for name, _, _ in rows:
        fps, ts, tl = (float(np.median(x)) for x in zip(*runs[name], strict=True))
        rates[name] = fps
        each = [r[0] for r in runs[name]]
        spread = f", {min(each):.2f}–{max(each):.2f} over {args.repeat} rounds" if args.repeat > 1 else ""
        print(f"{name:40s} marginal {fps:6.2f} frames/s  (short {ts:6.1f} s, long {tl:6.1f} s, end to end{spread})")
    if args.baseline:
        print(f"baseline: {args.baseline}")
        for (base, _, _), (name, _, j) in zip(rows[: len(jobs)], rows[len(jobs):], strict=True):
            print(f"--jobs {j or 'default'}: speed-up {rates[name] / rates[base]:.2f}× over the baseline")

    label_sessions([short], tmp / "api-warm.parquet", LabelSettings(), progress=False, run=RunSettings(args.lanes))
    rep = label_sessions([long], tmp / "api.parquet", LabelSettings(), progress=False, run=RunSettings(args.lanes))
    n = rep.frames
    print(f"\nper stage, {n} frames in this process ({n / rep.seconds:.2f} frames/s overall):")
    total = 0.0
    for stage, seconds in sorted(rep.stage_seconds.items(), key=lambda kv: -kv[1]):
        total += seconds
        print(f"  {stage:10s} {1e3 * seconds / n:8.2f} ms/frame  {100 * seconds / rep.seconds:5.1f} %")
    print(f"  {'(other)':10s} {1e3 * (rep.seconds - total) / n:8.2f} ms/frame")
    if args.fit_cost:
        fit_cost(long, LabelSettings())
    fps = max(rates[name] for name, path, _ in rows if path is None)
    verdict = "met" if fps >= TARGET_FPS else "NOT met"
    print(f"\nend to end {fps:.1f} frames/s against a target of {TARGET_FPS:.0f}: {verdict}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
