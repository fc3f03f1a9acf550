"""Synthetic two-mirror sessions with ground truth, drawn without our rasterizer.

The rig follows the paper's apparatus (section 4.3): a Pixel-3-sized phone, a top mirror
parallel to the screen 78 mm above it and a rear mirror at 70° just above the front camera.
Each mirror view is a virtual camera, already un-mirrored, with a proper rotation
(:func:`paper_rig`):

* ``top`` sits at the front camera reflected in the plane ``z = 78`` (so 156 mm above the
  screen) and looks down at the screen; image up is the phone's top edge (+y).
* ``rear`` sits above the top edge and looks down the length of the phone toward the user;
  image right is the phone's −x, image down the phone's −z.

Fingers are a rigid distal phalanx (the mesh that is later fitted) plus a bent middle (or,
for the thumb, proximal) phalanx and the next segment, as a segmenter would see them
(:func:`finger_parts`, moving by :func:`trajectory`). Masks are drawn by OpenCV polygon
fill of the projected triangles (``cv2.projectPoints``), so nothing here shares code with
:mod:`autolabel.rasterizer` beyond the camera parameters. (OpenCV's fill takes in every
pixel the outline touches: a mask is about half a pixel wider than the area it covers.)

Two kinds of session:

* :func:`make_session` writes preprocessed views and masks (``views/``, ``masks/``),
  painted back to front with Lambertian shading over a fixed background, optionally with
  segmenter-like mask noise (:class:`MaskNoise`): the fitter's test bed.
* :func:`make_raw_session` writes what users have: the phone camera's raw frames
  (``frames/*.jpg``), both mirror views in their ROIs (:func:`raw_layout`,
  :func:`compose_raw_frame`), and no masks; a :class:`RawScene` (presets in
  :data:`SCENES`) sets the backdrop (flat grey, a desk, the screen's changing app content,
  :func:`screen_content`), the skin tone (:data:`SKIN_TONES`), the rest of the hand
  (:func:`hand_parts`), frames without a hand, a long press, the finger leaving the view
  (:func:`timeline`), sensor noise, JPEG and motion blur. Its truth adds the exact masks of
  the finger and of the rest of the hand (:func:`draw_labels`): the front end's test bed.
  With :class:`PhotorealSettings` (the optional extra ``photoreal``, Mitsuba 3) the views
  are path traced instead, with the same truth.

Both return a :class:`SessionTruth`, also saved as ``truth.npz`` (:func:`load_truth`), and
write the phone's touch log ``touches.csv``: the frames in which the distal pad rests on the
screen (motion ``press``, thumb taps and drags; an index ``tap`` stops ~3 mm above it).

The calibration section renders what a user captures to calibrate the rig: a ChArUco
board in several poses and the screen's ArUco markers, seen through a view's camera
(:func:`synthetic_calibration_views`). Its planar-texture renderer (:func:`render_plane`)
maps every sub-pixel exactly through the lens and the plane's homography, so it shares
nothing with :mod:`autolabel.calibrate` beyond the pattern images.

Examples
--------
>>> import dataclasses
>>> from autolabel import synth
>>> scene = dataclasses.replace(synth.SCENES["cluttered"], skin_rgb=synth.SKIN_TONES["dark"])
>>> truth = synth.make_raw_session("SESSION", "left", "thumb", "drag", 60, scene, seed=3)  # doctest: +SKIP
>>> truth.full_mask.shape, truth.no_finger.sum()  # doctest: +SKIP
((60, 2, 256, 256), 10)
"""

from ._backdrop import screen_content
from ._calibration import BOARD_POSES, synthetic_calibration_views
from ._draw import SKIN_RGB, background, draw_labels, draw_mask, draw_rgb, fill_triangles, project_cv
from ._finger import FINGERS, FPS, FingerShape, FingerState, finger_parts, pose_from_state, timeline, trajectory
from ._hand import hand_parts
from ._mask_noise import MaskNoise, corrupt_mask, gross_failure
from ._photoreal import PhotorealSettings, render_coverage
from ._plane import render_plane, undistort_normalized
from ._raw import RawLayout, compose_raw_frame, raw_layout
from ._raw_session import make_raw_session
from ._rig import PHONE, look_at, paper_rig
from ._scene import BACKGROUNDS, SCENES, SKIN_TONES, RawScene
from ._session import SessionTruth, load_truth, make_session, truth_prep

__all__ = [
    "BACKGROUNDS", "BOARD_POSES", "FINGERS", "FPS", "PHONE", "SCENES", "SKIN_RGB", "SKIN_TONES", "FingerShape",
    "FingerState", "MaskNoise", "PhotorealSettings", "RawLayout", "RawScene", "SessionTruth", "background",
    "compose_raw_frame", "corrupt_mask", "draw_labels", "draw_mask", "draw_rgb", "fill_triangles", "finger_parts",
    "gross_failure", "hand_parts", "load_truth", "look_at", "make_raw_session", "make_session", "paper_rig",
    "pose_from_state", "project_cv", "raw_layout", "render_coverage", "render_plane", "screen_content",
    "synthetic_calibration_views", "timeline", "trajectory", "truth_prep", "undistort_normalized",
]
