"""Frame preprocessing (paper 3.1.1): cut the two mirror views out of each raw frame.

Each view's region of interest (``rig.json`` ``views.<view>.roi``) is a quadrilateral in the
raw frame. A homography maps it onto the view image (``image_size`` of that view's camera),
and the view image is resampled from the raw frame with bilinear interpolation.

Pixel convention (DESIGN.md): pixel ``(0, 0)`` is the *centre* of the top-left pixel, in the
raw frame as in the views, so an image of ``w × h`` pixels covers ``[-0.5, w - 0.5] ×
[-0.5, h - 0.5]``. The ROI corners are points of the raw frame in that convention, and they
map to the view's **outer** corners, listed in this order:

====================  ===============================  ==========================
ROI corner            view corner (DESIGN.md wording)  view pixel coordinates
====================  ===============================  ==========================
``roi[0]``            top-left ``(0, 0)``              ``(-0.5, -0.5)``
``roi[1]``            top-right ``(w, 0)``             ``(w - 0.5, -0.5)``
``roi[2]``            bottom-right ``(w, h)``          ``(w - 0.5, h - 0.5)``
``roi[3]``            bottom-left ``(0, h)``           ``(-0.5, h - 0.5)``
====================  ===============================  ==========================

So the view's pixel centres lie half a pixel inside the quad, and the ROI of a whole
``W × H`` frame, ``[(-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5)]``,
gives the identity for a view of the same size (an axis-aligned ROI is exactly
``cv2.resize``'s sampling grid).

Un-mirroring is expressed by the corner order alone. A mirror reverses handedness, so the
ROI of a mirrored view is listed with the opposite orientation: e.g. for a view reflected
left-right, ``roi[0]`` is the quad's top-*right* corner in the raw frame. The homography
then has a negative orientation and the warp reflects the content back; the view reads
normally and its virtual camera is a proper rotation (det R = +1). :func:`roi_is_mirrored`
tells which case a ROI is.

Entry point: :func:`preprocess_session`, which writes ``SESSION/views/<view>/<stem>.png``.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import PreprocessError
from .io import VIDEO_SUFFIXES, ImageReadError, image_size, list_images, read_rgb, write_png
from .rig import Rig, load_rig

FRAMES_DIR = "frames"
VIEWS_DIR = "views"
#: Tolerance (px) for an ROI corner lying on the frame's outer edge.
_EDGE_TOL_PX = 1e-3
#: A quad smaller than this (px²) or with a side shorter than 1 px cannot give a view.
_MIN_AREA_PX2 = 1.0
#: |sin| of a corner angle below this is a straight (degenerate) corner.
_MIN_SIN_ANGLE = 1e-3


class FrameError(UserWarning):
    """One frame that could not be used; the rest of the session carries on.

    It is a warning category *and* a record: :func:`iter_frames` hands it to ``on_error``
    (by default :func:`warnings.warn`), :func:`preprocess_session` also lists it in its
    report.

    Attributes
    ----------
    source : the image file, or the video file, at fault.
    stem : the frame's stem (``"000123"`` for a video's frame 123), or ``None`` when the
        frame cannot be named.
    reason : what went wrong.
    """

    def __init__(self, source: str | os.PathLike, stem: str | None, reason: str):
        self.source, self.stem, self.reason = str(source), stem, reason
        super().__init__(str(self))

    def __str__(self) -> str:
        frame = "" if self.stem is None else f" frame {self.stem}:"
        return f"{self.source}:{frame} {self.reason}"

    def __reduce__(self):  # picklable with its fields (e.g. across a spawn pool)
        return FrameError, (self.source, self.stem, self.reason)


# --------------------------------------------------------------------------- frames


def _frame_files(source: Path) -> tuple[str, Any]:
    """``("video", path)`` or ``("images", {stem: path})`` for a frames folder or file."""
    if source.is_file():
        if source.suffix.lower() in VIDEO_SUFFIXES:
            return "video", source
        return "images", {source.stem: source}
    if not source.is_dir():
        raise PreprocessError(f"{source}: no such frames folder or video file")
    try:
        images = list_images(source)
    except ImageReadError as e:
        raise PreprocessError(str(e)) from None
    videos = sorted(p for p in source.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
    if images and videos:
        raise PreprocessError(f"{source}: holds both images and video ({videos[0].name}); "
                              "a frames folder is one or the other")
    if len(videos) > 1:
        raise PreprocessError(f"{source}: holds {len(videos)} videos "
                              f"({', '.join(v.name for v in videos)}); a session has one")
    if videos:
        return "video", videos[0]
    if not images:
        raise PreprocessError(f"{source}: no frame images or video found")
    return "images", images


def count_frames(source: str | os.PathLike) -> int | None:
    """Count the frames :func:`iter_frames` will try, or return ``None`` for a video.

    (A video's length is only known for certain by decoding it.)
    """
    kind, files = _frame_files(Path(source))
    return len(files) if kind == "images" else None


def iter_frames(
    source: str | os.PathLike,
    on_error: Callable[[FrameError], None] | None = None,
    skip: Callable[[str], bool] | None = None,
) -> Iterator[tuple[str, np.ndarray]]:
    """Raw frames of a session, one at a time, in time order.

    Parameters
    ----------
    source : a folder of images (PNG, JPEG, ...: taken in sorted-stem order), a folder
        holding a single video file, or a video file. Videos are streamed through
        ``imageio.v3.imiter`` with the ffmpeg plugin: one decoded frame in memory at a time.
        Video frames are named ``"000000"``, ``"000001"``, ...
    on_error : called with a :class:`FrameError` for each frame that cannot be read, after
        which iteration carries on with the next frame. Default: ``warnings.warn(error)``.
        (A video cannot be decoded past a broken frame: its error ends the iteration.)
    skip : ``skip(stem) -> True`` leaves that frame out. Images are then not even read;
        video frames must still be decoded to advance the stream.

    Yields
    ------
    ``(stem, rgb)`` with ``rgb`` a ``uint8`` array ``(H, W, 3)``.

    Raises
    ------
    PreprocessError
        When ``source`` holds no frames, holds both images and a video, or the video cannot
        be opened at all.

    Examples
    --------
    >>> errors = []
    >>> for stem, rgb in iter_frames("SESSION/frames", on_error=errors.append):  # doctest: +SKIP
    ...     print(stem, rgb.shape)
    """
    report = on_error if on_error is not None else warnings.warn
    kind, files = _frame_files(Path(source))
    if kind == "images":
        for stem, path in files.items():
            if skip is not None and skip(stem):
                continue
            try:
                rgb = read_rgb(path)
            except ImageReadError as e:
                report(FrameError(path, stem, f"unreadable ({e})"))
                continue
            yield stem, rgb
        return
    yield from _iter_video(files, report, skip)


def _iter_video(path: Path, report, skip) -> Iterator[tuple[str, np.ndarray]]:
    import imageio.v3 as iio  # imported here: image-folder sessions never pay for it

    frames = iio.imiter(path, plugin="FFMPEG")
    index = 0
    try:
        while True:
            stem = f"{index:06d}"
            try:
                if index == 0:
                    with warnings.catch_warnings():
                        # The first frame starts ffmpeg through subprocess (fork + exec in C,
                        # no Python runs in the child), which JAX's fork warning cannot tell
                        # from the unsafe fork it is about.
                        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                        rgb = next(frames)
                else:
                    rgb = next(frames)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - ffmpeg raises many kinds; all mean "cannot decode"
                if index == 0:
                    raise PreprocessError(f"{path}: cannot decode video ({type(e).__name__}: {e})") from None
                report(FrameError(path, stem, f"video cannot be decoded from here on ({type(e).__name__}: {e})"))
                return
            index += 1
            if skip is not None and skip(stem):
                continue
            rgb = np.asarray(rgb)
            if rgb.ndim == 2:
                rgb = np.repeat(rgb[..., None], 3, axis=-1)
            yield stem, np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)
    finally:
        frames.close()  # pyright: ignore[reportAttributeAccessIssue]  # releases ffmpeg when the caller stops early


# --------------------------------------------------------------------------- geometry


def view_corners(size: tuple[int, int]) -> np.ndarray:
    """Return the outer corners of a ``(w, h)`` view in pixel-centre coordinates, ROI order.

    Returns
    -------
    ``(4, 2)`` float64: ``(-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)``.
    """
    w, h = size
    return np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64) - 0.5


def _signed_area(quad: np.ndarray) -> float:
    """Shoelace area; positive for the view's own corner order (x right, y down)."""
    x, y = quad[:, 0], quad[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def roi_is_mirrored(roi: np.ndarray) -> bool:
    """Whether warping this ROI reflects the content (its corners have reversed handedness).

    Parameters
    ----------
    roi : ``(4, 2)`` raw-frame corners in ROI order (module docstring).

    Returns
    -------
    ``True`` when the quad's signed area has the opposite sign to the view's corner order,
    i.e. the ROI un-mirrors a mirror image.
    """
    return _signed_area(np.asarray(roi, np.float64)) < 0


def _segments_cross(a, b, c, d) -> bool:
    """Whether the closed segments ab and cd intersect (orientation test)."""
    def orient(p, q, r):
        return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))
    return orient(a, b, c) * orient(a, b, d) <= 0 and orient(c, d, a) * orient(c, d, b) <= 0


def check_roi(roi, frame_size: tuple[int, int], where: str = "roi") -> np.ndarray:
    """Validate a view's region of interest against the raw frame.

    Parameters
    ----------
    roi : ``(4, 2)`` raw-frame corners (pixel-centre convention, ROI order: module docstring).
    frame_size : raw frame ``(width, height)`` in pixels.
    where : names the ROI in messages, e.g. ``"SESSION/rig.json: views.top.roi"``.

    Returns
    -------
    The ROI as a ``(4, 2)`` float64 array.

    Raises
    ------
    PreprocessError
        When the ROI is not four finite points, a corner lies outside the frame
        (``[-0.5, W - 0.5] × [-0.5, H - 0.5]``), the quad is degenerate (area < 1 px², a side
        < 1 px, three corners in a line), self-intersecting (corners out of order) or concave.
        Either orientation is accepted (see :func:`roi_is_mirrored`).
    """
    try:
        quad = np.asarray(roi, np.float64)
    except (TypeError, ValueError):
        raise PreprocessError(f"{where}: expected 4 corners [x, y], got {roi!r}") from None
    if quad.shape != (4, 2) or not np.all(np.isfinite(quad)):
        raise PreprocessError(f"{where}: expected 4 finite corners [x, y], got shape {quad.shape}")
    W, H = frame_size
    lo, hi = -0.5 - _EDGE_TOL_PX, np.array([W, H]) - 0.5 + _EDGE_TOL_PX
    outside = [i for i in range(4) if np.any(quad[i] < lo) or np.any(quad[i] > hi)]
    if outside:
        corners = ", ".join(f"roi[{i}] = ({quad[i, 0]:.1f}, {quad[i, 1]:.1f})" for i in outside)
        raise PreprocessError(f"{where}: {corners} outside the {W}×{H} frame "
                              f"(x in [-0.5, {W - 0.5}], y in [-0.5, {H - 0.5}])")
    sides = np.roll(quad, -1, axis=0) - quad                     # side i: corner i → i+1
    lengths = np.linalg.norm(sides, axis=1)
    if lengths.min() >= 1.0:
        for a, c in ((0, 2), (1, 3)):                                # opposite sides
            if _segments_cross(quad[a], quad[(a + 1) % 4], quad[c], quad[(c + 1) % 4]):
                raise PreprocessError(f"{where}: self-intersecting quad (sides {a}-{a + 1} and "
                                      f"{c}-{(c + 1) % 4} cross): corners must go round the quad")
    if lengths.min() < 1.0 or abs(_signed_area(quad)) < _MIN_AREA_PX2:
        raise PreprocessError(f"{where}: degenerate quad (area {abs(_signed_area(quad)):.2f} px², "
                              f"shortest side {lengths.min():.2f} px)")
    turns = sides[:, 0] * np.roll(sides, -1, axis=0)[:, 1] - sides[:, 1] * np.roll(sides, -1, axis=0)[:, 0]
    sines = turns / (lengths * np.roll(lengths, -1))
    if np.abs(sines).min() < _MIN_SIN_ANGLE:
        raise PreprocessError(f"{where}: degenerate quad (three corners in a line)")
    if not (np.all(sines > 0) or np.all(sines < 0)):
        # A concave quad is not the image of a rectangle under any homography that keeps
        # the view in front of the camera: the warp would fold.
        raise PreprocessError(f"{where}: concave quad; a view's ROI must be convex")
    return quad


def view_homography(roi, size: tuple[int, int]) -> np.ndarray:
    """Homography from raw-frame pixels to view pixels.

    Parameters
    ----------
    roi : ``(4, 2)`` raw-frame corners in ROI order (module docstring).
    size : view ``(w, h)`` in pixels.

    Returns
    -------
    ``(3, 3)`` float64 ``H`` with ``H @ [x, y, 1] ∝ [u, v, 1]``, mapping ``roi[k]`` to
    :func:`view_corners` ``(size)[k]``; both sides in pixel-centre coordinates, as
    ``cv2.warpPerspective`` expects.
    """
    src = np.asarray(roi, np.float32)
    dst = view_corners(size).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def warp_view(frame: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resample one view out of a raw frame.

    Parameters
    ----------
    frame : raw frame ``(H_raw, W_raw, C)`` (any dtype OpenCV warps).
    H : ``(3, 3)`` raw → view homography (:func:`view_homography`).
    size : view ``(w, h)``.

    Returns
    -------
    ``(h, w, C)`` view image, bilinear (``INTER_LINEAR``).
    """
    # Border replication: the view's edge pixel centres lie half a pixel inside the ROI, so
    # for an ROI on the frame edge bilinear taps reach a quarter pixel past it; replication
    # is the clamped-edge value there rather than a black fringe.
    return cv2.warpPerspective(frame, np.asarray(H, np.float64), tuple(int(s) for s in size),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# --------------------------------------------------------------------------- session


@dataclass(frozen=True)
class PreprocessReport:
    """What :func:`preprocess_session` did.

    Attributes
    ----------
    session : the session folder.
    source : the frames folder or video that was read (``None`` if the session came with
        views and no frames).
    frame_size : raw ``(width, height)`` (``None`` when no frame was read).
    written : stems whose views were written by this run, in time order.
    skipped : number of frames whose views were already on disk (a resumed run).
    failures : one :class:`FrameError` per frame that could not be used.
    seconds : wall time of the run.
    """

    session: Path
    source: Path | None
    frame_size: tuple[int, int] | None
    written: tuple[str, ...] = ()
    skipped: int = 0
    failures: tuple[FrameError, ...] = field(default=())
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether every frame could be used (no ``failures``)."""
        return not self.failures


def _resolve_rig(session: Path, rig: Rig | str | os.PathLike | None) -> tuple[Rig, str]:
    if rig is None:
        rig = session / "rig.json"
    if isinstance(rig, Rig):
        return rig, "rig"
    return load_rig(rig), str(rig)


def preprocess_session(
    session_dir: str | os.PathLike,
    rig: Rig | str | os.PathLike | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    on_error: Callable[[FrameError], None] | None = None,
) -> PreprocessReport:
    """Write every view of every raw frame of a session: ``SESSION/views/<view>/<stem>.png``.

    Parameters
    ----------
    session_dir : the session folder (DESIGN.md). Raw frames are read from
        ``SESSION/frames/`` (images, or one video file).
    rig : a :class:`~autolabel.rig.Rig`, or the path of a ``rig.json``; default
        ``SESSION/rig.json``. Every view needs a ``roi``; its camera's ``image_size`` is
        the view size.
    progress : called as ``progress(frames_done, total)`` after each frame (``total`` is
        ``None`` for a video).
    on_error : called with each :class:`FrameError` (default ``warnings.warn``); all of
        them are also listed in the report.

    Returns
    -------
    :class:`PreprocessReport`. A frame whose views are all on disk already is skipped
    without being warped, so an interrupted run resumes where it stopped; writes are atomic.
    A session with ``views/`` and no ``frames/`` is returned as is (nothing to do).

    Raises
    ------
    PreprocessError
        Naming the rig file and view when a view has no ROI or its ROI does not fit the
        frames, or naming the frames folder when it holds no usable frames.
    RigError
        For an unreadable ``rig.json``.
    """
    t0 = time.perf_counter()
    session = Path(session_dir)
    source = session / FRAMES_DIR
    if not source.exists():
        if (session / VIEWS_DIR).is_dir():
            return PreprocessReport(session, None, None, seconds=time.perf_counter() - t0)
        raise PreprocessError(f"{session}: neither {FRAMES_DIR}/ nor {VIEWS_DIR}/ found")
    rig, rig_name = _resolve_rig(session, rig)
    views = rig.views
    for view in views:
        if rig.rois.get(view) is None:
            raise PreprocessError(f"{rig_name}: views.{view} has no 'roi'; cannot cut it from the raw frames")
    sizes = {view: rig[view].image_size for view in views}
    out = {view: session / VIEWS_DIR / view for view in views}

    def done(stem: str) -> bool:
        return all((out[view] / f"{stem}.png").is_file() for view in views)

    total = count_frames(source)
    failures: list[FrameError] = []
    written: list[str] = []
    n_tried, skipped = 0, 0
    frame_size, homographies = None, {}

    def tick() -> None:  # every frame counts for progress: written, skipped or failed
        nonlocal n_tried
        n_tried += 1
        if progress is not None:
            progress(n_tried, total)

    def fail(err: FrameError) -> None:
        failures.append(err)
        (on_error or warnings.warn)(err)

    def read_failed(err: FrameError) -> None:
        fail(err)
        tick()

    def skip(stem: str) -> bool:
        nonlocal skipped
        if done(stem):
            skipped += 1
            tick()
            return True
        return False

    for stem, rgb in iter_frames(source, on_error=read_failed, skip=skip):
        size = image_size(rgb)
        if frame_size is None:
            # The ROIs are checked against the first frame actually read: a bad ROI is a rig
            # error for every frame, so it stops the run instead of failing each frame.
            frame_size = size
            for view in views:
                roi = check_roi(rig.rois[view], frame_size, f"{rig_name}: views.{view}.roi")
                homographies[view] = view_homography(roi, sizes[view])
        if size != frame_size:
            fail(FrameError(source, stem, f"frame is {size[0]}×{size[1]}, the session's frames are "
                                          f"{frame_size[0]}×{frame_size[1]} (the ROIs are for one size)"))
        else:
            for view in views:
                write_png(out[view] / f"{stem}.png", warp_view(rgb, homographies[view], sizes[view]))
            written.append(stem)
        tick()
    return PreprocessReport(session, source, frame_size, tuple(written), skipped, tuple(failures),
                            time.perf_counter() - t0)
