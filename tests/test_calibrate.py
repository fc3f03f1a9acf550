"""Calibration on synthetic renders through known virtual cameras.

The renderer (:func:`autolabel.synth.render_plane`) is independent of ``autolabel.calibrate``:
a planar texture (the board, or the screen image) is mapped into the view by the exact
homography of its known pose, ``H = K [r1 r2 t] A`` with ``A`` texture px → plane mm, and lens
distortion is applied exactly by ``cv2.remap`` with the inverse map (each distorted view pixel
is undistorted by fixed-point iteration, then sent through ``H⁻¹`` into the texture).
Rendering happens at ``SS``× the view size, blurred by a Gaussian lens PSF (σ = ``BLUR_PX``; a
symmetric blur moves no straight edge) and averaged down with ``INTER_AREA``, an antialiased
camera. The board poses and cameras are this file's own.
The screen's phone-frame placement is derived here from the documented convention, not
taken from ``marker_corners_phone``, so that test checks it.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.calibrate import (
    BoardSpec,
    CalibrationError,
    ScreenMarkers,
    Thresholds,
    board_image,
    calibrate_extrinsics,
    calibrate_folder,
    calibrate_intrinsics,
    calibrate_rig,
    calibrate_view,
    detect_board,
    detect_markers,
    generate_patterns,
    marker_corners_phone,
    screen_marker_image,
)
from autolabel.rig import load_rig
from autolabel.synth import render_plane

SIZE = (256, 256)  # view (w, h) px
SS = 4  # supersampling factor of the renderer
BLUR_PX = 0.5  # lens blur σ in view px: real views are never sharper than a pixel
BOARD = BoardSpec((5, 7), 8.0, 6.0, "DICT_4X4_50")
BOARD_PX_PER_MM = 10.0  # texture resolution: 80 px squares
SCREEN = ScreenMarkers(
    screen_px=(540, 1200), screen_mm=(67.5, 150.0), top_left_mm=(-33.75, -9.0),
    grid=(3, 4), marker_px=120, first_id=20, dictionary="DICT_4X4_50",
)

# Two plausible mirror cameras (intrinsics need not be the same in both views).
K_TOP = np.array([[300.0, 0.0, 129.3], [0.0, 303.0, 125.6], [0.0, 0.0, 1.0]])
K_REAR = np.array([[340.0, 0.0, 126.1], [0.0, 338.0, 131.2], [0.0, 0.0, 1.0]])
DIST_TOP = np.array([-0.08, 0.03, 0.0006, -0.0004, 0.0])  # mild barrel, exactly rendered
DIST_REAR = np.zeros(5)


# --------------------------------------------------------------------------- renderer


def look_at(center, target, up):
    """OpenCV (R, t) of a camera at ``center`` looking at ``target``; ``up`` points up in the image."""
    return synth.look_at(center, target, down_hint=-np.asarray(up, float))


def rot(rx=0.0, ry=0.0, rz=0.0):
    """Rotation from XYZ angles in degrees."""
    R = np.eye(3)
    for axis, a in zip(np.eye(3), np.radians([rx, ry, rz]), strict=True):
        R = cv2.Rodrigues(axis * a)[0] @ R
    return R


def render_view(texture, A, R, t, K, dist):
    """View (h, w) uint8 of a planar texture posed by ``X_cam = R X + t`` (``A``: texture px → plane mm)."""
    return render_plane(texture, A, R, t, K, dist, SIZE, SS, BLUR_PX)


def board_texture():
    return board_image(BOARD, BOARD_PX_PER_MM)


def board_A():
    s = 1.0 / BOARD_PX_PER_MM  # texture pixel (u, v) centre is at ((u + .5) s, (v + .5) s) mm
    return np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])


def screen_A(spec=SCREEN):
    """Map screen px → phone mm by the documented convention.

    The screen's top-left corner (outer edge of pixel (0, 0)) is at ``top_left_mm``, rows
    toward -y.
    """
    sx = spec.screen_mm[0] / spec.screen_px[0]
    sy = spec.screen_mm[1] / spec.screen_px[1]
    x0, y0 = spec.top_left_mm
    return np.array([[sx, 0, x0 + 0.5 * sx], [0, -sy, y0 - 0.5 * sy], [0, 0, 1.0]])


BOARD_CENTER_MM = np.array([20.0, 28.0, 0.0])

# (tilt_x°, tilt_y°, roll°, centre offset x mm, y mm, distance mm): varied tilt and placement
BOARD_POSES = [
    (0, 0, 0, 0, 0, 110),
    (30, 0, 5, -12, -8, 100),
    (-30, 0, -5, 12, 8, 100),
    (0, 35, 10, 10, -10, 105),
    (0, -35, -10, -10, 10, 105),
    (25, 25, 20, 14, 12, 115),
    (-25, 25, -15, -14, 12, 115),
    (25, -25, 0, 14, -12, 115),
    (-20, -30, 30, -14, -14, 120),
    (15, 10, 90, 0, 0, 95),
]


def render_board(pose, K, dist, texture):
    tx, ty, rz, ox, oy, d = pose
    R = rot(tx, ty, rz)
    t = np.array([ox, oy, d]) - R @ BOARD_CENTER_MM
    return render_view(texture, board_A(), R, t, K, dist)


def camera_top():
    # The top mirror's virtual camera: above the screen (2 × 78 mm is typical), looking down.
    return look_at([4.0, -70.0, 145.0], [0.0, -80.0, 0.0], up=[0.0, 1.0, 0.0])


def camera_rear():
    # The rear mirror's virtual camera: beyond the top edge, looking obliquely at the screen.
    return look_at([-5.0, 40.0, 100.0], [0.0, -55.0, 0.0], up=[0.0, 0.0, 1.0])


def angle_deg(Ra, Rb):
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@pytest.fixture(scope="module")
def top_views():
    tex = board_texture()
    boards = [render_board(p, K_TOP, DIST_TOP, tex) for p in BOARD_POSES]
    R, t = camera_top()
    screen = render_view(screen_marker_image(SCREEN), screen_A(), R, t, K_TOP, DIST_TOP)
    return boards, screen, R, t


@pytest.fixture(scope="module")
def rear_views():
    tex = board_texture()
    boards = [render_board(p, K_REAR, DIST_REAR, tex) for p in BOARD_POSES]
    R, t = camera_rear()
    screen = render_view(screen_marker_image(SCREEN), screen_A(), R, t, K_REAR, DIST_REAR)
    return boards, screen, R, t


# --------------------------------------------------------------------------- tests


def test_board_image_follows_the_board_frame():
    # The renderer above relies on it: texture pixel (u, v) centre = ((u + .5) / s, (v + .5) / s) mm.
    img = board_image(BOARD, BOARD_PX_PER_MM)
    cols, rows = BOARD.squares
    assert img.shape == (rows * 80, cols * 80)
    pad = 40
    det = detect_board(cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255), BOARD)
    assert det.ok and len(det.ids) == (cols - 1) * (rows - 1)
    mm = (det.image_px - pad + 0.5) / BOARD_PX_PER_MM
    np.testing.assert_allclose(mm, det.object_mm[:, :2], atol=0.02)


def test_marker_corners_phone_follow_the_screen_convention():
    corners = marker_corners_phone(SCREEN)
    assert sorted(corners) == list(SCREEN.marker_ids)
    # Detect the markers in the flat screen image, and map the detected corners (pixel
    # positions of pixel edges) to mm by the documented convention.
    image = cv2.copyMakeBorder(screen_marker_image(SCREEN), 10, 10, 10, 10, cv2.BORDER_CONSTANT, value=255)
    found = detect_markers(image, SCREEN)
    assert list(found.ids) == list(SCREEN.marker_ids)
    A = screen_A()
    for marker_id, px in zip(found.ids, found.corners_px, strict=True):
        uv1 = np.column_stack([px - 10, np.ones(4)])
        expected = (uv1 @ A.T)[:, :2]
        np.testing.assert_allclose(corners[marker_id][:, :2], expected, atol=0.05)
        np.testing.assert_array_equal(corners[marker_id][:, 2], 0.0)
    c = corners[SCREEN.first_id]  # TL, TR, BR, BL: x grows to the right, y falls downward
    assert c[1, 0] > c[0, 0] and c[3, 1] < c[0, 1]
    xs = np.concatenate([v[:, 0] for v in corners.values()])
    ys = np.concatenate([v[:, 1] for v in corners.values()])
    x0, y0 = SCREEN.top_left_mm
    assert xs.min() > x0 and xs.max() < x0 + SCREEN.screen_mm[0]
    assert ys.max() < y0 < 0 and ys.min() > y0 - SCREEN.screen_mm[1]


def _distortion_error_px(K_est, d_est, K, d, lo=32, hi=224):
    """Measure the largest disagreement (px) between the true and estimated lens distortion.

    As the displacement each model applies to a pixel, over the central part of the view.
    """
    u, v = np.meshgrid(np.linspace(lo, hi, 12), np.linspace(lo, hi, 12))
    px = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)

    def displacement(K_, d_):
        ideal = cv2.undistortPoints(px, K_, d_, P=K_, criteria=(3, 50, 1e-12))
        return (ideal - px).reshape(-1, 2)

    return float(np.abs(displacement(K_est, d_est) - displacement(K, d)).max())


@pytest.mark.parametrize("which", ["top", "rear"])
def test_intrinsics_recover_the_known_camera(which, request):
    boards, _, _, _ = request.getfixturevalue(f"{which}_views")
    K, d = (K_TOP, DIST_TOP) if which == "top" else (K_REAR, DIST_REAR)
    # RGB input is as good as gray
    images = [cv2.cvtColor(b, cv2.COLOR_GRAY2RGB) if i % 2 else b for i, b in enumerate(boards)]
    res = calibrate_intrinsics(images, BOARD)
    f_err = np.abs(np.diag(res.K)[:2] / np.diag(K)[:2] - 1)
    print(f"{which}: f error {100 * f_err.max():.3f} %, rms {res.rms_px:.3f} px, coverage {res.coverage:.2f}, "
          f"principal point off {np.abs(res.K[:2, 2] - K[:2, 2]).max():.2f} px")
    assert res.n_images_used == len(BOARD_POSES) and not res.skipped
    assert f_err.max() < 0.01
    assert res.rms_px < 0.3
    assert max(res.per_image_rms.values()) < 0.3
    assert np.abs(res.K[:2, 2] - K[:2, 2]).max() < 1.5
    assert res.coverage > 0.3
    assert res.dist.shape == (5,)
    assert _distortion_error_px(res.K, res.dist, K, d) < 0.3


@pytest.mark.parametrize("which", ["top", "rear"])
def test_extrinsics_recover_the_known_pose(which, request):
    _, screen, R, t = request.getfixturevalue(f"{which}_views")
    K, d = (K_TOP, DIST_TOP) if which == "top" else (K_REAR, DIST_REAR)
    res = calibrate_extrinsics(screen, K, d, SCREEN)
    pos_err = np.linalg.norm(res.center_mm - (-R.T @ t))
    ang_err = angle_deg(res.R, R)
    print(f"{which}: {res.n_markers} markers, rms {res.rms_px:.3f} px, position {pos_err:.3f} mm, angle {ang_err:.3f}°")
    assert res.n_markers >= 4 and set(res.ids) <= set(SCREEN.marker_ids)
    assert np.linalg.det(res.R) == pytest.approx(1.0, abs=1e-9)
    assert pos_err < 0.5
    assert ang_err < 0.2
    assert res.rms_px < 0.3


def _write_view(folder, boards, screen, rgb=False):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, b in enumerate(boards):
        paths.append(folder / f"board_{i:02d}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(b, cv2.COLOR_GRAY2BGR) if rgb else b)
    cv2.imwrite(str(folder / "screen.png"), screen)
    return paths


def test_calibrate_folder_writes_a_rig_of_the_known_cameras(tmp_path, top_views, rear_views):
    _write_view(tmp_path / "top", top_views[0], top_views[1], rgb=True)
    _write_view(tmp_path / "rear", rear_views[0], rear_views[1])
    blank = tmp_path / "rear" / "board_blank.png"
    cv2.imwrite(str(blank), np.full(SIZE[::-1], 255, np.uint8))
    broken = tmp_path / "rear" / "board_broken.png"
    broken.write_bytes(b"not a png")

    out = tmp_path / "out" / "rig.json"
    rig, report = calibrate_folder(tmp_path, out, BOARD, SCREEN)
    assert out.is_file() and report["rig"] == str(out)
    json.dumps(report)  # the report is JSON-ready
    loaded = load_rig(out)
    for view, (K, (_, _, R, t)) in {"top": (K_TOP, top_views), "rear": (K_REAR, rear_views)}.items():
        cam = loaded[view]
        assert cam.image_size == SIZE
        Re, te = np.asarray(cam.R, float), np.asarray(cam.t, float)
        pos_err = np.linalg.norm(-Re.T @ te - (-R.T @ t))
        ang_err = angle_deg(Re, R)
        f_err = np.abs(np.diag(np.asarray(cam.K, float))[:2] / np.diag(K)[:2] - 1).max()
        rep = report["views"][view]
        print(f"{view} end to end: f error {100 * f_err:.3f} %, rms {rep['intrinsics']['rms_px']:.3f} px, "
              f"position {pos_err:.3f} mm, angle {ang_err:.3f}°, marker rms {rep['extrinsics']['rms_px']:.3f} px")
        assert f_err < 0.01
        assert pos_err < 0.5
        assert ang_err < 0.2
        assert np.linalg.det(Re) > 0.999
    skipped = report["views"]["rear"]["intrinsics"]["skipped"]
    assert "board not found" in skipped[str(blank)]
    assert "unreadable" in skipped[str(broken)]
    warnings = " ".join(report["views"]["rear"]["warnings"])
    assert str(blank) in warnings and str(broken) in warnings
    assert report["views"]["top"]["warnings"] == []


def test_refuses_too_few_images_naming_the_view(top_views):
    boards, screen, _, _ = top_views
    with pytest.raises(CalibrationError, match=r"top: only 3 usable board images, need at least 4"):
        calibrate_view(boards[:3], screen, BOARD, SCREEN, view="top")


def test_refuses_when_boards_are_not_found_naming_the_files(tmp_path, rear_views):
    boards, screen, _, _ = rear_views
    _write_view(tmp_path / "rear", boards[:3], screen)
    _write_view(tmp_path / "top", boards, screen)
    blank = tmp_path / "rear" / "board_09.png"
    cv2.imwrite(str(blank), np.full(SIZE[::-1], 128, np.uint8))
    with pytest.raises(CalibrationError) as err:
        calibrate_folder(tmp_path, None, BOARD, SCREEN)
    msg = str(err.value)
    assert msg.startswith("rear: only 3 usable board images")
    assert f"{blank}: board not found" in msg
    assert "top" not in msg.replace(str(tmp_path), "")  # the top view was fine
    assert not (tmp_path / "rig.json").exists()


def test_refuses_poor_coverage():
    # Every view of the board sits in the same corner of the image: RMS is fine, but the
    # lens is only measured there.
    tex = board_texture()
    shifts = [(0, 0, 0), (15, 0, 5), (-15, 0, -5), (0, 15, 0), (0, -15, 10)]
    poses = [(tx, ty, rz, -24, -18, 130) for tx, ty, rz in shifts]
    boards = [render_board(p, K_TOP, DIST_TOP, tex) for p in poses]
    res = calibrate_intrinsics(boards, BOARD)
    assert res.n_images_used == len(poses) and res.rms_px < 0.3 and res.coverage < 0.2
    R, t = camera_top()
    screen = render_view(screen_marker_image(SCREEN), screen_A(), R, t, K_TOP, DIST_TOP)
    with pytest.raises(CalibrationError, match=r"top: board corners cover only \d+% of the image, need 30%"):
        calibrate_view(boards, screen, BOARD, SCREEN, view="top")


def test_refuses_a_high_rms(top_views):
    boards, screen, _, _ = top_views
    message = r"top: board reprojection RMS 0\.\d+ px exceeds 0\.01 px \(worst: image \d"
    with pytest.raises(CalibrationError, match=message):
        calibrate_view(boards, screen, BOARD, SCREEN, thresholds=Thresholds(max_rms_px=0.01), view="top")


@pytest.mark.parametrize("how", ["mirrored", "blank"])
def test_refuses_a_screen_image_without_markers(how, top_views):
    boards, screen, _, _ = top_views
    bad = np.fliplr(screen).copy() if how == "mirrored" else np.full_like(screen, 255)
    message = r"top: screen image: 0 screen markers found \[\], need at least 2 .*un-mirrored"
    with pytest.raises(CalibrationError, match=message):
        calibrate_view(boards, bad, BOARD, SCREEN, view="top")


def test_calibrate_rig_names_every_failing_view(top_views, rear_views):
    views = {"rear": (rear_views[0][:2], rear_views[1]), "top": (top_views[0], np.full_like(top_views[1], 255))}
    with pytest.raises(CalibrationError) as err:
        calibrate_rig(views, BOARD, SCREEN)
    lines = str(err.value).splitlines()
    assert lines[0].startswith("rear: only 2 usable") and lines[1].startswith("top: screen image: 0 screen markers")


def test_generate_patterns(tmp_path):
    paths = generate_patterns(tmp_path, BOARD, SCREEN, dpi=300)
    board = cv2.imread(str(paths["board"]), cv2.IMREAD_GRAYSCALE)
    cols, rows = BOARD.squares
    square_px = round(8.0 * 300 / 25.4)  # 94 px: squares are whole pixels
    assert board.shape == ((rows + 1) * square_px, (cols + 1) * square_px)  # half a square of margin
    det = detect_board(board, BOARD)
    assert det.ok and len(det.ids) == (cols - 1) * (rows - 1)
    from PIL import Image

    dpi = Image.open(paths["board"]).info["dpi"][0]
    assert dpi == pytest.approx(square_px / 8.0 * 25.4, rel=1e-3)  # prints squares of exactly 8 mm
    screen = cv2.imread(str(paths["screen"]), cv2.IMREAD_GRAYSCALE)
    assert screen.shape == SCREEN.screen_px[::-1]
    assert list(detect_markers(screen, SCREEN).ids) == list(SCREEN.marker_ids)


def test_specs_are_validated():
    with pytest.raises(ValueError, match="marker_mm < square_mm"):
        BoardSpec((5, 7), 8.0, 8.0)
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        BoardSpec(dictionary="DICT_9X9_1")
    with pytest.raises(ValueError, match="gaps"):
        ScreenMarkers(screen_px=(540, 1200), grid=(3, 4), marker_px=170)
    with pytest.raises(ValueError, match="overlap the board"):
        generate_patterns("unused", BOARD, ScreenMarkers(first_id=5))
