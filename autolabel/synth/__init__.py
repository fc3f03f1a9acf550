"""Synthetic two-mirror sessions with ground truth, drawn without our rasterizer.

The rig follows the paper's apparatus (section 4.3): a Pixel-3-sized phone, a top mirror
parallel to the screen 78 mm above it and a rear mirror at 70° just above the front camera.
Each mirror view is a virtual camera, already un-mirrored, with a proper rotation:

* ``top`` sits at the front camera reflected in the plane ``z = 78`` (so 156 mm above the
  screen) and looks down at the screen; image up is the phone's top edge (+y).
* ``rear`` sits above the top edge and looks down the length of the phone toward the user;
  image right is the phone's −x, image down the phone's −z.

Fingers are a rigid distal phalanx (the mesh that is later fitted) plus a bent middle (or,
for the thumb, proximal) phalanx and the next segment, as a segmenter would see them. Masks
are drawn by OpenCV polygon fill of the projected triangles (``cv2.projectPoints``), so
nothing here shares code with :mod:`autolabel.rasterizer` beyond the camera parameters.
RGB views are painted back to front with Lambertian shading over a fixed background.

The last section renders what a user captures to calibrate the rig: a ChArUco board in
several poses and the screen's ArUco markers, seen through a view's camera
(:func:`synthetic_calibration_views`). Its planar-texture renderer (:func:`render_plane`)
maps every sub-pixel exactly through the lens and the plane's homography, so it shares
nothing with :mod:`autolabel.calibrate` beyond the pattern images.
"""

from ._calibration import BOARD_POSES, render_plane, synthetic_calibration_views, undistort_normalized
from ._draw import SKIN_RGB, background, draw_mask, draw_rgb, fill_triangles, project_cv
from ._finger import FINGERS, FPS, FingerShape, FingerState, finger_parts, pose_from_state, trajectory
from ._mask_noise import MaskNoise, corrupt_mask, gross_failure
from ._rig import PHONE, look_at, paper_rig
from ._session import SessionTruth, load_truth, make_session, truth_prep

__all__ = [
    "BOARD_POSES", "FINGERS", "FPS", "PHONE", "SKIN_RGB", "FingerShape", "FingerState", "MaskNoise", "SessionTruth",
    "background", "corrupt_mask", "draw_mask", "draw_rgb", "fill_triangles", "finger_parts", "gross_failure",
    "load_truth", "look_at", "make_session", "paper_rig", "pose_from_state", "project_cv", "render_plane",
    "synthetic_calibration_views", "trajectory", "truth_prep", "undistort_normalized",
]
