"""Physically based views of a raw scene, path traced by Mitsuba 3 (the optional extra ``photoreal``).

The same scene as the painter's (:mod:`._backdrop`, :func:`~autolabel.synth.hand_parts`):
the finger (distal phalanx mesh and proximal capsules) and the rest of the hand with a
rough, slightly glossy skin material and smooth normals; the phone as a dark box whose
screen is an emitter showing :func:`~autolabel.synth.screen_content`; a wooden desk (or,
for ``flat`` scenes, a matte grey plane); a uniform environment (the room) and an area
light above the phone, which casts soft shadows. Light is set so that a white matte
surface facing up reflects radiance ≈ 1, the share ``RawScene.ambient`` of it from the
environment; the screen emits its content's colours at radiance ≤ 1, so a pixel of value
1 is white.

Cameras: Mitsuba's perspective camera looks along its local +z with +x to the image's
*left* and +y up, where OpenCV's has +x right and +y down; so its ``to_world`` is
``[Rᵀ diag(−1, −1, 1) | C]`` for an OpenCV camera ``(R, t)`` with centre ``C = −Rᵀ t``.
Mitsuba's film coordinates put pixel centres at half-integers and its principal-point
offset is in film fractions, opposite in sign to OpenCV's ``(cx, cy)`` offset from the
image's centre ``((w − 1) / 2, (h − 1) / 2)``. Only pinhole cameras (no distortion, square
pixels) can be rendered.

Mitsuba is imported on first use; without it every entry point raises
:class:`~autolabel.errors.AutolabelError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from ..errors import AutolabelError
from ..rasterizer import Camera
from ._backdrop import _DESK_MM, _desk_texture, screen_content
from ._draw import LIGHT
from ._rig import PHONE
from ._scene import RawScene

__all__ = ["PhotorealSettings", "mitsuba_sensor", "render_coverage", "render_view"]

#: Where the area light sits: this far (mm) from the screen's centre along :data:`LIGHT`, this wide (mm).
_LIGHT_DISTANCE_MM = 500.0
_LIGHT_SIZE_MM = 250.0


@dataclass(frozen=True)
class PhotorealSettings:
    """How Mitsuba renders the views.

    Attributes
    ----------
    spp : samples per pixel, all exposure samples together (motion blur splits them).
    max_depth : longest light path (2: direct light only).
    variant : Mitsuba variant; ``scalar_rgb`` runs on any CPU (``llvm_ad_rgb`` needs a
        working LLVM, ``cuda_ad_rgb`` a GPU).
    skin_roughness : the skin's microfacet roughness (principled BSDF).
    """

    spp: int = 64
    max_depth: int = 4
    variant: str = "scalar_rgb"
    skin_roughness: float = 0.5


def _mitsuba(variant: str) -> ModuleType:
    """Import Mitsuba and select ``variant`` (process-wide, as Mitsuba does)."""
    try:
        import mitsuba as mi
    except ImportError:
        raise AutolabelError("photoreal rendering needs Mitsuba 3: install the photoreal extra: "
                             "pip install -e '.[photoreal]'") from None
    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


def _linear(srgb) -> np.ndarray:
    """Decode sRGB values 0–255 to linear RGB (the sRGB transfer function)."""
    c = np.asarray(srgb, float) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _srgb(linear: np.ndarray) -> np.ndarray:
    """Encode linear RGB, clipped to [0, 1], as sRGB values 0–255 (float32)."""
    c = np.clip(linear, 0.0, 1.0)
    return (255.0 * np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)).astype(np.float32)


def mitsuba_sensor(camera: Camera, spp: int, seed: int = 0, settings: PhotorealSettings = PhotorealSettings()) -> dict:
    """Build the Mitsuba perspective sensor that sees what an OpenCV pinhole ``camera`` sees.

    Parameters
    ----------
    camera : the view (distortion zero, ``fx = fy``, no skew).
    spp : samples per pixel.
    seed : the sampler's seed.
    settings : its ``variant`` is selected.

    Returns
    -------
    dict
        For ``mitsuba.load_dict``: a ``perspective`` sensor with an ``hdrfilm`` of the
        camera's size and a box reconstruction filter (a pixel is the mean over its area).

    Raises
    ------
    AutolabelError
        When the camera is not a plain pinhole.
    """
    mi = _mitsuba(settings.variant)
    K, R, t = (np.asarray(a, float) for a in (camera.K, camera.R, camera.t))
    w, h = camera.image_size
    if np.any(np.asarray(camera.dist) != 0) or not np.isclose(K[0, 0], K[1, 1]) or K[0, 1] != 0:
        raise AutolabelError("photoreal views need pinhole cameras: no distortion, fx = fy, no skew")
    to_world = np.eye(4)
    to_world[:3, :3] = R.T @ np.diag([-1.0, -1.0, 1.0])
    to_world[:3, 3] = -R.T @ t
    return {
        "type": "perspective", "fov_axis": "x", "fov": float(np.degrees(2 * np.arctan(w / 2 / K[0, 0]))),
        "principal_point_offset_x": -(K[0, 2] - (w - 1) / 2) / w,
        "principal_point_offset_y": -(K[1, 2] - (h - 1) / 2) / h,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "near_clip": 1.0, "far_clip": 1e5,
        "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb", "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Return unit normals ``(V, 3)``: the area-weighted sum of each vertex's face normals.

    A vertex whose faces all have zero area (where a part is clipped flat onto ``z = 0``)
    gets ``+z``, the plane's normal. Mitsuba's own ``recompute_vertex_normals`` warns on
    every such vertex, hundreds of lines a session.
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces)
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length: twice the area
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, f[:, k], cross)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(length > 1e-12, normals / np.maximum(length, 1e-12), [0.0, 0.0, 1.0])


def _mesh(mi, name: str, vertices: np.ndarray, faces: np.ndarray, bsdf: dict, emitter: dict | None = None):
    """Build a Mitsuba triangle mesh with smooth normals from phone-frame arrays."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(name, len(vertices), len(faces), props=props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = type(params["vertex_positions"])(np.asarray(vertices, np.float32).ravel())
    params["faces"] = type(params["faces"])(np.asarray(faces, np.uint32).ravel())
    params["vertex_normals"] = type(params["vertex_normals"])(
        vertex_normals(vertices, faces).astype(np.float32).ravel())
    params.update()
    return mesh


def _rectangle(mi, centre, size, texture: np.ndarray | None, bsdf: dict, emit: bool = False) -> dict:
    """Describe a rectangle of ``size`` (mm) in a plane ``z = const`` facing +z; texture row 0 at its +y edge."""
    to_world = np.diag([size[0] / 2, size[1] / 2, 1.0, 1.0])
    to_world[:3, 3] = centre
    shape = {"type": "rectangle", "to_world": mi.ScalarTransform4f(to_world.tolist()), "bsdf": bsdf}
    if texture is not None:
        # Mitsuba's rectangle has texture row 0 at its −y edge.
        bitmap = mi.Bitmap(np.ascontiguousarray(np.flipud(texture)))
        image = {"type": "bitmap", "bitmap": bitmap, "filter_type": "bilinear"}
        if emit:
            shape["emitter"] = {"type": "area", "radiance": image}
        else:
            shape["bsdf"] = {**bsdf, "reflectance": image}
    return shape


def _backdrop_shapes(mi, scene: RawScene, frame: int, seed: int) -> dict:
    """Describe the phone, its screen and the desk (or the flat grey plane) as Mitsuba shapes."""
    if scene.background == "flat":
        # Lit by the lamp and a room of the same grey (:func:`_lights`), the plane shows that grey.
        grey = float(_linear(scene.flat_grey))
        albedo = grey / (1.0 - scene.ambient + grey)
        return {"plane": _rectangle(mi, (0.0, -PHONE.body_mm[1] / 2, 0.0), (2000.0, 2000.0), None,
                                    {"type": "diffuse", "reflectance": {"type": "rgb", "value": albedo}})}
    pw, ph = PHONE.body_mm
    desk, _ = _desk_texture(seed)
    body = np.diag([pw / 2, ph / 2, PHONE.thickness_mm / 2, 1.0])
    body[:3, 3] = (0.0, -ph / 2, -PHONE.thickness_mm / 2)
    corners = PHONE.screen_corners_mm
    screen_mm = (corners[1, 0] - corners[0, 0], corners[0, 1] - corners[3, 1])
    screen_centre = tuple(corners.mean(0) + [0.0, 0.0, 0.05])
    glass = {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": 0.0}, "alpha": 0.05}
    shapes = {
        "desk": _rectangle(mi, (0.0, -ph / 2, -PHONE.thickness_mm), (_DESK_MM, _DESK_MM), desk[..., :3],
                           {"type": "diffuse"}),
        "body": {"type": "cube", "to_world": mi.ScalarTransform4f(body.tolist()),
                 "bsdf": {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": 0.01}, "alpha": 0.3}},
    }
    if scene.background == "screen":
        content = screen_content(frame, seed)
        shapes["screen"] = _rectangle(mi, screen_centre, screen_mm, content, glass, emit=True)
    else:
        shapes["screen"] = _rectangle(mi, screen_centre, screen_mm, None, glass)
    return shapes


def _lights(mi, scene: RawScene) -> dict:
    """Describe the room (a uniform environment) and the area light above the phone.

    The room's radiance is ``scene.ambient``, or for ``flat`` scenes the flat grey (so that
    all around is that grey); the lamp gives the rest of a white plane's ≈ 1.
    """
    direct = 1.0 - scene.ambient
    room = float(_linear(scene.flat_grey)) if scene.background == "flat" else scene.ambient
    centre = PHONE.screen_centre_mm + _LIGHT_DISTANCE_MM * LIGHT
    # A white matte plane facing up gets E = L A cos θ / d² from the light: reflected L A cos θ / (π d²) = direct.
    radiance = direct * np.pi * _LIGHT_DISTANCE_MM ** 2 / (_LIGHT_SIZE_MM ** 2 * LIGHT[2])
    to_world = mi.ScalarTransform4f().look_at(origin=centre.tolist(), target=PHONE.screen_centre_mm.tolist(),
                                              up=[0.0, 1.0, 0.0]) @ mi.ScalarTransform4f().scale(
        [_LIGHT_SIZE_MM / 2, _LIGHT_SIZE_MM / 2, 1.0])
    return {
        "room": {"type": "constant", "radiance": {"type": "rgb", "value": room}},
        "lamp": {"type": "rectangle", "to_world": to_world,
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": float(radiance)}}},
    }


def _skin(scene: RawScene, settings: PhotorealSettings) -> dict:
    return {"type": "principled", "base_color": {"type": "rgb", "value": _linear(scene.skin_rgb).tolist()},
            "roughness": settings.skin_roughness, "specular": 0.2 + 0.6 * scene.specular}


def render_view(
    camera: Camera, meshes_over_time, scene: RawScene, frame: int, seed: int,
    settings: PhotorealSettings = PhotorealSettings(),
) -> np.ndarray:
    """Path trace one view of a raw scene at ``frame``.

    Parameters
    ----------
    camera : the view (a pinhole: :func:`mitsuba_sensor`).
    meshes_over_time : for each exposure sample, the hand's meshes ``[(vertices (n, 3) mm
        phone frame, faces (m, 3)), ...]`` (one sample, or none for a frame without a
        hand: ``[[]]``); ``settings.spp`` is split between the samples.
    scene : the backdrop, skin and light (``shadow`` is physical here and not read).
    frame, seed : pick the screen's content, the desk and the sampler's seed.
    settings : how Mitsuba renders.

    Returns
    -------
    ``(h, w, 3)`` float32
        sRGB 0–255, as the painter's views.

    Raises
    ------
    AutolabelError
        Without Mitsuba, or for a camera that is not a pinhole.
    """
    mi = _mitsuba(settings.variant)
    spp = max(1, settings.spp // len(meshes_over_time))
    skin = _skin(scene, settings)
    total = None
    for k, meshes in enumerate(meshes_over_time):
        sampler_seed = int((seed * 100_003 + frame) * 16 + k) % (2 ** 31)
        d = {"type": "scene", "integrator": {"type": "path", "max_depth": settings.max_depth},
             "sensor": mitsuba_sensor(camera, spp, sampler_seed, settings),
             **_backdrop_shapes(mi, scene, frame, seed), **_lights(mi, scene)}
        for j, (vertices, faces) in enumerate(meshes):
            d[f"hand{j}"] = _mesh(mi, f"hand{j}", vertices, faces, skin)
        image = np.array(mi.render(mi.load_dict(d)), np.float64)
        total = image if total is None else total + image
    assert total is not None
    return _srgb(total / len(meshes_over_time))


def render_coverage(camera: Camera, meshes, occluders=(), spp: int = 16,
                    settings: PhotorealSettings = PhotorealSettings()) -> np.ndarray:
    """Path trace how much of each pixel ``meshes`` cover, in front of ``occluders``: Mitsuba's mask.

    Parameters
    ----------
    camera : the view (a pinhole).
    meshes : ``[(vertices (n, 3) mm phone frame, faces (m, 3)), ...]`` to cover with.
    occluders : meshes that hide them where nearer.
    spp : samples per pixel.
    settings : its ``variant`` is used.

    Returns
    -------
    ``(h, w)`` float32 in [0, 1]
        The share of each pixel's area that sees ``meshes``.
    """
    mi = _mitsuba(settings.variant)
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
    white = {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}
    d = {"type": "scene", "integrator": {"type": "path", "max_depth": 1},
         "sensor": mitsuba_sensor(camera, spp, 0, settings)}
    for j, (vertices, faces) in enumerate(meshes):
        d[f"cover{j}"] = _mesh(mi, f"cover{j}", vertices, faces, black, white)
    for j, (vertices, faces) in enumerate(occluders):
        d[f"occluder{j}"] = _mesh(mi, f"occluder{j}", vertices, faces, black)
    return np.array(mi.render(mi.load_dict(d)), np.float32)[..., 0]
