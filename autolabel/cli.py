"""``autolabel`` command line: parses arguments and calls the package; nothing else.

Errors in the input (an :class:`~autolabel.errors.AutolabelError`: a bad rig, a missing
file, an existing output; or the file system's own) print one line naming the file and exit
with status 1; usage errors exit with status 2 (argparse). Anything else is a bug and keeps
its traceback. Every command takes ``-q/--quiet`` (no progress bars or informational
messages), ``-v`` (``-vv``) or ``--log-level`` (what is logged, to stderr), before or after
the command's name; warnings are log records.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any


def _label_settings(args):
    """Return the run's settings: defaults (or --settings-from), then --config, then the options given."""
    from .config import resolve
    from .errors import SettingsError
    from .label import RunSettings

    for flag, value in (("--chunk", args.chunk), ("--lanes", args.lanes), ("--jobs", args.jobs)):
        if value is not None and value < 1:
            raise SettingsError(f"{flag} must be at least 1, got {value}")
    label: dict = {}
    if args.chunk is not None:
        label["chunk"] = args.chunk
    if args.solver is not None:
        label["fit"] = {"solver": {"method": args.solver}}
    if args.touch_weight is not None:
        label.setdefault("fit", {})["loss"] = {"touch_per_mm2": args.touch_weight}
    if args.max_touch_error is not None:
        label["quality"] = {"max_touch_error_mm": args.max_touch_error}
    if args.finger_scale == "estimate":
        label["finger_scale"] = {"estimate": True}
    elif args.finger_scale is not None:
        try:
            value = float(args.finger_scale)
        except ValueError:
            raise SettingsError(f"--finger-scale takes a number or 'estimate', got {args.finger_scale!r}") from None
        label["finger_scale"] = {"scale": value, "estimate": False}
    given = {"lanes": args.lanes, "jobs": args.jobs, "device": args.device}
    run: dict = {k: v for k, v in given.items() if v is not None}
    if args.ray is not None:
        run.update(backend="ray", address=args.ray or None)
    if args.continue_on_error:
        run["continue_on_error"] = True
    # On the command line, the default is a worker per core.
    return resolve(args.config, args.settings_from, label, run, RunSettings(jobs=None))


def cmd_label(args) -> int:
    """Run ``autolabel label``: label sessions into a dataset (or write the run's configuration)."""
    from .config import config_toml
    from .errors import SettingsError
    from .label import label_sessions
    from .meshes import load_mesh
    from .segment import BackgroundSkinSegmenter, load_segmenter

    if not args.print_config and not (args.sessions and args.out):
        args.parser.error("the following arguments are required: sessions, --out")  # exits with status 2
    settings, run = _label_settings(args)
    if args.print_config:
        sys.stdout.write(config_toml(settings, run))
        return 0
    mesh = None
    if args.mesh:
        if args.tip_vertex is None:
            raise SettingsError(f"{args.mesh}: --mesh needs --tip-vertex N (the index of the tip vertex)")
        mesh = load_mesh(args.mesh, args.tip_vertex)
    segmenter = (load_segmenter(args.segmenter, refine_px=args.refine_px, grow_above=args.grow_above) if args.segmenter
                 else BackgroundSkinSegmenter(refine_px=args.refine_px))
    rep = label_sessions(
        args.sessions, args.out, settings, mesh=mesh, hand=args.hand, digit=args.digit,
        resume=args.resume, segmenter=segmenter, progress=not args.quiet, run=run,
        session_ids=args.session_id, session_root=args.root,
    )
    workers = f" on {rep.workers} workers" if rep.workers > 1 else ""
    print(f"{rep.out}: {rep.frames} frames labelled ({rep.accepted} accepted), "
          f"{rep.skipped_chunks} chunks done before, {rep.seconds:.1f} s{workers}")
    for line in (rep.touches.line() if rep.touches else "", rep.scale_summary()):
        if line:
            print(line)
    if rep.failures:
        print(f"autolabel label: {len(rep.failures)} of {len(args.sessions)} sessions failed "
              f"({', '.join(rep.failures)}); the others are labelled:", file=sys.stderr)
        for name, error in rep.failures.items():
            print(f"  {name}: {error}", file=sys.stderr)
        return 1
    return 0


def _model_out(args) -> Path:
    """``--out`` of a command that writes a model file; an existing one only with ``--force``."""
    from .errors import SettingsError

    out = Path(args.out)
    if out.exists() and not args.force:
        raise SettingsError(f"{out}: exists already (use --force to overwrite it)")
    return out


def _train_settings(args, base=None):
    """Return ``base`` (default ``TrainSettings()``), with ``--steps`` and ``--group-norm`` where given."""
    import dataclasses

    from .segment import TrainSettings

    base = TrainSettings() if base is None else base
    if args.steps is not None:
        base = dataclasses.replace(base, steps=args.steps)
    if args.group_norm is not None:
        base = dataclasses.replace(base, network=dataclasses.replace(base.network, group_norm=args.group_norm))
    return base


def cmd_segment_train(args) -> int:
    """Run ``autolabel segment train``: train a segmenter on sessions' masks and write its model file."""
    from .segment import load_samples, save_segmenter, train_segmenter

    out, settings = _model_out(args), _train_settings(args)
    samples = load_samples(args.sessions, max_masks=args.max_masks)
    model, rep = train_segmenter(samples, settings, seed=args.seed, progress=not args.quiet)
    save_segmenter(model, out)
    views = ", ".join(f"{v} {iou:.3f}" for v, iou in rep.holdout_iou_by_view.items())
    held = (f"held-out IoU {rep.holdout_iou:.3f} over {rep.n_holdout - rep.holdout_empty} masks with a finger "
            f"({views}); {rep.holdout_empty_marked} of {rep.holdout_empty} empty ones marked" if rep.n_holdout
            else "no masks held out")
    print(f"wrote {out}: trained on {rep.n_train} masks in {rep.seconds:.1f} s; {held}")
    return 0


def cmd_segment_apply(args) -> int:
    """Run ``autolabel segment apply``: write a session's masks with a trained segmenter."""
    import time

    from .segment import load_segmenter, write_session_masks

    model = load_segmenter(args.model, refine_px=args.refine_px, grow_above=args.grow_above)
    t0 = time.perf_counter()
    written = write_session_masks(model, args.session, force=args.force)
    seconds = time.perf_counter() - t0
    n = sum(written.values())
    print(f"wrote {n} masks into {Path(args.session) / 'masks'} "
          f"({', '.join(f'{v} {k}' for v, k in written.items())}; {n / seconds:.1f} view images/s)")
    return 0


def _add_refine_px(parser) -> None:
    parser.add_argument("--refine-px", type=int, default=3, metavar="PX",
                        help="how far a model's mask outlines may move onto the view's edges, or the built-in "
                             "segmenter's grow (autolabel.segment.refine_boundary; 0: off; default 3)")
    parser.add_argument("--grow-above", type=float, default=0.3, metavar="P",
                        help="a model's masks take in the pixels of finger probability above P that touch those "
                             "above 0.5 (autolabel.segment.hysteresis_mask; 0.5: off; default 0.3)")


def cmd_segment_self_train(args) -> int:
    """Run ``autolabel segment self-train``: train a segmenter on the sessions' own good labels."""
    from .segment import load_samples, load_segmenter, save_segmenter
    from .selftrain import SelfTrainSettings, self_train

    out = _model_out(args)
    settings = SelfTrainSettings(rounds=args.rounds, min_iou=args.min_iou, train=_train_settings(args),
                                 tune=_train_settings(args, SelfTrainSettings().tune))
    start = load_segmenter(args.segmenter) if args.segmenter else None
    masks = load_samples(args.masks, max_masks=args.max_masks) if args.masks else ()
    work = Path(args.work) if args.work else out.with_name(out.stem + "-rounds")
    model, rounds = self_train(args.sessions, work, start, settings, seed=args.seed, progress=not args.quiet,
                               masks=masks)
    save_segmenter(model, out)
    for k, r in enumerate(rounds):
        how = "fine-tuned" if r.fine_tuned else "trained"
        print(f"round {k}: {r.accepted} of {r.frames} frames accepted; {how} on {r.samples} pseudo-masks "
              f"and {r.masks} true masks, held-out IoU {r.holdout_iou:.3f}, {r.seconds:.0f} s ({r.dataset})")
    print(f"wrote {out}")
    return 0


def cmd_demo(args) -> int:
    """Run ``autolabel demo``: label the built-in synthetic session and print its accuracy."""
    from .demo import run_demo

    rep = run_demo(args.out, n_frames=args.frames, noise=not args.clean, progress=not args.quiet)
    print(rep.summary())
    return 0


def cmd_synth(args) -> int:
    """Run ``autolabel synth``: write a synthetic session with ground truth."""
    from . import synth

    noise = synth.MaskNoise() if args.noise else None
    tr = synth.make_session(args.out, args.hand, args.digit, args.motion, args.frames, noise=noise,
                            seed=args.seed, rgb=not args.no_rgb, no_finger_frames=args.no_finger_frames,
                            finger_scale=args.finger_scale)
    print(f"{tr.path}: {len(tr.stems)} frames ({args.hand} {args.digit}, {args.motion}); ground truth in truth.npz")
    return 0


def cmd_preprocess(args) -> int:
    """Run ``autolabel preprocess``: cut the views out of a session's raw frames."""
    from ._progress import CountProgress
    from .preprocess import preprocess_session

    bar = CountProgress(f"preprocess {Path(args.session).name}", enabled=not args.quiet)
    try:
        rep = preprocess_session(args.session, args.rig, progress=bar)
    finally:
        bar.close()
    print(f"{args.session}: {len(rep.written)} frames written, {rep.skipped} already there, "
          f"{len(rep.failures)} unreadable")
    for f in rep.failures:
        print(f"  {f}", file=sys.stderr)
    return 0 if rep.ok else 1


def cmd_calibrate(args) -> int:
    """Run ``autolabel calibrate``: write ``rig.json``, or with ``--patterns`` the calibration patterns."""
    from .calibrate import calibrate_folder, generate_patterns

    if args.patterns:
        paths = generate_patterns(args.folder)
        print("\n".join(f"{k}: {v}" for k, v in paths.items()))
        return 0
    out = args.out or str(Path(args.folder) / "rig.json")
    _, report = calibrate_folder(args.folder, out)
    for view, r in report["views"].items():
        intr, extr = r["intrinsics"], r["extrinsics"]
        print(f"{view}: board reprojection RMS {intr['rms_px']:.3f} px over {intr['n_images_used']} images "
              f"(coverage {intr['coverage']:.0%}), screen markers RMS {extr['rms_px']:.3f} px "
              f"({extr['n_markers']} markers)")
        for warning in r["warnings"]:
            print(f"  warning: {warning}")
    print(f"wrote {out}")
    return 0


def cmd_export(args) -> int:
    """Run ``autolabel export``: write datasets as one npz, or as parquet (one file or shards)."""
    from .datasets import export_npz, export_parquet
    from .errors import SettingsError

    first = Path(args.dataset[0])
    if args.out is None and len(args.dataset) > 1:
        raise SettingsError("--out is needed to export several datasets as one")
    if args.format == "npz":
        if args.max_rows_per_file is not None:
            raise SettingsError("--max-rows-per-file shards parquet exports; an npz export is one file")
        out = export_npz(args.dataset, args.out or str(first.with_suffix(".npz")), image_size=args.image_size,
                         accepted_only=args.accepted_only, root=args.root)
    else:
        suffix = "-export" if args.max_rows_per_file is not None else "-export.parquet"
        out = export_parquet(args.dataset, args.out or str(first.with_name(first.stem + suffix)), images=args.images,
                             accepted_only=args.accepted_only, image_size=args.image_size,
                             max_rows_per_file=args.max_rows_per_file, root=args.root)
    print(f"wrote {out}")
    return 0


def cmd_inspect(args) -> int:
    """Run ``autolabel inspect``: write contact sheets, plots and an HTML page of a dataset's fits."""
    from .errors import SettingsError
    from .report import inspect_dataset

    mesh = None
    if args.mesh:
        from .meshes import load_mesh

        if args.tip_vertex is None:
            raise SettingsError(f"{args.mesh}: --mesh needs --tip-vertex N (the index of the tip vertex)")
        mesh = load_mesh(args.mesh, args.tip_vertex)
    frames = args.frames.split(",") if args.frames else None
    index = inspect_dataset(args.dataset, args.out, frames=frames, worst=args.worst, mesh=mesh)
    print(f"wrote {index}")
    return 0


def cmd_merge(args) -> int:
    """Run ``autolabel merge``: merge datasets into a new one."""
    from .datasets import merge_datasets

    rep = merge_datasets(args.datasets, args.out, session_root=args.root, resume=args.resume)
    print(f"wrote {rep.out}: {rep.sessions} sessions, {rep.rows} rows written ({rep.duplicate_chunks} chunks found "
          f"twice, written once; {rep.skipped_chunks} written before)")
    if rep.incomplete:
        print(f"  not finished in their sources (readers warn): {', '.join(rep.incomplete)}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Build the ``autolabel`` argument parser, one sub-command per ``cmd_*`` function."""
    from . import __version__

    p = argparse.ArgumentParser(prog="autolabel", description="3D fingertip labels from two-mirror phone footage.")
    p.add_argument("--version", action="version", version=f"autolabel {__version__}")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an input error (also: environment AUTOLABEL_DEBUG=1)")
    _add_common_options(p, top=True)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("label", help="label sessions into a dataset",
                       description="Reads SESSION/rig.json, session.json, frames/ or views/{rear,top}/, optional "
                                   "masks/{rear,top}/; writes DATASET.parquet/ (one part file per finished chunk, "
                                   "refined masks under __masks/). Crash-safe; --resume continues.")
    s.add_argument("sessions", nargs="*", help="session folders")
    s.add_argument("--out", help="dataset directory to write (DATASET.parquet)")
    s.add_argument("--mesh", help="phalanx mesh file (PLY/OBJ/STL/GLB) instead of the built-in one")
    s.add_argument("--tip-vertex", type=int, help="index of the tip vertex of --mesh")
    s.add_argument("--hand", choices=("left", "right"), help="override session.json")
    s.add_argument("--digit", choices=("thumb", "index"), help="override session.json")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run into --out")
    s.add_argument("--config", metavar="RUN.toml",
                   help="settings file: [label] (what decides the labels) and [run] (how the run executes); "
                        "the options below override it (see --print-config)")
    s.add_argument("--print-config", action="store_true",
                   help="write the run's settings as a configuration file to stdout (every setting, its value, "
                        "what it does) and exit")
    s.add_argument("--settings-from", metavar="DATASET",
                   help="start from the label settings stored in DATASET (rerun a dataset's labelling)")
    s.add_argument("--solver", choices=("lm", "scaled-gn", "gn", "bfgs", "gd"), help="pose solver (default: lm)")
    s.add_argument("--chunk", type=int, help="frames per chunk: one part file each, the unit that --resume keeps "
                                             "(default: LabelSettings.chunk)")
    s.add_argument("--jobs", type=int, help="worker processes (default: one per core; 1: this process), or "
                                            "Ray actors with --ray (default: one per GPU, else per CPU)")
    s.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="label on a Ray cluster, one actor per worker (ADDRESS: 'auto', HOST:6379 or "
                        "ray://HOST:10001; none: $RAY_ADDRESS, else a Ray instance on this machine). The sessions "
                        "must be readable at the same paths on every node; this process writes the dataset")
    s.add_argument("--device", choices=("cpu", "gpu"), help="where the fits run (default: JAX's default)")
    s.add_argument("--lanes", type=int, help="chunks solved side by side (vmap); >1 pays off on a GPU")
    s.add_argument("--continue-on-error", action="store_true",
                   help="a session whose input cannot be used is reported and the others are labelled "
                        "(the exit status is 1 at the end)")
    s.add_argument("--segmenter", metavar="MODEL",
                   help="segmenter model file (autolabel segment train) for the sessions without masks/; "
                        "a session with masks/ or masks.npz keeps its own masks")
    _add_refine_px(s)
    s.add_argument("--session-id", action="append", metavar="ID",
                   help="the session's id in the dataset, once per session in order (default: the folder name and "
                        "a hash of rig.json, session.json and the frames)")
    s.add_argument("--root", help="store session paths relative to this folder (default: the dataset folder)")
    s.add_argument("--finger-scale", metavar="S|estimate",
                   help="the finger's size relative to the mesh: a number fixes it, 'estimate' fits it per session "
                        "(default: the mesh as it is)")
    s.add_argument("--touch-weight", type=float, metavar="W",
                   help="weight (per mm²) of the term that pulls the label's contact point onto the touch at "
                        "frames with a touch down (touches.csv; default 0: off)")
    s.add_argument("--max-touch-error", type=float, metavar="MM",
                   help="reject a label whose contact point is farther than this from its frame's touch "
                        "(default: not checked)")
    s.set_defaults(func=cmd_label, parser=s)

    s = sub.add_parser("segment", help="train a finger segmenter on masks, or write a session's masks with one",
                       description="'segment train' reads SESSION/views/{rear,top}/ and the masks of some or all "
                                   "frames (masks/{rear,top}/ or masks.npz) and writes a model file; 'segment apply' "
                                   "reads a model file and SESSION/views/ and writes SESSION/masks/{rear,top}/.")
    seg = s.add_subparsers(dest="segment_command", required=True)
    t = seg.add_parser("train", help="train a segmenter on sessions' masks",
                       description="Reads SESSION/views/{rear,top}/<stem>.png and the masks that exist "
                                   "(masks/{rear,top}/<stem>.png or masks.npz); holds out runs of frames for a "
                                   "validation IoU; writes MODEL (one .npz: weights and a JSON header).")
    t.add_argument("sessions", nargs="+", help="session folders with masks for some or all frames")
    t.add_argument("--out", required=True, help="model file to write (MODEL.npz)")
    t.add_argument("--steps", type=int, help="optimiser steps (default: TrainSettings.steps)")
    t.add_argument("--seed", type=int, default=0, help="initial weights and augmentation")
    t.add_argument("--max-masks", type=int, help="train on at most this many masks, spread evenly over the sessions")
    t.add_argument("--group-norm", type=int, metavar="G",
                   help="normalise the network's features in groups of G channels (NetworkSettings.group_norm; "
                        "default none): fits scenes that a plain network underfits more closely, given masks enough")
    t.add_argument("--force", action="store_true", help="overwrite --out")
    t.set_defaults(func=cmd_segment_train)
    t = seg.add_parser("apply", help="write a session's masks with a trained segmenter",
                       description="Reads MODEL and SESSION/views/{rear,top}/; writes SESSION/masks/{rear,top}/"
                                   "<stem>.png for every frame (each file atomically). Existing masks are an error "
                                   "unless --force.")
    t.add_argument("model", help="model file from 'autolabel segment train'")
    t.add_argument("session", help="session folder")
    t.add_argument("--force", action="store_true", help="overwrite existing masks")
    _add_refine_px(t)
    t.set_defaults(func=cmd_segment_apply)
    t = seg.add_parser("self-train", help="train a segmenter on the sessions' own good labels (no masks needed)",
                       description="Each round labels the sessions (with the built-in segmenter, or --segmenter, "
                                   "then the last round's model), renders the fitted meshes of the accepted frames "
                                   "whose silhouettes agree with the masks (IoU >= --min-iou in both views) as "
                                   "pseudo-masks, and trains a segmenter on them and the --masks sessions' masks "
                                   "(a round that starts from a model fine-tunes it). Writes MODEL and each round's "
                                   "dataset (WORK/round<k>.parquet).")
    t.add_argument("sessions", nargs="+", help="session folders")
    t.add_argument("--out", required=True, help="model file to write (MODEL.npz)")
    t.add_argument("--segmenter", metavar="MODEL", help="the first round's segmenter (default: the built-in one)")
    t.add_argument("--masks", nargs="+", metavar="SESSION",
                   help="sessions with masks/ trained on in every round beside the pseudo-masks (for --segmenter: "
                        "those it was trained on; they keep it from learning the fits' mistakes)")
    t.add_argument("--max-masks", type=int, metavar="K",
                   help="at most K of the --masks masks, evenly spread (as 'segment train --max-masks')")
    t.add_argument("--rounds", type=int, default=1, help="label-and-train rounds")
    t.add_argument("--min-iou", type=float, default=0.75, help="silhouette agreement a pseudo-mask needs")
    t.add_argument("--steps", type=int, help="optimiser steps per round (default: TrainSettings.steps, or "
                   "SelfTrainSettings.tune.steps where a round fine-tunes a model)")
    t.add_argument("--group-norm", type=int, metavar="G",
                   help="as 'segment train --group-norm', for the network the first round trains without "
                        "--segmenter (a model fine-tuned keeps its own architecture)")
    t.add_argument("--work", help="folder for the rounds' datasets (default: next to --out)")
    t.add_argument("--seed", type=int, default=0, help="training seed (round k uses seed + k)")
    t.add_argument("--force", action="store_true", help="overwrite --out")
    t.set_defaults(func=cmd_segment_self_train)

    s = sub.add_parser("demo", help="label the built-in synthetic session and report its accuracy",
                       description="Writes OUT/session (synthetic capture), OUT/demo.parquet (dataset), "
                                   "OUT/overlay.png and OUT/inspect/index.html; prints accuracy vs ground truth.")
    s.add_argument("--out", default="autolabel-demo")
    s.add_argument("--frames", type=int, default=48)
    s.add_argument("--clean", action="store_true", help="masks without segmentation noise")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("synth", help="write a synthetic session with ground truth",
                       description="Writes OUT/rig.json, session.json, views/, masks/ and truth.npz.")
    s.add_argument("out")
    s.add_argument("--hand", default="right", choices=("left", "right"))
    s.add_argument("--digit", default="index", choices=("thumb", "index"))
    s.add_argument("--motion", default="tap", choices=("tap", "hover", "drag", "press"),
                   help="press: the pad rests on the screen at the bottom of each tap (touches.csv)")
    s.add_argument("--frames", type=int, default=48)
    s.add_argument("--finger-scale", type=float, default=1.0, help="the finger's size relative to the built-in mesh")
    s.add_argument("--noise", action="store_true", help="corrupt the masks like a segmenter would")
    s.add_argument("--no-finger-frames", type=int, default=2)
    s.add_argument("--no-rgb", action="store_true", help="masks only")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("preprocess", help="crop and un-mirror raw frames into views",
                       description="Reads SESSION/frames/ (images or one video) and the rig's ROIs; writes "
                                   "SESSION/views/{rear,top}/<frame stem>.png (resumes).")
    s.add_argument("session")
    s.add_argument("--rig", help="rig.json (default SESSION/rig.json)")
    s.set_defaults(func=cmd_preprocess)

    s = sub.add_parser("calibrate", help="calibrate the virtual cameras from ChArUco and screen-marker images",
                       description="Reads FOLDER/{rear,top}/board_*.png and FOLDER/{rear,top}/screen.png; writes "
                                   "rig.json. With --patterns, writes the printable board and the screen marker image.")
    s.add_argument("folder")
    s.add_argument("--out", help="rig.json to write (default FOLDER/rig.json)")
    s.add_argument("--patterns", action="store_true", help="write the calibration patterns into FOLDER instead")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("export", help="export datasets to one npz, or to parquet (one file or shards)",
                       description="Reads DATASET.parquet/ (or several, as one) and the sessions' views; writes one "
                                   ".npz (images, masks, poses, class) or .parquet (images embedded as PNG or by path; "
                                   "with --max-rows-per-file a folder of shards that datasets.load_dataset reads).")
    s.add_argument("dataset", nargs="+")
    s.add_argument("--format", choices=("npz", "parquet"), default="npz")
    s.add_argument("--images", choices=("embed", "path", "none"), default="embed")
    s.add_argument("--out")
    s.add_argument("--accepted-only", action="store_true", help="export only accepted rows")
    s.add_argument("--image-size", type=int, metavar="S", help="resize every view to S x S (tip_2d follows)")
    s.add_argument("--max-rows-per-file", type=int, metavar="N",
                   help="parquet: write a folder of shards of at most N rows each")
    s.add_argument("--root", help="the folder the sessions are in now, if they moved since labelling")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("inspect", help="contact sheets, plots and an HTML page of a dataset's fits",
                       description="Reads DATASET.parquet/ and the sessions' views; writes OUT/index.html and PNGs.")
    s.add_argument("dataset")
    s.add_argument("--out", required=True)
    s.add_argument("--frames", help="comma-separated frame stems (default: the worst fits)")
    s.add_argument("--worst", type=int, default=12)
    s.add_argument("--mesh", help="the phalanx mesh the dataset was labelled with (a dataset that does not store its "
                                  "own: silhouettes are drawn with this one)")
    s.add_argument("--tip-vertex", type=int, help="index of the tip vertex of --mesh")
    s.set_defaults(func=cmd_inspect)

    s = sub.add_parser("merge", help="merge datasets into a new one",
                       description="Reads DATASET.parquet/ folders (format 2 or 1); writes OUT/ with every session "
                                   "once (masks copied, session paths relative to OUT or --root). Refuses datasets "
                                   "of different settings and a session id found twice with different rows.")
    s.add_argument("datasets", nargs="+", help="dataset folders")
    s.add_argument("--out", required=True, help="the merged dataset folder (must not exist, unless --resume)")
    s.add_argument("--root", help="store session paths relative to this folder (default: OUT)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted merge into --out")
    s.set_defaults(func=cmd_merge)
    for command in _subcommands(p):
        _add_common_options(command)
    return p


def _subcommands(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """Every sub-command's parser, nested ones (``segment train``) included."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command in action.choices.values():
                out += [command, *_subcommands(command)]
    return out


LOG_LEVELS = ("debug", "info", "warning", "error")


def _add_common_options(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """``-q``, ``-v`` and ``--log-level``: on the program (with defaults) and on each command (without)."""
    kw: dict[str, Any] = {} if top else {"default": argparse.SUPPRESS}
    if "--quiet" not in parser._option_string_actions:
        parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars or informational messages "
                                                                       "(results and warnings still show)", **kw)
    count: dict[str, Any] = {"default": 0} if top else kw
    parser.add_argument("-v", "--verbose", action="count", help="say more: -v what happens, -vv debugging detail",
                        **count)
    parser.add_argument("--log-level", type=str.lower, choices=LOG_LEVELS,
                        help="the least important log records shown (default: warning)", **kw)


def _log_level(args) -> str:
    if args.log_level:
        return args.log_level
    if args.verbose:
        return "info" if args.verbose == 1 else "debug"
    return "warning"


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``) and return the exit status."""
    from ._progress import console_logging
    from .cache import enable_compilation_cache
    from .errors import AutolabelError, DatasetError
    from .parallel import WorkerError

    args = build_parser().parse_args(argv)
    with console_logging(_log_level(args)):
        enable_compilation_cache()
        try:
            return args.func(args)
        except (AutolabelError, OSError, WorkerError) as e:
            if args.debug or os.environ.get("AUTOLABEL_DEBUG", "") not in ("", "0"):
                raise
            hint = ""
            out = getattr(args, "out", None)
            kept = out is not None and (Path(out) / "_manifest.json").is_file()
            if args.command == "label" and kept and not isinstance(e, (DatasetError, WorkerError)):
                hint = f" (the chunks finished so far are kept in {out}: fix the input and rerun with --resume)"
            print(f"autolabel {args.command}: error: {e}{hint}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print(f"autolabel {args.command}: interrupted; finished chunks are kept (rerun with --resume)",
                  file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())
