"""Pure-JAX cameras, poses and soft silhouettes.

Conventions (:mod:`autolabel.conventions`): millimetres and radians; OpenCV cameras
``X_cam = R X + t``, pixel ``(0, 0)`` at the centre of the top-left pixel; poses map the
mesh frame to the phone frame. Rendering semantics (SoftRas) are in
:func:`soft_silhouette`'s module. Imports nothing else of ``autolabel``.
"""

from ._camera import Camera, project
from ._pose import Pose, so3_exp, so3_log
from ._silhouette import (
    SilhouetteSettings,
    render_silhouette,
    soft_silhouette,
    soft_silhouette_reference,
    window_origin,
)

__all__ = [
    "Camera", "Pose", "SilhouetteSettings", "project", "render_silhouette", "so3_exp", "so3_log",
    "soft_silhouette", "soft_silhouette_reference", "window_origin",
]
