"""Calibration of the two mirror views as virtual cameras (paper 3.1.2).

Each preprocessed view (``rear``, ``top``) is an ordinary pinhole camera with OpenCV's
distortion model (DESIGN.md): ``X_cam = R @ X_phone + t``, pixel ``(0, 0)`` at the centre of
the top-left pixel, millimetres throughout.

- **Intrinsics** ``K, dist`` come from several views of a small printed ChArUco board
  (:class:`BoardSpec`) held in front of the mirror, through :func:`cv2.calibrateCamera`.
  The board's absolute size does not change ``K`` or ``dist`` (a planar target known up to
  scale gives the same intrinsics), so a slightly mis-scaled print is harmless.
- **Extrinsics** ``R, t`` (phone frame → camera) come from one view of ArUco markers shown
  full-screen on the phone (:class:`ScreenMarkers`), whose corners are known in the phone
  frame, through :func:`cv2.solvePnP`. Here the screen's size and position in millimetres
  matter: they fix the scale and origin of the phone frame.

The phone frame: origin at the middle of the top bezel, x to the right seen from the front,
y toward the top edge (the screen lies at y < 0), z out of the screen. The screen lies in
the plane z = 0, so screen pixel rows (downward) go toward -y.

Views must already be un-mirrored by preprocessing: ArUco markers are chiral, so a mirrored
view shows no decodable marker, and an un-mirrored one gives a proper rotation (det R = +1).

Entry points: :func:`calibrate_folder` (what the CLI calls), :func:`calibrate_rig`,
:func:`calibrate_view`; the stages :func:`calibrate_intrinsics` and
:func:`calibrate_extrinsics`; :func:`generate_patterns` writes the board to print and the
image to show on the screen. A calibration that cannot be trusted raises
:class:`CalibrationError` with a message that names the view, the file and the reason.

Uses the OpenCV >= 4.7 ArUco API (``CharucoDetector``, ``ArucoDetector``,
``CharucoBoard.matchImagePoints``); the older ``calibrateCameraCharuco`` family is gone.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from .conventions import VIEWS
from .errors import CalibrationError
from .io import write_png
from .rasterizer import Camera
from .rig import PhoneGeometry, Rig, load_rig, save_rig

__all__ = [
    "CalibrationError", "BoardSpec", "ScreenMarkers", "Thresholds", "IntrinsicsSettings",
    "BoardDetection", "MarkerDetection", "IntrinsicsResult", "ExtrinsicsResult",
    "charuco_board", "board_image", "write_board", "screen_marker_image",
    "marker_corners_phone", "generate_patterns", "detect_board", "detect_markers",
    "calibrate_intrinsics", "calibrate_extrinsics", "calibrate_view", "calibrate_rig",
    "calibrate_folder",
]

#: An image as an array (gray, RGB or RGBA) or the path of an image file.
ImageLike = np.ndarray | str | os.PathLike

#: The default phone whose screen shows the markers: the paper's (a Pixel 3).
_PHONE = PhoneGeometry()
BOARD_FILE = "charuco_board.png"
SCREEN_FILE = "screen_markers.png"


# --------------------------------------------------------------------------- specs


def _dictionary(name: str) -> cv2.aruco.Dictionary:
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. 'DICT_4X4_50', 'DICT_5X5_100')")
    return cv2.aruco.getPredefinedDictionary(code)


def _dictionary_size(name: str) -> int:
    return int(_dictionary(name).bytesList.shape[0])


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: a chessboard whose white squares hold ArUco markers.

    Parameters
    ----------
    squares : (cols, rows)
        Number of chessboard squares across and down. An odd ``rows`` avoids OpenCV's
        4.6 change of pattern for even row counts (third-party boards may differ).
    square_mm, marker_mm : float
        Side of a chessboard square and of a marker, in mm (``marker_mm < square_mm``).
    dictionary : str
        OpenCV predefined dictionary name. The board uses marker ids ``0 .. n_markers - 1``.

    The defaults (5 × 7 squares of 8 mm, 40 × 56 mm) suit a mirror view of ~256 px whose
    camera is ~100 mm from the board.
    """

    squares: tuple[int, int] = (5, 7)
    square_mm: float = 8.0
    marker_mm: float = 6.0
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        cols, rows = self.squares
        if cols < 2 or rows < 2:
            raise ValueError(f"BoardSpec.squares must be at least (2, 2), got {self.squares}")
        if not 0 < self.marker_mm < self.square_mm:
            raise ValueError(
                f"BoardSpec: need 0 < marker_mm < square_mm, got {self.marker_mm} and {self.square_mm}"
            )
        if self.n_markers > _dictionary_size(self.dictionary):
            raise ValueError(
                f"BoardSpec: {self.n_markers} markers do not fit in {self.dictionary} "
                f"({_dictionary_size(self.dictionary)} ids)"
            )

    @property
    def n_markers(self) -> int:
        """Markers on the board (one per white square)."""
        return self.squares[0] * self.squares[1] // 2

    @property
    def marker_ids(self) -> range:
        """The board's marker ids, ``0 .. n_markers - 1``."""
        return range(self.n_markers)


@dataclass(frozen=True)
class ScreenMarkers:
    """A grid of ArUco markers shown full-screen on the phone, for the extrinsics.

    Parameters
    ----------
    screen_px : (width, height)
        The screen's resolution in pixels (portrait, as the marker image is shown).
    screen_mm : (width, height)
        The active screen area in mm. Measure it: it sets the scale of the phone frame.
    top_left_mm : (x, y)
        The phone-frame position (mm) of the screen's top-left corner (the outer edge of
        screen pixel (0, 0)); y < 0 since the origin is the middle of the top bezel.
    grid : (cols, rows)
        Markers across and down, spread evenly over the screen.
    marker_px : int
        Side of each marker in screen pixels, border included.
    first_id : int
        Id of the top-left marker; ids grow row by row. Keep them apart from the board's.
    dictionary : str
        OpenCV predefined dictionary name.
    """

    screen_px: tuple[int, int] = _PHONE.screen_size_px
    screen_mm: tuple[float, float] = _PHONE.screen_size_mm
    top_left_mm: tuple[float, float] = tuple(_PHONE.screen_corners_mm[0, :2].tolist())
    grid: tuple[int, int] = (3, 4)
    marker_px: int = 240
    first_id: int = 20
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        w, h = self.screen_px
        cols, rows = self.grid
        if min(w, h, cols, rows, self.marker_px) < 1 or min(self.screen_mm) <= 0:
            raise ValueError(f"ScreenMarkers: sizes must be positive, got {self}")
        if self.first_id < 0 or self.first_id + self.n_markers > _dictionary_size(self.dictionary):
            raise ValueError(
                f"ScreenMarkers: ids {self.first_id}..{self.first_id + self.n_markers - 1} "
                f"do not fit in {self.dictionary}"
            )
        # A marker needs a white quiet zone of at least one bit around it to be detected.
        bit = self.marker_px / (_dictionary(self.dictionary).markerSize + 2)
        gap_x = w / cols - self.marker_px
        gap_y = h / rows - self.marker_px
        if min(gap_x, gap_y) < 2 * bit:
            raise ValueError(
                f"ScreenMarkers: {cols}×{rows} markers of {self.marker_px} px leave gaps of "
                f"{gap_x:.0f}×{gap_y:.0f} px on a {w}×{h} px screen; need {2 * bit:.0f} px "
                "(a white border of one marker bit on each side)"
            )

    @staticmethod
    def from_phone(phone: PhoneGeometry, **kwargs) -> ScreenMarkers:
        """Markers on the screen of ``phone`` (size and position from it; the rest from ``kwargs``)."""
        return ScreenMarkers(screen_px=phone.screen_size_px, screen_mm=phone.screen_size_mm,
                             top_left_mm=tuple(phone.screen_corners_mm[0, :2].tolist()), **kwargs)

    @property
    def n_markers(self) -> int:
        """Markers in the grid."""
        return self.grid[0] * self.grid[1]

    @property
    def marker_ids(self) -> range:
        """Their ids, row by row."""
        return range(self.first_id, self.first_id + self.n_markers)

    @property
    def mm_per_px(self) -> tuple[float, float]:
        """Screen pixel pitch ``(x, y)`` in mm."""
        return self.screen_mm[0] / self.screen_px[0], self.screen_mm[1] / self.screen_px[1]


@dataclass(frozen=True)
class Thresholds:
    """When a view's calibration is refused.

    Defaults follow common practice for sub-pixel corner detectors; loosen them knowingly.

    Parameters
    ----------
    max_rms_px : float
        Largest accepted reprojection RMS (px) of the intrinsic calibration.
    min_coverage : float
        Smallest accepted fraction of the image area covered by the board corners (union
        of each image's convex hull). Distortion is only known where corners were seen.
    min_images : int
        Fewest usable board images.
    min_markers : int
        Fewest screen markers seen for the extrinsics.
    max_marker_rms_px : float
        Largest accepted reprojection RMS (px) of the screen-marker pose.
    """

    max_rms_px: float = 0.5
    min_coverage: float = 0.3
    min_images: int = 4
    min_markers: int = 2
    max_marker_rms_px: float = 0.5


@dataclass(frozen=True)
class IntrinsicsSettings:
    """The lens model that :func:`calibrate_intrinsics` fits.

    Parameters
    ----------
    fix_k3 : bool
        Hold k3 at 0. A small board seen in a few views cannot separate k3 from k1, k2;
        a free k3 fits noise and diverges in the image corners.
    zero_tangential : bool
        Hold p1, p2 at 0. Tangential terms trade off against the principal point, which
        a small board pins down poorly; the principal point matters more here, since
        1 px of it tilts the view's pose by ~0.2° at f = 300 px (measured on synthetic
        views: cy 2 px off with p1, p2 free, 0.1 px off with them held).
    min_corners : int
        Fewest ChArUco corners for an image to be used (a homography needs 4; the
        initial guess of ``calibrateCamera`` is poor with fewer than ~6).
    """

    fix_k3: bool = True
    zero_tangential: bool = True
    min_corners: int = 6

    @property
    def flags(self) -> int:
        """The ``cv2.calibrateCamera`` flags of these settings."""
        return (cv2.CALIB_FIX_K3 if self.fix_k3 else 0) | (
            cv2.CALIB_ZERO_TANGENT_DIST if self.zero_tangential else 0
        )


def _check_ids_apart(board: BoardSpec, markers: ScreenMarkers) -> None:
    if board.dictionary != markers.dictionary:
        return
    shared = set(board.marker_ids) & set(markers.marker_ids)
    if shared:
        raise ValueError(
            f"screen marker ids {markers.first_id}..{markers.marker_ids[-1]} overlap the board's "
            f"0..{board.n_markers - 1} in {board.dictionary}; set ScreenMarkers.first_id >= {board.n_markers}"
        )


# --------------------------------------------------------------------------- patterns


def charuco_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    """Build the OpenCV board object.

    Its frame: origin at the board's top-left corner, x right, y down, z = 0 on the board,
    in mm.
    """
    return cv2.aruco.CharucoBoard(
        tuple(spec.squares), float(spec.square_mm), float(spec.marker_mm), _dictionary(spec.dictionary)
    )


def board_image(spec: BoardSpec, px_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
    """Render a printable image of the board.

    Parameters
    ----------
    spec : BoardSpec
    px_per_mm : float
        Resolution. A square is rounded to a whole number of pixels,
        ``round(square_mm * px_per_mm)``, so that every square is identical.
    margin_mm : float
        White border around the board (mm), rounded to whole pixels.

    Returns
    -------
    (H, W) uint8 image, black on white. Without margin, pixel ``(u, v)`` covers board
    coordinates ``((u + 0.5) / s, (v + 0.5) / s)`` mm at its centre, with ``s`` the
    effective pixels per mm ``round(square_mm * px_per_mm) / square_mm``.
    """
    square_px = int(round(spec.square_mm * px_per_mm))
    if square_px < 6:
        raise ValueError(f"board_image: {px_per_mm} px/mm gives {square_px} px squares; need at least 6")
    cols, rows = spec.squares
    img = charuco_board(spec).generateImage((cols * square_px, rows * square_px), marginSize=0, borderBits=1)
    margin = int(round(margin_mm * square_px / spec.square_mm))
    if margin > 0:
        img = cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    return img


def write_board(path: str | os.PathLike, spec: BoardSpec, dpi: float = 300.0) -> Path:
    """Write the board as a PNG to print at 100 % scale, with half a square of margin.

    The file's DPI is the effective one (after rounding squares to whole pixels), so a
    print at actual size has squares of ``square_mm``. Measure the print anyway: the
    intrinsics do not depend on the scale, but a badly scaled print hints at a wrong setup.
    Returns the path written.
    """
    path = Path(path)
    square_px = int(round(spec.square_mm * dpi / 25.4))
    img = board_image(spec, square_px / spec.square_mm, margin_mm=spec.square_mm / 2)
    write_png(path, img, dpi=square_px / spec.square_mm * 25.4)
    return path


def _marker_origins_px(spec: ScreenMarkers) -> dict[int, tuple[int, int]]:
    """Screen-pixel column and row of each marker's top-left pixel, by id (row by row)."""
    w, h = spec.screen_px
    cols, rows = spec.grid
    out = {}
    for j in range(rows):
        for i in range(cols):
            c = int(round((i + 0.5) * w / cols - spec.marker_px / 2))
            r = int(round((j + 0.5) * h / rows - spec.marker_px / 2))
            out[spec.first_id + j * cols + i] = (c, r)
    return out


def screen_marker_image(spec: ScreenMarkers) -> np.ndarray:
    """Render the ``(height, width)`` uint8 image to show full-screen on the phone.

    Black markers on white, at the screen's native resolution so that no scaling moves the
    markers.
    """
    w, h = spec.screen_px
    img = np.full((h, w), 255, np.uint8)
    dictionary = _dictionary(spec.dictionary)
    for marker_id, (c, r) in _marker_origins_px(spec).items():
        img[r : r + spec.marker_px, c : c + spec.marker_px] = cv2.aruco.generateImageMarker(
            dictionary, marker_id, spec.marker_px, borderBits=1
        )
    return img


def marker_corners_phone(spec: ScreenMarkers) -> dict[int, np.ndarray]:
    """Compute the phone-frame corners (mm) of each displayed marker, by id.

    Returns ``{id: (4, 3) float64}`` in ArUco's corner order as seen on the screen image:
    top-left, top-right, bottom-right, bottom-left. A marker's outer corner is a pixel
    edge: screen column edge ``c`` lies at ``x = x0 + c · mm_per_px_x`` and row edge ``r`` at
    ``y = y0 - r · mm_per_px_y`` (rows go toward -y), with ``(x0, y0) = top_left_mm``; z = 0.
    """
    sx, sy = spec.mm_per_px
    x0, y0 = spec.top_left_mm
    s = spec.marker_px
    out = {}
    for marker_id, (c, r) in _marker_origins_px(spec).items():
        edges = np.array([[c, r], [c + s, r], [c + s, r + s], [c, r + s]], np.float64)
        out[marker_id] = np.column_stack([x0 + edges[:, 0] * sx, y0 - edges[:, 1] * sy, np.zeros(4)])
    return out


def generate_patterns(
    out_dir: str | os.PathLike,
    board_spec: BoardSpec = BoardSpec(),
    markers_spec: ScreenMarkers = ScreenMarkers(),
    dpi: float = 300.0,
) -> dict[str, Path]:
    """Write the printable board and the screen marker image.

    Returns ``{"board": out_dir/charuco_board.png, "screen": out_dir/screen_markers.png}``.
    """
    _check_ids_apart(board_spec, markers_spec)
    out_dir = Path(out_dir)
    board = write_board(out_dir / BOARD_FILE, board_spec, dpi)
    screen = out_dir / SCREEN_FILE
    write_png(screen, screen_marker_image(markers_spec))
    return {"board": board, "screen": screen}


# --------------------------------------------------------------------------- detection


def _gray(image: np.ndarray) -> np.ndarray:
    """Any gray / RGB / RGBA image as 8-bit gray (channel order is immaterial to detection)."""
    img = np.asarray(image)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = img.astype(np.float64)
        scale = 255.0 if np.nanmax(img) <= 1.0 else 1.0
        img = np.clip(np.nan_to_num(img) * scale, 0, 255).round().astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        code = {3: cv2.COLOR_RGB2GRAY, 4: cv2.COLOR_RGBA2GRAY}.get(img.shape[2])
        if code is None:
            raise CalibrationError(f"image with {img.shape[2]} channels; expected 1, 3 or 4")
        img = cv2.cvtColor(img, code)
    if img.ndim != 2:
        raise CalibrationError(f"expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    return np.ascontiguousarray(img)


@dataclass(frozen=True)
class BoardDetection:
    """ChArUco corners found in one image; ``reason`` is empty when the image is usable.

    ``image_px (N, 2)`` pixel positions, ``object_mm (N, 3)`` the same corners in the board
    frame, ``ids (N,)`` corner ids, ``n_markers`` board markers decoded.
    """

    image_px: np.ndarray
    object_mm: np.ndarray
    ids: np.ndarray
    n_markers: int
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Whether the image is usable (``reason`` is empty)."""
        return not self.reason


def detect_board(image: np.ndarray, spec: BoardSpec, min_corners: int = 6) -> BoardDetection:
    """Find the ChArUco board's inner corners in one image, to sub-pixel precision.

    OpenCV's detection, then ``cornerSubPix`` with a window fitted to the board's squares.
    Returns a :class:`BoardDetection`; when fewer than ``min_corners`` corners are found,
    or they lie on one line, its ``reason`` says so (failure is a value here).
    """
    board = charuco_board(spec)
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(_gray(image))
    n_markers = 0 if marker_ids is None else len(marker_ids)
    empty = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int)
    if ids is None or len(ids) == 0:
        return BoardDetection(*empty, n_markers, f"board not found ({n_markers} board markers decoded)")
    obj, img = board.matchImagePoints(corners, ids)  # pyright: ignore[reportCallIssue, reportArgumentType]
    obj = np.asarray(obj, np.float64).reshape(-1, 3)
    ids = np.asarray(ids).ravel().astype(int)
    img = _polish_saddles(_gray(image), np.asarray(img, np.float64).reshape(-1, 2), spec)
    if len(ids) < min_corners:
        return BoardDetection(img, obj, ids, n_markers, f"only {len(ids)} board corners found, need {min_corners}")
    if board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return BoardDetection(img, obj, ids, n_markers, "board corners lie on one line")
    return BoardDetection(img, obj, ids, n_markers)


def _polish_saddles(gray: np.ndarray, corners: np.ndarray, spec: BoardSpec) -> np.ndarray:
    """Re-run ``cornerSubPix`` on the ChArUco corners with a window sized to the board.

    The detector's own refinement left ~0.19 px RMS on sharp synthetic views; a window
    that stays inside the white margin between a square's corner and its marker,
    ``(square - marker) / 2``, brought it to ~0.05 px. A corner that moves by more than
    1 px was pulled off by something else (a marker edge, glare) and keeps its position.
    """
    if len(corners) < 2:
        return corners
    d = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    square_px = float(np.median(d.min(1)))
    margin_px = 0.5 * (spec.square_mm - spec.marker_mm) / spec.square_mm * square_px
    half = int(np.clip(np.floor(margin_px) - 1, 2, 5))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    polished = cv2.cornerSubPix(
        gray, corners.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), criteria
    ).reshape(-1, 2).astype(np.float64)
    moved = np.linalg.norm(polished - corners, axis=1) > 1.0
    polished[moved] = corners[moved]
    return polished


@dataclass(frozen=True)
class MarkerDetection:
    """Screen markers found in one image.

    Attributes
    ----------
    ids : ``(M,)`` the screen markers' ids.
    corners_px : ``(M, 4, 2)`` their corners (ArUco order TL, TR, BR, BL).
    other_ids : decoded ids that are not screen markers.
    """

    ids: np.ndarray
    corners_px: np.ndarray
    other_ids: tuple[int, ...] = ()


def detect_markers(image: np.ndarray, spec: ScreenMarkers) -> MarkerDetection:
    """Detect the screen's ArUco markers with sub-pixel corner refinement.

    Ids outside ``spec.marker_ids`` (a board in the picture, another dictionary's false
    match) are set aside in ``other_ids`` rather than used.
    """
    params = cv2.aruco.DetectorParameters()
    # A first sub-pixel estimate; calibrate_extrinsics refines the corners from the edges.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(_dictionary(spec.dictionary), params)
    corners, ids, _ = detector.detectMarkers(_gray(image))
    if ids is None or len(ids) == 0:
        return MarkerDetection(np.zeros(0, int), np.zeros((0, 4, 2)))
    ids = np.asarray(ids).ravel().astype(int)
    corners = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    wanted = set(spec.marker_ids)
    keep = np.array([i in wanted for i in ids])
    # A marker id decoded twice is ambiguous (a reflection, a second phone): drop both.
    uniq, counts = np.unique(ids[keep], return_counts=True)
    dup = set(uniq[counts > 1].tolist())
    keep &= np.array([i not in dup for i in ids])
    order = np.argsort(ids[keep])
    return MarkerDetection(
        ids[keep][order], corners[keep][order], tuple(sorted(set(ids[~keep].tolist())))
    )


# --------------------------------------------------------------------------- intrinsics


@dataclass(frozen=True)
class IntrinsicsResult:
    """Intrinsic calibration of one view.

    ``K (3, 3)`` px, ``dist (5,)`` OpenCV (k1, k2, p1, p2, k3); ``rms_px`` the reprojection
    RMS over all corners; ``n_images_used``; ``coverage`` the fraction of the image area
    inside the union of each used image's corner hull; ``per_image_rms`` ``{name: px}`` for
    the used images; ``skipped`` ``{name: reason}`` for the others; ``image_size (w, h)``.
    """

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    n_images_used: int
    coverage: float
    per_image_rms: dict[str, float]
    skipped: dict[str, str] = field(default_factory=dict)
    image_size: tuple[int, int] = (0, 0)


def _coverage(points: Sequence[np.ndarray], image_size: tuple[int, int]) -> float:
    w, h = image_size
    mask = np.zeros((h, w), np.uint8)
    for pts in points:
        hull = cv2.convexHull(pts.astype(np.float32))
        cv2.fillConvexPoly(mask, np.round(hull.reshape(-1, 2) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return float(mask.mean())


def _rms(residuals: np.ndarray) -> float:
    """RMS of 2D residual lengths, as ``cv2.calibrateCamera`` reports it."""
    return float(np.sqrt(np.mean(np.sum(np.square(residuals), axis=-1)))) if len(residuals) else 0.0


def _names(images: Sequence[ImageLike], names: Sequence[str] | None) -> list[str]:
    if names is not None:
        if len(names) != len(images):
            raise ValueError(f"{len(names)} names for {len(images)} images")
        return [str(n) for n in names]
    return [str(im) if isinstance(im, (str, os.PathLike)) else f"image {i}" for i, im in enumerate(images)]


def _read(image: ImageLike) -> tuple[np.ndarray | None, str]:
    """Read an image: ``(array, "")``, or ``(None, reason)`` for a file that cannot be read."""
    if not isinstance(image, (str, os.PathLike)):
        return np.asarray(image), ""
    path = Path(image)
    if not path.is_file():
        return None, "file not found"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        return None, "unreadable image file"
    return img, ""


def _image_size(img: np.ndarray) -> tuple[int, int]:
    return int(img.shape[1]), int(img.shape[0])


def calibrate_intrinsics(
    images: Sequence[ImageLike],
    spec: BoardSpec,
    *,
    names: Sequence[str] | None = None,
    image_size: tuple[int, int] | None = None,
    settings: IntrinsicsSettings = IntrinsicsSettings(),
    min_images: int = 4,
) -> IntrinsicsResult:
    """Intrinsics ``K, dist`` of one view from images of the ChArUco board.

    Images where the board is not found, unreadable files and images of another size are
    skipped and listed in ``skipped`` with the reason.

    Parameters
    ----------
    images : sequence of arrays (gray, RGB) or image paths
    spec : BoardSpec
    names : labels for the messages (default: the paths, or "image i")
    image_size : (w, h) of the view; default the first readable image's size
    settings : IntrinsicsSettings
    min_images : fewest usable images; below it :class:`CalibrationError` lists why each
        other image was skipped.

    Returns
    -------
    IntrinsicsResult
    """
    labels = _names(images, names)
    detections: dict[str, BoardDetection] = {}
    skipped: dict[str, str] = {}
    for label, image in zip(labels, images, strict=True):
        img, reason = _read(image)
        if img is None:
            skipped[label] = reason
            continue
        if image_size is None:
            image_size = _image_size(img)
        if _image_size(img) != tuple(image_size):
            skipped[label] = f"size {_image_size(img)} differs from the view's {tuple(image_size)}"
            continue
        det = detect_board(img, spec, settings.min_corners)
        if det.ok:
            detections[label] = det
        else:
            skipped[label] = det.reason
    if len(detections) < max(min_images, 1):
        why = "; ".join(f"{k}: {v}" for k, v in skipped.items()) or "no images given"
        raise CalibrationError(
            f"only {len(detections)} usable board images, need at least {min_images} ({why})"
        )

    assert image_size is not None  # set from the first readable image, and there is one
    size = (int(image_size[0]), int(image_size[1]))
    obj = [d.object_mm.astype(np.float32) for d in detections.values()]
    img_pts = [d.image_px.astype(np.float32) for d in detections.values()]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj, img_pts, size, None, None, flags=settings.flags, criteria=criteria  # pyright: ignore[reportArgumentType, reportCallIssue]
    )
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    dist = np.concatenate([dist, np.zeros(max(0, 5 - dist.size))])[:5]

    per_image, all_res = {}, []
    for label, o, p, rv, tv in zip(detections, obj, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        res = proj.reshape(-1, 2) - p
        per_image[label] = _rms(res)
        all_res.append(res)
    return IntrinsicsResult(
        K=np.asarray(K, np.float64),
        dist=dist,
        rms_px=_rms(np.concatenate(all_res)),
        n_images_used=len(detections),
        coverage=_coverage(img_pts, size),
        per_image_rms=per_image,
        skipped=skipped,
        image_size=size,
    )


# --------------------------------------------------------------------------- extrinsics


def _edge_points(gray, a, b, outward, half_bit_px, step=0.1):
    """Sub-pixel points of the straight edge from ``a`` to ``b`` (dark inside, light outside).

    Each sample is a profile across the edge, from the middle of the black border bit to
    the middle of the white quiet zone; the edge lies where the dark area ends, i.e.
    ``tau_end - integral(normalised profile)``. Unlike a threshold crossing or a corner
    detector this is unbiased under any symmetric blur.
    """
    length = np.linalg.norm(b - a)
    s = np.linspace(0.15, 0.85, max(5, int(0.7 * length)))  # keep off the rounded corners
    tau = np.arange(-half_bit_px, half_bit_px + 1e-9, step)
    base = a + s[:, None] * (b - a)
    pts = (base[:, None, :] + tau[None, :, None] * outward).astype(np.float32)
    prof = cv2.remap(gray, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dark, light = prof[:, :1], prof[:, -1:]
    contrast = (light - dark).ravel()
    frac = np.clip((prof - dark) / np.maximum(light - dark, 1e-6), 0.0, 1.0)
    edge_tau = tau[-1] - 0.5 * step * (frac[:, 1:] + frac[:, :-1]).sum(1)
    good = contrast > 20.0  # grey levels: a profile without a clear edge says nothing
    return base[good] + edge_tau[good, None] * outward


def _refine_marker_corners(
    gray: np.ndarray, corners: np.ndarray, K: np.ndarray, dist: np.ndarray, bits: int
) -> np.ndarray:
    """Marker corners ``(M, 4, 2)`` px as intersections of their four fitted outer edges.

    Corner detectors are biased at a marker's outer (convex) corner, which blur rounds
    off: ``CORNER_REFINE_SUBPIX`` left 0.36 px RMS on synthetic views, the position off
    by 0.9 mm. Here edge points are undistorted with ``K, dist`` so that each edge is an
    exact straight line, fitted by total least squares; the intersections are distorted
    back to pixels (0.004–0.1 px RMS on the same views). A marker whose edges cannot be
    fitted keeps OpenCV's corners.
    """
    g = gray.astype(np.float32)
    out = np.asarray(corners, np.float64).copy()
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    for m, c in enumerate(out.copy()):
        centre = c.mean(0)
        lines = []
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            e = (b - a) / np.linalg.norm(b - a)
            outward = np.array([e[1], -e[0]])
            if outward @ (a - centre) < 0:
                outward = -outward
            # the bit size across this edge, from the two sides that cross it
            across = 0.5 * (np.linalg.norm(c[k] - c[k - 1]) + np.linalg.norm(c[(k + 1) % 4] - c[(k + 2) % 4]))
            half_bit = 0.5 * across / (bits + 2)
            if half_bit < 0.5:  # a bit under a pixel wide: no room for a profile
                break
            pts = _edge_points(g, a, b, outward, half_bit)
            if len(pts) < 3:
                break
            xy = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist, criteria=criteria).reshape(-1, 2)
            mu = xy.mean(0)
            normal = np.linalg.svd(xy - mu)[2][1]
            lines.append(np.array([normal[0], normal[1], -normal @ mu]))
        if len(lines) < 4:
            continue
        hom = np.array([np.cross(lines[k - 1], lines[k]) for k in range(4)])
        if np.any(np.abs(hom[:, 2]) < 1e-12):
            continue
        xy = hom[:, :2] / hom[:, 2:]
        px, _ = cv2.projectPoints(np.column_stack([xy, np.ones(4)]), np.zeros(3), np.zeros(3), K, dist)
        px = px.reshape(4, 2)
        if np.all(np.linalg.norm(px - c, axis=1) < 2.0):  # else the fit locked onto something else
            out[m] = px
    return out


@dataclass(frozen=True)
class ExtrinsicsResult:
    """Pose of one view in the phone frame: ``X_cam = R @ X_phone + t``.

    ``R (3, 3)`` a proper rotation, ``t (3,)`` mm, ``rms_px`` marker-corner reprojection
    RMS, ``n_markers`` markers used, ``ids`` their ids.
    """

    R: np.ndarray
    t: np.ndarray
    rms_px: float
    n_markers: int
    ids: tuple[int, ...] = ()

    @property
    def center_mm(self) -> np.ndarray:
        """The camera's optical centre in the phone frame, ``-Rᵀ t``."""
        return -self.R.T @ self.t


def calibrate_extrinsics(
    image: ImageLike,
    K: np.ndarray,
    dist: np.ndarray,
    markers_spec: ScreenMarkers,
    *,
    min_markers: int = 2,
    name: str | None = None,
) -> ExtrinsicsResult:
    """Pose of a calibrated view from the screen markers it sees.

    Each marker's corners are re-measured as intersections of its four outer edges
    (fitted in undistorted coordinates, unbiased by blur). The corners are coplanar
    (z = 0), so the pose starts from IPPE (the exact planar solution) and is polished by
    Levenberg–Marquardt on all corners.

    Parameters
    ----------
    image : the view showing :func:`screen_marker_image` on the phone (array or path)
    K, dist : the view's intrinsics (px; OpenCV distortion)
    markers_spec : ScreenMarkers
    min_markers : fewest markers to accept; fewer raises :class:`CalibrationError`.
    name : label of the image for messages (default its path, or "screen image")

    Returns
    -------
    ExtrinsicsResult
    """
    if name is None:
        name = str(image) if isinstance(image, (str, os.PathLike)) else "screen image"
    img, reason = _read(image)
    if img is None:
        raise CalibrationError(f"{name}: {reason}")
    found = detect_markers(img, markers_spec)
    if len(found.ids) < max(min_markers, 1):
        hint = (
            f" (decoded other ids {list(found.other_ids)}: is this the board, or the wrong ScreenMarkers spec?)"
            if found.other_ids
            else " (is the marker image shown full-screen, in focus, and the view un-mirrored?)"
        )
        raise CalibrationError(
            f"{name}: {len(found.ids)} screen markers found {list(found.ids)}, need at least {min_markers}{hint}"
        )
    known = marker_corners_phone(markers_spec)
    obj = np.concatenate([known[i] for i in found.ids])
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64).ravel()
    bits = _dictionary(markers_spec.dictionary).markerSize
    pts = _refine_marker_corners(_gray(img), found.corners_px, K, dist, bits).reshape(-1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, pts, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError(f"{name}: solvePnP found no pose for {len(found.ids)} markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, pts, K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    det = np.linalg.det(R)
    if det < 0.5:  # cannot happen through Rodrigues; guards the rig's det +1 contract
        raise CalibrationError(f"{name}: pose has det R = {det:+.3f}; the view must be un-mirrored")
    return ExtrinsicsResult(
        R=R, t=tvec.ravel(), rms_px=_rms(proj.reshape(-1, 2) - pts),
        n_markers=len(found.ids), ids=tuple(int(i) for i in found.ids),
    )


# --------------------------------------------------------------------------- views and rig


def _intrinsics_problems(res: IntrinsicsResult, th: Thresholds) -> list[str]:
    problems = []
    if res.rms_px > th.max_rms_px:
        worst = sorted(res.per_image_rms.items(), key=lambda kv: -kv[1])[:3]
        problems.append(
            f"board reprojection RMS {res.rms_px:.3f} px exceeds {th.max_rms_px} px "
            f"(worst: {', '.join(f'{k} {v:.2f} px' for k, v in worst)}; blur, glare or a bent print?)"
        )
    if res.coverage < th.min_coverage:
        problems.append(
            f"board corners cover only {res.coverage:.0%} of the image, need {th.min_coverage:.0%} "
            "(move the board over the whole view, corners and edges included)"
        )
    return problems


def calibrate_view(
    board_images: Sequence[ImageLike],
    screen_image: ImageLike,
    board_spec: BoardSpec = BoardSpec(),
    markers_spec: ScreenMarkers = ScreenMarkers(),
    image_size: tuple[int, int] | None = None,
    thresholds: Thresholds = Thresholds(),
    *,
    view: str = "view",
    names: Sequence[str] | None = None,
    settings: IntrinsicsSettings = IntrinsicsSettings(),
) -> tuple[Camera, dict]:
    """Calibrate one view: intrinsics from the board images, pose from the screen image.

    Parameters
    ----------
    board_images : arrays or paths of the ChArUco board seen in this view
    screen_image : array or path of the view showing the screen markers
    board_spec, markers_spec : the patterns used
    image_size : (w, h) of the view; default the first board image's size
    thresholds : when to refuse (see :class:`Thresholds`)
    view : the view's name, for messages
    names : labels of the board images for messages (default their paths)
    settings : IntrinsicsSettings

    Returns
    -------
    (Camera, report) where report is a JSON-ready dict of figures and warnings.

    Raises
    ------
    CalibrationError
        Naming the view, the file and why.
    """
    _check_ids_apart(board_spec, markers_spec)
    try:
        intr = calibrate_intrinsics(
            board_images, board_spec, names=names, image_size=image_size,
            settings=settings, min_images=thresholds.min_images,
        )
    except CalibrationError as e:
        raise CalibrationError(f"{view}: {e}") from None
    problems = _intrinsics_problems(intr, thresholds)
    if problems:
        raise CalibrationError(f"{view}: " + "; ".join(problems))

    screen_arr, reason = _read(screen_image)
    screen_name = str(screen_image) if isinstance(screen_image, (str, os.PathLike)) else "screen image"
    if screen_arr is None:
        raise CalibrationError(f"{view}: {screen_name}: {reason}")
    if _image_size(screen_arr) != intr.image_size:
        raise CalibrationError(
            f"{view}: {screen_name}: size {_image_size(screen_arr)} differs from the board images' {intr.image_size}"
        )
    try:
        extr = calibrate_extrinsics(
            screen_arr, intr.K, intr.dist, markers_spec, min_markers=thresholds.min_markers, name=screen_name
        )
    except CalibrationError as e:
        raise CalibrationError(f"{view}: {e}") from None
    if extr.rms_px > thresholds.max_marker_rms_px:
        raise CalibrationError(
            f"{view}: {screen_name}: screen-marker reprojection RMS {extr.rms_px:.3f} px exceeds "
            f"{thresholds.max_marker_rms_px} px (wrong screen size or offset in ScreenMarkers?)"
        )

    warnings = [f"skipped {k}: {v}" for k, v in intr.skipped.items()]
    warnings += [
        f"{k}: reprojection RMS {v:.2f} px, above {thresholds.max_rms_px} px"
        for k, v in intr.per_image_rms.items() if v > thresholds.max_rms_px
    ]
    camera = Camera(
        jnp.asarray(intr.K, jnp.float32), jnp.asarray(intr.dist, jnp.float32),
        jnp.asarray(extr.R, jnp.float32), jnp.asarray(extr.t, jnp.float32), intr.image_size,
    )
    report = {
        "view": view,
        "image_size": list(intr.image_size),
        "intrinsics": {
            "rms_px": intr.rms_px,
            "n_images_used": intr.n_images_used,
            "coverage": intr.coverage,
            "per_image_rms": intr.per_image_rms,
            "skipped": intr.skipped,
            "K": intr.K.tolist(),
            "dist": intr.dist.tolist(),
        },
        "extrinsics": {
            "rms_px": extr.rms_px,
            "n_markers": extr.n_markers,
            "ids": list(extr.ids),
            "center_mm": extr.center_mm.tolist(),
        },
        "warnings": warnings,
    }
    return camera, report


def calibrate_rig(
    views: Mapping[str, tuple[Sequence[ImageLike], ImageLike]],
    board_spec: BoardSpec = BoardSpec(),
    markers_spec: ScreenMarkers = ScreenMarkers(),
    thresholds: Thresholds = Thresholds(),
    *,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    rois: Mapping[str, np.ndarray | None] | None = None,
    settings: IntrinsicsSettings = IntrinsicsSettings(),
) -> tuple[Rig, dict]:
    """Calibrate every view: ``views = {"rear": (board_images, screen_image), "top": ...}``.

    All views are attempted before failing, so one :class:`CalibrationError` names every
    view at fault. ``rois`` (raw-frame quads, optional) are passed into the :class:`Rig`.

    Returns
    -------
    (Rig, report) with ``report = {"views": {view: calibrate_view report}}``.
    """
    cameras, reports, errors = {}, {}, []
    for name, (board_images, screen_image) in views.items():
        size = None if image_sizes is None else image_sizes.get(name)
        try:
            cameras[name], reports[name] = calibrate_view(
                board_images, screen_image, board_spec, markers_spec, size, thresholds,
                view=name, settings=settings,
            )
        except CalibrationError as e:
            errors.append(str(e))
    if errors:
        raise CalibrationError("\n".join(errors))
    rois = dict(rois or {})
    pitch = np.asarray(markers_spec.mm_per_px)
    origin = np.asarray(markers_spec.top_left_mm) + 0.5 * pitch * [1.0, -1.0]  # the centre of screen pixel (0, 0)
    phone = dataclasses.replace(PhoneGeometry(), screen_size_px=tuple(markers_spec.screen_px),
                                screen_size_mm=tuple(markers_spec.screen_mm),
                                screen_origin_mm=(float(origin[0]), float(origin[1]), 0.0))
    return Rig(cameras, {v: rois.get(v) for v in cameras}, phone), {"views": reports}


def calibrate_folder(
    folder: str | os.PathLike,
    out_rig_path: str | os.PathLike | None = None,
    board_spec: BoardSpec = BoardSpec(),
    markers_spec: ScreenMarkers = ScreenMarkers(),
    thresholds: Thresholds = Thresholds(),
    *,
    views: Sequence[str] = VIEWS,
    rois: Mapping[str, np.ndarray | None] | None = None,
    settings: IntrinsicsSettings = IntrinsicsSettings(),
) -> tuple[Rig, dict]:
    """Calibrate from ``folder/{view}/board_*.png`` and ``folder/{view}/screen.png``; write ``rig.json``.

    Board images that cannot be read or show no board are skipped, with a warning in the
    report; the calibration fails only when too few remain. The written rig is read back
    with :func:`load_rig`, so a file that exists is a valid one.

    Parameters
    ----------
    folder : the calibration capture folder (preprocessed view images)
    out_rig_path : where to write; default ``folder/rig.json``
    board_spec, markers_spec, thresholds, settings : see the classes
    views : view names (sub-folders) to calibrate
    rois : optional raw-frame quads per view, stored in the rig

    Returns
    -------
    (Rig, report); ``report["rig"]`` is the path written.
    """
    folder = Path(folder)
    out = folder / "rig.json" if out_rig_path is None else Path(out_rig_path)
    inputs = {}
    for view in views:
        sub = folder / view
        if not sub.is_dir():
            raise CalibrationError(f"{view}: folder {sub} not found")
        boards = sorted(sub.glob("board_*.png"))
        if not boards:
            raise CalibrationError(f"{view}: no board_*.png images in {sub}")
        screen = sub / "screen.png"
        if not screen.is_file():
            raise CalibrationError(f"{view}: {screen} not found (the view showing the screen markers)")
        inputs[view] = (boards, screen)
    rig, report = calibrate_rig(inputs, board_spec, markers_spec, thresholds, rois=rois, settings=settings)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_rig(rig, out)
    load_rig(out, required=tuple(views))
    report["rig"] = str(out)
    return rig, report
