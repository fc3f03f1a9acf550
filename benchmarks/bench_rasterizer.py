"""Speed and memory of the soft-silhouette rasterizer: fast tiled path vs dense reference.

Scene: the built-in index phalanx seen by two 256² views (``rear``, ``top``) from different
directions, ~2 px/mm so the finger is 35–45 px long in each; a batch of frames with small
random pose perturbations. For every frame and both views it times

* the silhouette windows ``(2, S, S)``, and
* their 6-column pose Jacobian ``(2, S, S, 6)`` by ``jax.jacfwd`` (what a Gauss–Newton /
  Levenberg–Marquardt fit needs each step),

for the fast path over the whole batch, the fast path evaluating every tile
(``contour_tiles`` = all, as before contour culling) over the same batch, and the dense
reference over a sub-batch, each both with ``jax.vmap`` over frames and with
``jax.lax.map``. Prints ms per frame, the ratios to the fast path, peak host RSS and device
memory (where the backend reports it).

    python benchmarks/bench_rasterizer.py [--batch 64] [--window 64] [--faces-per-tile 40] [--contour-tiles 160]
                                     [--mesh-faces 260]

Runs unchanged on CPU and GPU (everything is jitted; timings use ``block_until_ready``).

Measured (2026-12-16, 2-core CPU, defaults): the two-view Jacobian 8.64 ms a frame with
``lax.map`` and 9.57 with ``vmap``; every tile evaluated, 9.90 and 15.79 (1.1× and 1.7×);
the silhouette alone 3.20 against 5.26 ms. The fast path's values equal every tile's
(max |ΔA| 0) and the dense reference's to 2.0e-4. (Placing the contour tiles by a scatter
instead of a gather had given 6.56 against 9.19 ms with ``lax.map``, but made single-frame
Jacobians slower, and ``autolabel label``'s fit gained 8 % instead of 1.35×.)

Each tile's faces found by bisecting a distance threshold instead of ``jax.lax.top_k``
(2026-12-25, ``--batch 32``, against dd0dd28, alternating twice on an unsteady machine):
the silhouette 3.43 and 3.77 → 2.71 and 1.94 ms a frame with ``lax.map``, the Jacobian 7.52
and 9.46 → 7.27 and 6.52 (4.49 and 4.32 → 4.09 and 3.38, 14.59 and 11.66 → 11.53 and 9.14
with ``vmap``). Values unchanged: fast vs dense max |ΔA| 1.9e-4 and ‖ΔJ‖/‖J‖ 2.1e-5 before
and after, fast vs every tile 0. (Taking the faces at the bisected threshold in index order
without filling the ties at the ``k``-th distance had given 2.8e-4.)

Tried and not taken (2026-12-25, e439956, ``--batch 32``, the variants timed in one process
and interleaved, 9 rounds, values equal to the last bit): the running counts of
``_nearest_faces`` by a matmul with a triangular matrix of ones instead of ``jnp.cumsum``, 2×
as fast on their own, gave a silhouette of 2.49 against 2.33 ms a frame with ``lax.map`` and
a Jacobian of 6.57 against 6.27; choosing the contour tiles with ``_nearest_faces`` instead
of ``jax.lax.top_k`` on top of it, 2.50 and 6.49. Separate runs of this script, alternated,
scattered by more than that (Jacobian 7.2–9.2 ms): compare such variants in one process.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from autolabel import synth
from autolabel.meshes import builtin
from autolabel.meshes._builtin import DEFAULT_FACES
from autolabel.rasterizer import (
    Camera,
    Pose,
    SilhouetteSettings,
    project,
    soft_silhouette,
    soft_silhouette_reference,
    window_origin,
)
from autolabel.rasterizer._silhouette import tile_overflow
from autolabel.rig import Rig

TARGET_MS = 2.0  # two-view Jacobian of one frame, amortised over the batch


def look_at(eye, target, up):
    """Place a camera at ``eye`` looking at ``target``, image ``+v`` leaning toward ``up`` (as the tests do)."""
    return synth.look_at(eye, target, down_hint=up)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def make_rig(focal: float = 300.0, size: int = 256) -> Rig:
    """Two virtual cameras 150 mm from a fingertip hovering 20 mm above the screen."""
    target = np.array([0.0, -35.0, 20.0])
    K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1.0]])
    dist = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])
    views = {
        # From the side and a little above (sees the phalanx nearly broadside) ...
        "rear": look_at(target + 150 * _unit([0.85, 0.25, 0.45]), target, (0, 0, 1)),
        # ... and from above, slightly in front of the tip.
        "top": look_at(target + 150 * _unit([0.0, -0.35, 0.94]), target, (0, 1, 0)),
    }
    cams = {
        k: Camera(jnp.asarray(K, jnp.float32), jnp.asarray(dist, jnp.float32), jnp.asarray(R, jnp.float32),
                  jnp.asarray(t, jnp.float32), (size, size))
        for k, (R, t) in views.items()
    }
    return Rig(cams), target


def timeit(fn, *args, repeats: int) -> float:
    """Median wall time (s) of ``fn(*args)`` after one compile-and-run call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def device_peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # some backends (CPU) do not implement it
        return None
    if not stats:
        return None
    return stats.get("peak_bytes_in_use", stats.get("bytes_in_use"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=64, help="frames in the batch (fast path)")
    ap.add_argument("--dense-batch", type=int, default=4, help="frames for the dense reference")
    ap.add_argument("--window", type=int, default=SilhouetteSettings.window)
    ap.add_argument("--tile", type=int, default=SilhouetteSettings.tile)
    ap.add_argument("--faces-per-tile", type=int, default=SilhouetteSettings.faces_per_tile)
    ap.add_argument("--contour-tiles", type=int, default=SilhouetteSettings.contour_tiles)
    ap.add_argument("--mesh-faces", type=int, default=DEFAULT_FACES, help="faces of the built-in mesh (remeshed)")
    ap.add_argument("--sigma", type=float, default=SilhouetteSettings.sigma, help="px²")
    ap.add_argument("--focal", type=float, default=300.0, help="px (300 ≈ 2 px/mm at 150 mm)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-dense", action="store_true", help="skip the dense reference")
    args = ap.parse_args(argv)

    settings = SilhouetteSettings(sigma=args.sigma, window=args.window, tile=args.tile,
                                  faces_per_tile=args.faces_per_tile, contour_tiles=args.contour_tiles)
    every_tile = dataclasses.replace(settings, contour_tiles=settings.tiles)
    mesh = builtin("index", target_faces=args.mesh_faces)
    verts = jnp.asarray(mesh.vertices, jnp.float32)
    faces = jnp.asarray(mesh.faces, jnp.int32)
    tip = verts[mesh.tip_index]
    rig, target = make_rig(args.focal)
    cams = rig.stacked(("rear", "top"))

    # Nominal pose: phalanx axis (+x) pointing along -y and 30° down toward the screen,
    # nail (+y) up; centre on the target. Then small random perturbations per frame.
    c = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    a = np.radians(30)
    ax = np.array([0.0, -np.cos(a), -np.sin(a)])
    nail = np.array([0.0, -np.sin(a), np.cos(a)])
    R0 = np.stack([ax, nail, np.cross(ax, nail)], axis=1)
    t0 = target - R0 @ c
    pose0 = Pose.from_matrix(jnp.asarray(R0, jnp.float32), jnp.asarray(t0, jnp.float32))
    rng = np.random.default_rng(args.seed)
    deltas = np.concatenate([rng.normal(size=(args.batch, 3)) * 0.05, rng.normal(size=(args.batch, 3))], 1)
    poses = jax.vmap(lambda d: pose0.retract(d, tip))(jnp.asarray(deltas, jnp.float32))
    # Window per (frame, view) centred on the projected mesh, fixed during differentiation.
    world0 = jax.vmap(lambda p: p.apply(verts))(poses)  # (B, V, 3)
    uv0 = jax.vmap(lambda cam: jax.vmap(lambda w: project(cam, w)[0])(world0))(cams)  # (2, B, V, 2)
    origins = jnp.swapaxes(window_origin(0.5 * (uv0.min(-2) + uv0.max(-2)), settings), 0, 1)  # (B, 2, 2)

    base = int(np.argmin(np.abs(mesh.vertices[:, 0]) + np.abs(mesh.vertices[:, 1:]).sum(1)))  # DIP centre
    length_px = np.asarray(jnp.linalg.norm(uv0[:, :, mesh.tip_index] - uv0[:, :, base], axis=-1).mean(1))
    extent = np.asarray((uv0.max(-2) - uv0.min(-2)).max(-1).max(-1))

    def views_fn(render, settings):
        def frame(pose, origin):  # origin (2 views, 2)
            def one(cam, o):
                uv, depth = project(cam, pose.apply(verts))
                return render(uv, faces, o, settings, depth)
            return jax.vmap(one)(cams, origin)
        def jac(pose, origin):
            def f(d):
                return frame(pose.retract(d, tip), origin)
            return jax.jacfwd(f)(jnp.zeros(6, jnp.float32))
        return frame, jac

    fast_sil, fast_jac = views_fn(soft_silhouette, settings)
    all_sil, all_jac = views_fn(soft_silhouette, every_tile)
    dense_sil, dense_jac = views_fn(soft_silhouette_reference, settings)

    def batched(fn, mode):
        if mode == "vmap":
            return jax.jit(jax.vmap(fn))
        return jax.jit(lambda p, o: jax.lax.map(lambda xo: fn(*xo), (p, o)))

    sub = jax.tree.map(lambda x: x[: args.dense_batch], (poses, origins))
    rows = []
    results = {}
    for path, sil, jac, inputs in [
        ("fast", fast_sil, fast_jac, (poses, origins)),
        ("all", all_sil, all_jac, (poses, origins)),
        *([] if args.no_dense else [("dense", dense_sil, dense_jac, sub)]),
    ]:
        n = inputs[1].shape[0]
        for mode in ("vmap", "lax.map"):
            for what, fn in (("silhouette", sil), ("jacobian", jac)):
                reps = args.repeats if path != "dense" else min(args.repeats, 2)  # dense: ~s per call
                t = timeit(batched(fn, mode), *inputs, repeats=reps)
                ms = 1e3 * t / n
                results[(path, mode, what)] = ms
                rows.append((path, mode, what, n, ms))

    # Sanity: the fast path equals the dense one on the sub-batch, and no tile overflowed.
    ov = jax.jit(jax.vmap(lambda p, o: jax.vmap(
        lambda cam, oo: tile_overflow(project(cam, p.apply(verts))[0], faces, oo, settings,
                                      project(cam, p.apply(verts))[1]))(cams, o)))(poses, origins)
    max_overflow = int(jnp.max(ov))
    diff = None
    if not args.no_dense:
        fa = batched(fast_sil, "lax.map")(*sub)
        de = batched(dense_sil, "lax.map")(*sub)
        diff = float(jnp.max(jnp.abs(fa - de)))
        all_diff = float(jnp.max(jnp.abs(fa - batched(all_sil, "lax.map")(*sub))))
        Jf = batched(fast_jac, "lax.map")(*sub)
        Jd = batched(dense_jac, "lax.map")(*sub)
        jdiff = float(jnp.linalg.norm(Jf - Jd) / jnp.linalg.norm(Jd))

    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    dev_peak = device_peak_bytes()

    print(f"device      : {jax.devices()}  (backend {jax.default_backend()})")
    print(f"jax         : {jax.__version__}, python {sys.version.split()[0]}")
    print(f"mesh        : built-in index, {mesh.vertices.shape[0]} vertices, {mesh.faces.shape[0]} faces, "
          f"{mesh.length_mm:.1f} mm")
    print(f"views       : rear, top 256²; finger length ≈ {length_px[0]:.0f} px (rear), {length_px[1]:.0f} px (top); "
          f"max extent {extent.max():.0f} px")
    print(f"settings    : {settings}")
    print(f"batch       : {args.batch} frames (dense: {min(args.dense_batch, args.batch)}), "
          f"perturbation 0.05 rad / 1 mm, repeats {args.repeats} (median)")
    print(f"tile_overflow max over batch×views: {max_overflow}"
          + ("" if diff is None else f";  fast vs dense: max|ΔA| {diff:.1e}, ‖ΔJ‖/‖J‖ {jdiff:.1e}; "
                                      f"fast vs every tile: max|ΔA| {all_diff:.1e}"))
    print("paths       : fast (the settings above), all (every tile evaluated), dense (the reference)")
    print()
    print(f"{'path':6} {'mode':8} {'what':11} {'frames':>6} {'ms/frame':>9} {'÷ fast':>10}")
    for path, mode, what, n, ms in rows:
        ratio = ""
        if path != "fast":
            ref = results.get(("fast", mode, what)) or results.get(("fast", "lax.map", what))
            ratio = f"{ms / ref:10.1f}"
        print(f"{path:6} {mode:8} {what:11} {n:6d} {ms:9.3f} {ratio:>10}")
    print()
    device = "" if dev_peak is None else f";  device peak: {dev_peak / 2**20:.0f} MiB"
    print(f"peak host RSS: {rss_mb:.0f} MiB" + device)
    best = min(results[("fast", m, "jacobian")] for m in ("vmap", "lax.map"))
    best_mode = min(("vmap", "lax.map"), key=lambda m: results[("fast", m, "jacobian")])
    verdict = "MET" if best <= TARGET_MS else "NOT met"
    print(f"target: two-view 6-col Jacobian ≤ {TARGET_MS} ms/frame → {best:.3f} ms ({best_mode}): {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
