"""The calibrated rig: a virtual camera per mirror view and the phone they look at.

``rig.json``, schema ``autolabel.rig/2`` (DESIGN.md; ``autolabel.rig/1`` files, which have
no ``screen`` or ``phone``, stay valid and get the paper's phone)::

    {"schema": "autolabel.rig/2",
     "views": {"rear": {"image_size": [w, h], "K": 3×3, "dist": [k1, k2, p1, p2(, k3)],
                        "R": 3×3, "t": [3], "roi": [[x, y] × 4] (optional)},
               "top": {...}},
     "screen": {"size_px": [w, h], "size_mm": [w, h], "origin_mm": [x, y, z]},   (optional)
     "phone": {"body_mm": [w, h], "thickness_mm": t, "front_camera_mm": [x, y, z],
               "top_mirror_z_mm": z}}                                             (optional)

``screen.origin_mm`` is the phone-frame position of the centre of screen pixel ``(0, 0)``
(the top-left pixel, the screen upright); screen ``+x`` is phone ``+x``, screen ``+y`` is
phone ``−y``, and the screen lies in the plane ``z = 0``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .conventions import VIEWS
from .errors import RigError
from .io import atomic_write_bytes, read_json
from .rasterizer import Camera

__all__ = ["SCHEMA", "PhoneGeometry", "Rig", "RigError", "check_rig", "load_rig", "rig_from_json", "save_rig"]

SCHEMA = "autolabel.rig/2"
_READABLE = ("autolabel.rig/1", SCHEMA)


@dataclass(frozen=True)
class PhoneGeometry:
    """The phone in its own frame: its screen, body and front camera, and the top mirror.

    Defaults describe the paper's apparatus (section 4.3): a Pixel 3 with its 5.5" 2:1
    screen 9.5 mm below the top edge, and the top mirror 78 mm above the screen. The
    pipeline uses the screen (the typical fingertip depth, a fallback start); figures use
    the rest.

    Attributes
    ----------
    screen_size_px : ``(w, h)`` screen resolution, upright.
    screen_size_mm : ``(w, h)`` the active area.
    screen_origin_mm : ``(x, y, z)`` phone-frame centre of screen pixel ``(0, 0)``.
    body_mm : ``(w, h)`` the phone's outline.
    thickness_mm : the body's thickness (below ``z = 0``).
    front_camera_mm : the front camera's centre.
    top_mirror_z_mm : height of the top mirror above the screen.
    """

    screen_size_px: tuple[int, int] = (1080, 2160)
    screen_size_mm: tuple[float, float] = (62.5, 125.0)
    screen_origin_mm: tuple[float, float, float] = (-31.25 + 0.5 * 62.5 / 1080, -9.5 - 0.5 * 125.0 / 2160, 0.0)
    body_mm: tuple[float, float] = (68.2, 145.6)
    thickness_mm: float = 7.9
    front_camera_mm: tuple[float, float, float] = (-20.0, -4.0, 0.0)
    top_mirror_z_mm: float = 78.0

    @property
    def mm_per_px(self) -> np.ndarray:
        """``(2,)`` screen pixel pitch in x and y (mm)."""
        return np.asarray(self.screen_size_mm, float) / np.asarray(self.screen_size_px, float)

    def screen_to_phone(self, xy_px) -> np.ndarray:
        """Phone-frame points ``(..., 3)`` mm of screen pixel coordinates ``(..., 2)``."""
        xy = np.asarray(xy_px, float)
        o = np.asarray(self.screen_origin_mm, float)
        p = self.mm_per_px
        return np.stack([o[0] + p[0] * xy[..., 0], o[1] - p[1] * xy[..., 1], np.full(xy.shape[:-1], o[2])], -1)

    def phone_to_screen(self, xyz_mm) -> np.ndarray:
        """Screen pixel coordinates ``(..., 2)`` of phone-frame points ``(..., 3)`` mm (their ``z`` is ignored).

        The inverse of :meth:`screen_to_phone` on the screen's plane: a point off the plane
        gets the pixel below (or above) it.
        """
        xyz = np.asarray(xyz_mm, float)
        o = np.asarray(self.screen_origin_mm, float)
        p = self.mm_per_px
        return np.stack([(xyz[..., 0] - o[0]) / p[0], (o[1] - xyz[..., 1]) / p[1]], -1)

    @property
    def screen_corners_mm(self) -> np.ndarray:
        """``(4, 3)`` the screen's outer corners: top-left, top-right, bottom-right, bottom-left."""
        w, h = self.screen_size_px
        return self.screen_to_phone(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]))

    @property
    def screen_centre_mm(self) -> np.ndarray:
        """``(3,)`` the middle of the screen."""
        return self.screen_corners_mm.mean(0)

    def to_json(self) -> dict:
        """Return the ``screen`` and ``phone`` objects of ``rig.json``."""
        return {
            "screen": {"size_px": list(self.screen_size_px), "size_mm": list(self.screen_size_mm),
                       "origin_mm": list(self.screen_origin_mm)},
            "phone": {"body_mm": list(self.body_mm), "thickness_mm": self.thickness_mm,
                      "front_camera_mm": list(self.front_camera_mm), "top_mirror_z_mm": self.top_mirror_z_mm},
        }

    @staticmethod
    def from_json(data: Mapping, source: str = "rig.json") -> PhoneGeometry:
        """Read the optional ``screen`` and ``phone`` objects of a parsed ``rig.json``."""
        default = PhoneGeometry()
        kwargs = {}
        for section, keys in (("screen", {"size_px": ("screen_size_px", 2), "size_mm": ("screen_size_mm", 2),
                                          "origin_mm": ("screen_origin_mm", 3)}),
                              ("phone", {"body_mm": ("body_mm", 2), "thickness_mm": ("thickness_mm", 0),
                                         "front_camera_mm": ("front_camera_mm", 3),
                                         "top_mirror_z_mm": ("top_mirror_z_mm", 0)})):
            obj = data.get(section)
            if obj is None:
                continue
            if not isinstance(obj, Mapping):
                raise RigError(f"{source}: {section}: expected an object")
            for key in obj:
                if key not in keys:
                    raise RigError(f"{source}: {section}.{key}: unknown field (known: {', '.join(keys)})")
            for key, (name, n) in keys.items():
                if key not in obj:
                    if section == "screen":
                        raise RigError(f"{source}: screen: missing field {key!r}")
                    continue
                value = _matrix(obj[key], (n,) if n else (), f"{source}: {section}.{key}")
                if key in ("size_px", "size_mm", "body_mm", "thickness_mm") and np.any(value <= 0):
                    raise RigError(f"{source}: {section}.{key}: must be positive, got {obj[key]}")
                if key == "size_px":
                    if np.any(value != np.round(value)):
                        raise RigError(f"{source}: screen.size_px: expected two positive integers, got {obj[key]}")
                    kwargs[name] = (int(value[0]), int(value[1]))
                else:
                    kwargs[name] = float(value) if n == 0 else tuple(float(x) for x in value)
        return PhoneGeometry(**{**{f: getattr(default, f) for f in default.__dataclass_fields__}, **kwargs})


@dataclass(frozen=True)
class Rig:
    """Cameras by view name, each view's optional region of interest, and the phone.

    ``rois[name]`` is a ``(4, 2)`` float array of raw-frame corners that map to the view's
    corners ``(0, 0), (w, 0), (w, h), (0, h)``, or ``None``.
    """

    cameras: Mapping[str, Camera]
    rois: Mapping[str, np.ndarray | None] = field(default_factory=dict)
    phone: PhoneGeometry = PhoneGeometry()

    @property
    def views(self) -> tuple[str, ...]:
        """The view names, :data:`~autolabel.conventions.VIEWS` first."""
        return tuple(v for v in VIEWS if v in self.cameras) + tuple(
            v for v in self.cameras if v not in VIEWS
        )

    def __getitem__(self, view: str) -> Camera:
        """Return the camera of ``view``."""
        return self.cameras[view]

    def stacked(self, views: tuple[str, ...] = VIEWS) -> Camera:
        """Stack the named cameras along a leading axis, for ``vmap`` over views.

        Views may differ in size: projection does not use ``image_size``, so the stack carries
        the first view's (each view's own size travels with its targets).
        """
        first = self.cameras[views[0]].image_size
        cams = [Camera(c.K, c.dist, c.R, c.t, first) for c in (self.cameras[v] for v in views)]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *cams)

    def to_json(self) -> dict:
        """Return the parsed ``rig.json`` of this rig (schema :data:`SCHEMA`)."""
        out = {}
        for name, cam in self.cameras.items():
            entry = {
                "image_size": list(cam.image_size),
                "K": np.asarray(cam.K, float).tolist(),
                "dist": np.asarray(cam.dist, float).tolist(),
                "R": np.asarray(cam.R, float).tolist(),
                "t": np.asarray(cam.t, float).tolist(),
            }
            roi = self.rois.get(name)
            if roi is not None:
                entry["roi"] = np.asarray(roi, float).tolist()
            out[name] = entry
        return {"schema": SCHEMA, "views": out, **self.phone.to_json()}


#: Each view's expected viewing direction in the phone frame, and the largest angle from it
#: (deg): the top mirror, parallel to the screen, gives a camera looking down at it; the rear
#: mirror above the top edge gives one looking down the length of the phone.
_VIEW_DIRECTIONS = {"top": ((0.0, 0.0, -1.0), 45.0), "rear": ((0.0, -1.0, 0.0), 60.0)}


def check_rig(rig: Rig, source: str = "rig.json") -> None:
    """Refuse a rig whose views cannot be the two mirrors' (swapped views, a flipped axis).

    The top view must look down at the screen, the rear view along the phone toward the
    user (:data:`_VIEW_DIRECTIONS`); a rig with ``rear`` and ``top`` swapped fails both.

    Raises
    ------
    RigError
        naming the file, the view and the direction it looks in.
    """
    for view, (expected, max_deg) in _VIEW_DIRECTIONS.items():
        if view not in rig.cameras:
            continue
        axis = np.asarray(rig[view].R, np.float64)[2]  # the optical axis in the phone frame
        angle = float(np.degrees(np.arccos(np.clip(axis @ np.asarray(expected), -1.0, 1.0))))
        if angle > max_deg:
            others = [v for v in _VIEW_DIRECTIONS if v != view and v in rig.cameras]
            swapped = any(np.degrees(np.arccos(np.clip(axis @ np.asarray(_VIEW_DIRECTIONS[o][0]), -1, 1)))
                          <= _VIEW_DIRECTIONS[o][1] for o in others)
            hint = f"; it looks like the {others[0]} view: are rear and top swapped?" if swapped else ""
            raise RigError(f"{source}: views.{view} looks along {np.round(axis, 2).tolist()} in the phone frame, "
                           f"{angle:.0f}° from the {view} mirror's {list(expected)} (at most {max_deg:.0f}°){hint}")


def _matrix(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigError(f"{where}: expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise RigError(f"{where}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: contains non-finite values")
    return arr


def rig_from_json(data: Mapping, source: str = "rig.json", required: tuple[str, ...] = VIEWS) -> Rig:
    """Validate a parsed ``rig.json`` and build a :class:`Rig`; errors name ``source`` and the field."""
    if not isinstance(data, Mapping):
        raise RigError(f"{source}: expected a JSON object at the top level")
    schema = data.get("schema")
    if schema is not None and schema not in _READABLE:
        raise RigError(f"{source}: schema is {schema!r}, expected one of {', '.join(map(repr, _READABLE))}")
    views = data.get("views")
    if not isinstance(views, Mapping) or not views:
        raise RigError(f"{source}: missing 'views' object")
    for name in required:
        if name not in views:
            raise RigError(f"{source}: missing view {name!r} (have {sorted(views)})")
    cameras, rois = {}, {}
    for name, v in views.items():
        where = f"{source}: views.{name}"
        if not isinstance(v, Mapping):
            raise RigError(f"{where}: expected an object")
        for key in ("image_size", "K", "R", "t"):
            if key not in v:
                raise RigError(f"{where}: missing field {key!r}")
        size = _matrix(v["image_size"], (2,), f"{where}.image_size")
        if np.any(size < 1) or np.any(size != np.round(size)):
            raise RigError(f"{where}.image_size: expected two positive integers, got {v['image_size']}")
        K = _matrix(v["K"], (3, 3), f"{where}.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise RigError(f"{where}.K: not an intrinsic matrix (need fx, fy > 0 and last row 0 0 1)")
        raw_dist = v.get("dist", [0, 0, 0, 0, 0])
        try:
            dist = np.asarray(raw_dist, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise RigError(f"{where}.dist: expected 4 or 5 numbers (k1 k2 p1 p2 [k3]), got {raw_dist!r}") from None
        if dist.size not in (4, 5) or not np.all(np.isfinite(dist)):
            raise RigError(f"{where}.dist: expected 4 or 5 finite coefficients (k1 k2 p1 p2 [k3]), got {dist.size}")
        R = _matrix(v["R"], (3, 3), f"{where}.R")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
            off = np.abs(R @ R.T - np.eye(3)).max()
            raise RigError(f"{where}.R: not a rotation (R Rᵀ differs from I by {off:.2e})")
        det = np.linalg.det(R)
        if det < 0:
            raise RigError(
                f"{where}.R: det R = {det:+.3f}; a mirrored view must be un-mirrored to a proper rotation (det +1)")
        t = _matrix(v["t"], (3,), f"{where}.t")
        roi = v.get("roi")
        if roi is not None:
            roi = _matrix(roi, (4, 2), f"{where}.roi")
        cameras[name] = Camera(
            jnp.asarray(K, jnp.float32), jnp.asarray(dist, jnp.float32), jnp.asarray(R, jnp.float32),
            jnp.asarray(t, jnp.float32), (int(size[0]), int(size[1])),
        )
        rois[name] = roi
    return Rig(cameras, rois, PhoneGeometry.from_json(data, source))


def load_rig(path: str | os.PathLike, required: tuple[str, ...] = VIEWS) -> Rig:
    """Read and validate ``rig.json``; :class:`RigError` names the file and the field at fault."""
    path = Path(path)
    if not path.is_file():
        raise RigError(f"{path}: rig file not found")
    return rig_from_json(read_json(path, RigError), str(path), required)


def save_rig(rig: Rig, path: str | os.PathLike) -> None:
    """Write ``rig.json`` atomically (a reader never sees a half-written file)."""
    atomic_write_bytes(path, json.dumps(rig.to_json(), indent=1).encode())
