"""Pure-JAX cameras, poses and soft silhouette rendering.

Conventions (DESIGN.md): millimetres and radians; OpenCV cameras ``X_cam = R X + t``,
pixel ``(0, 0)`` at the centre of the top-left pixel; poses map mesh frame → phone frame.
Imports nothing else of ``autolabel``.
"""

from ._camera import Camera, Z_NEAR_MM, distort, project, world_to_camera
from ._pose import Pose, hat, matrix_to_quaternion, so3_exp, so3_log
from ._rig import SCHEMA, VIEWS, Rig, RigError, load_rig, rig_from_json, save_rig
from ._silhouette import (
    SilhouetteSettings,
    render_silhouette,
    soft_silhouette,
    soft_silhouette_reference,
    tile_overflow,
    window_origin,
)

__all__ = [
    "Camera", "Z_NEAR_MM", "distort", "project", "world_to_camera",
    "Pose", "hat", "matrix_to_quaternion", "so3_exp", "so3_log",
    "SCHEMA", "VIEWS", "Rig", "RigError", "load_rig", "rig_from_json", "save_rig",
    "SilhouetteSettings", "render_silhouette", "soft_silhouette", "soft_silhouette_reference",
    "tile_overflow", "window_origin",
]
