"""The calibrated rig: one virtual camera per mirror view, read from and written to ``rig.json``.

Schema ``autolabel.rig/1`` (DESIGN.md)::

    {"schema": "autolabel.rig/1",
     "views": {"rear": {"image_size": [w, h], "K": 3×3, "dist": [k1, k2, p1, p2(, k3)],
                        "R": 3×3, "t": [3], "roi": [[x, y] × 4] (optional)},
               "top": {...}}}
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera

SCHEMA = "autolabel.rig/1"
VIEWS = ("rear", "top")


class RigError(ValueError):
    """A ``rig.json`` that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Rig:
    """Cameras by view name, plus each view's optional region of interest in the raw frame.

    ``rois[name]`` is a ``(4, 2)`` float array of raw-frame corners that map to the view's
    corners ``(0, 0), (w, 0), (w, h), (0, h)``, or ``None``.
    """

    cameras: Mapping[str, Camera]
    rois: Mapping[str, np.ndarray | None] = field(default_factory=dict)

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(v for v in VIEWS if v in self.cameras) + tuple(
            v for v in self.cameras if v not in VIEWS
        )

    def __getitem__(self, view: str) -> Camera:
        return self.cameras[view]

    def stacked(self, views: tuple[str, ...] = VIEWS) -> Camera:
        """The named cameras stacked along a leading axis, for ``vmap`` over views."""
        sizes = {self.cameras[v].image_size for v in views}
        if len(sizes) != 1:
            raise RigError(f"views {views} have different image sizes {sorted(sizes)}; cannot stack")
        return jax.tree.map(lambda *xs: jnp.stack(xs), *(self.cameras[v] for v in views))

    def to_json(self) -> dict:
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
        return {"schema": SCHEMA, "views": out}


def _matrix(value, shape, where: str) -> np.ndarray:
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
    if schema is not None and schema != SCHEMA:
        raise RigError(f"{source}: schema is {schema!r}, expected {SCHEMA!r}")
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
            raise RigError(f"{where}.R: not a rotation (R Rᵀ differs from I by {np.abs(R @ R.T - np.eye(3)).max():.2e})")
        det = np.linalg.det(R)
        if det < 0:
            raise RigError(f"{where}.R: det R = {det:+.3f}; a mirrored view must be un-mirrored to a proper rotation (det +1)")
        t = _matrix(v["t"], (3,), f"{where}.t")
        roi = v.get("roi")
        if roi is not None:
            roi = _matrix(roi, (4, 2), f"{where}.roi")
        cameras[name] = Camera(
            jnp.asarray(K, jnp.float32), jnp.asarray(dist, jnp.float32), jnp.asarray(R, jnp.float32),
            jnp.asarray(t, jnp.float32), (int(size[0]), int(size[1])),
        )
        rois[name] = roi
    return Rig(cameras, rois)


def load_rig(path: str | os.PathLike, required: tuple[str, ...] = VIEWS) -> Rig:
    """Read and validate ``rig.json``; :class:`RigError` names the file and the field at fault."""
    path = Path(path)
    if not path.is_file():
        raise RigError(f"{path}: rig file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RigError(f"{path}: not valid JSON ({e})") from None
    return rig_from_json(data, str(path), required)


def save_rig(rig: Rig, path: str | os.PathLike) -> None:
    """Write ``rig.json`` atomically (a reader never sees a half-written file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(rig.to_json(), indent=1))
    os.replace(tmp, path)
