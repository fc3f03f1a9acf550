"""Reading and writing the session folder's images and masks (DESIGN.md, "Session folder").

Shared by :mod:`autolabel.preprocess`, :mod:`autolabel.segment` and the later stages, so that
every stage reads a frame, a view or a mask the same way:

- colour images come back as RGB ``uint8`` arrays of shape ``(H, W, 3)``, whatever the file
  holds (grey, 16-bit and alpha are converted; OpenCV's BGR order never leaks out);
- masks come back as ``bool`` arrays of shape ``(H, W)``; a pixel is finger where *any*
  colour channel of the file is nonzero (alpha is ignored);
- files are matched by stem and ordered by sorting the stems (which gives time order);
- writes are atomic (a temporary file in the same folder, then :func:`os.replace`), so an
  interrupted run never leaves a truncated PNG that a resumed run would take for finished.

Sizes are ``(width, height)`` in pixels, as in ``rig.json``; array shapes are ``(H, W)``.
"""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import uuid
import zlib
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from .errors import AutolabelError, ImageReadError

#: Still-image suffixes accepted as frames, views and masks (lower case).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Video suffixes accepted as a session's ``frames/`` (decoded by imageio's ffmpeg plugin).
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
#: zlib level for PNGs we write: 1, the fastest (OpenCV's default too, stated so that it
#: does not change under us). View images are intermediate files; speed matters more than bytes.
PNG_COMPRESSION = 1


def list_images(folder: str | os.PathLike) -> dict[str, Path]:
    """List the image files of a folder by stem, in stem order.

    Parameters
    ----------
    folder : directory to list (not recursive). Hidden files and non-image suffixes are
        ignored, which also skips the ``.tmp`` files of an interrupted atomic write.

    Returns
    -------
    ``{stem: path}`` with the stems sorted; empty if the folder does not exist.

    Raises
    ------
    ImageReadError
        If two files share a stem (``000001.png`` and ``000001.jpg``): which one is meant
        cannot be decided.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    found: dict[str, Path] = {}
    for path in folder.iterdir():
        if path.name.startswith(".") or path.suffix.lower() not in IMAGE_SUFFIXES or not path.is_file():
            continue
        if path.stem in found:
            raise ImageReadError(f"{folder}: two files have the stem {path.stem!r} "
                                 f"({found[path.stem].name}, {path.name}); keep one")
        found[path.stem] = path
    return {stem: found[stem] for stem in sorted(found)}


def _decode(path: Path, flags: int) -> np.ndarray:
    # np.fromfile + imdecode rather than cv2.imread: imread returns None without a reason
    # and cannot open non-ASCII paths on Windows.
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise ImageReadError(f"{path}: cannot read ({e.strerror or e})") from None
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise ImageReadError(f"{path}: not a readable image ({data.size} bytes)")
    return image


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read a colour image as RGB.

    Parameters
    ----------
    path : PNG, JPEG or any format OpenCV decodes.

    Returns
    -------
    ``uint8`` array ``(H, W, 3)``, RGB order. Grey images are replicated to three channels,
    16-bit images scaled to 8 bits, an alpha channel is dropped.

    Raises
    ------
    ImageReadError
        Naming the file when it cannot be read or decoded.
    """
    bgr = _decode(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask image: nonzero in any colour channel means finger.

    Returns
    -------
    ``bool`` array ``(H, W)``.

    Raises
    ------
    ImageReadError
        Naming the file when it cannot be read or decoded.
    """
    image = _decode(Path(path), cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        # Colour masks: any of B, G, R; a 4th (alpha) channel is not a label.
        return np.any(image[..., :3] != 0, axis=-1)
    return image != 0


def image_size(image: np.ndarray) -> tuple[int, int]:
    """``(width, height)`` of an ``(H, W, ...)`` array, the order ``rig.json`` uses."""
    return int(image.shape[1]), int(image.shape[0])


def read_json(path: str | os.PathLike, error: type[AutolabelError] = AutolabelError):
    """Parse a JSON file; ``error`` (naming the file) when it is missing, not UTF-8 text or not JSON.

    Returns
    -------
    The parsed value (any JSON type: callers check that it is what they expect).
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise error(f"{path}: not a UTF-8 text file") from None
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from None


def temporary_path(final: str | os.PathLike) -> Path:
    """Name a hidden file beside ``final`` for writing it atomically: ``.<name>.tmp-<host>-<pid>-<random>``.

    Unique across processes and hosts sharing a file system, so concurrent writers never
    collide; the dot keeps it out of :func:`list_images` and of pyarrow's dataset discovery.
    """
    final = Path(final)
    host = re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname())[:32] or "host"
    return final.with_name(f".{final.name}.tmp-{host}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory's entries to disk (a rename survives a power cut); a no-op where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = False) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one.

    Parameters
    ----------
    path : destination; its folder is created if missing.
    data : the bytes.
    durable : also flush the file and the rename to disk, so that it survives a power cut
        (a killed process needs only the rename).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if durable:
        fsync_dir(path.parent)


def write_png(path: str | os.PathLike, image: np.ndarray, dpi: float | None = None) -> None:
    """Write an RGB ``(H, W, 3)`` ``uint8`` image or an ``(H, W)`` mask as PNG, atomically.

    Parameters
    ----------
    path : destination; its folder is created if missing.
    image : RGB ``uint8`` (written as colour), or a 2-D array (``bool`` masks are written
        as 0/255 so that they are visible in any viewer).
    dpi : the print resolution to record (PNG's ``pHYs`` chunk), so that "print at actual
        size" gives the intended size (a calibration board's squares).

    A reader (or a resumed run) sees either the old file or the complete new one
    (:func:`atomic_write_bytes`).
    """
    image = np.asarray(image)
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode an array of shape {image.shape}, {image.dtype}")
    png = data.tobytes()
    if dpi is not None:
        # pHYs goes right after IHDR (8-byte signature + 25-byte IHDR chunk): pixels per metre.
        ppm = int(round(dpi / 0.0254))
        body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
        png = png[:33] + struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body)) + png[33:]
    atomic_write_bytes(path, png)


def read_rgb_stack(paths: Iterable[str | os.PathLike]) -> np.ndarray:
    """Read several same-sized colour images into one ``(N, H, W, 3)`` ``uint8`` array.

    Raises
    ------
    ImageReadError
        Naming the first file that cannot be read or whose size differs from the first
        file's.
    """
    images, first = [], None
    for path in paths:
        image = read_rgb(path)
        if first is None:
            first = (path, image_size(image))
        elif image_size(image) != first[1]:
            raise ImageReadError(f"{path}: size {image_size(image)} differs from {first[0]}'s {first[1]}")
        images.append(image)
    if not images:
        return np.zeros((0, 0, 0, 3), np.uint8)
    return np.stack(images)
