"""The conventions every module follows, stated once (DESIGN.md has the full text).

- **Units**: millimetres, radians, pixels. Names carry the unit where it could be
  ambiguous (``_mm``, ``_px``, ``_deg``).
- **Phone frame**: origin at the middle of the top bezel; ``x`` to the right seen from the
  front, ``y`` toward the top edge (the screen lies at ``y < 0``), ``z`` out of the screen
  toward the user (fingers above the screen have ``z > 0``). Right-handed.
- **Cameras**: OpenCV's model. ``X_cam = R @ X_phone + t``; pixel = ``K · distort(X_cam / z)``
  with the ``dist`` vector ``(k1, k2, p1, p2[, k3])``. Pixel ``(0, 0)`` is the centre of the
  top-left pixel; ``u`` grows to the right, ``v`` downward; image sizes are ``(width,
  height)``, arrays ``(H, W)``.
- **Poses** map the phalanx-mesh frame to the phone frame; datasets store the rotation as a
  row-major 3 × 3 matrix.
- **Names**: views :data:`VIEWS`, hands :data:`HANDS`, digits :data:`DIGITS`. Arrays with a
  view axis hold the views in the order of :data:`VIEWS`.
- The **tip** is the end of the finger: the point of the distal phalanx farthest along its
  axis, the built-in meshes' tip vertex.

Imports nothing (the dataset readers use it without JAX).
"""

from __future__ import annotations

__all__ = ["DIGITS", "HANDS", "MIN_FINGER_AREA_PX", "VIEWS"]

#: The two mirror views, in the order of every view axis.
VIEWS: tuple[str, str] = ("rear", "top")
HANDS: tuple[str, str] = ("left", "right")
DIGITS: tuple[str, str] = ("thumb", "index")

#: The smallest connected mask region (px) that counts as a finger, in views of about
#: 256 × 256 px: a distal phalanx covers several hundred pixels in either mirror view, while
#: sensor noise and compression leave specks of a few tens at most. The segmenters' default,
#: tip detection's and the labelling's "no finger" test all use this one value.
MIN_FINGER_AREA_PX = 150
