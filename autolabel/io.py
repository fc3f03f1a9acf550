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
import sys
import uuid
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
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


def host_name() -> str:
    """Return this machine's name as it appears in temporary file names: ``[A-Za-z0-9_-]``, at most 32 characters."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname())[:32] or "host"


def temporary_path(final: str | os.PathLike) -> Path:
    """Name a hidden file beside ``final`` for writing it atomically: ``.<name>.tmp-<host>-<pid>-<random>``.

    Unique across processes and hosts sharing a file system, so concurrent writers never
    collide; the dot keeps it out of :func:`list_images` and of pyarrow's dataset discovery.
    :func:`parse_temporary` reads the name back.
    """
    final = Path(final)
    return final.with_name(f".{final.name}.tmp-{host_name()}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


_TEMPORARY = re.compile(r"^\.(?P<final>.+)\.tmp-(?P<host>[A-Za-z0-9_-]*?)-(?P<pid>\d+)-(?P<random>[0-9a-f]+)$")


@dataclass(frozen=True)
class TemporaryName:
    """What a :func:`temporary_path` name says: the file it becomes, and the writer's host and process."""

    final: str
    host: str
    pid: int


def parse_temporary(name: str) -> TemporaryName | None:
    """Read a :func:`temporary_path` file name; ``None`` for any other name."""
    m = _TEMPORARY.match(name)
    return TemporaryName(m["final"], m["host"], int(m["pid"])) if m else None


def process_alive(pid: int) -> bool:
    """Whether a process of this id runs on this machine (one of another user counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def is_stale_temporary(name: str) -> bool:
    """Whether ``name`` is a temporary file whose writer is known to be dead.

    Only a writer of this host can be checked (its process id is gone); a temporary file of
    another host, or of a live process, is never stale: removing it could break a live write.
    """
    tmp = parse_temporary(name)
    return tmp is not None and tmp.host == host_name() and tmp.pid != os.getpid() and not process_alive(tmp.pid)


class FileLock:
    """An exclusive advisory lock on a file, held until :meth:`release` or until the process ends.

    ``flock`` on POSIX (NFSv4 and local file systems carry it between hosts; a killed
    process, even by ``kill -9``, releases it), ``msvcrt.locking`` on Windows. The lock file
    holds the holder's ``host pid`` for error messages; it is never removed (removing a lock
    file races with the next taker).
    """

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd

    @classmethod
    def acquire(cls, path: str | os.PathLike, blocking: bool = True) -> FileLock | None:
        """Take the lock of ``path`` (created if missing); ``None`` when not ``blocking`` and it is held."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            _lock_fd(fd, blocking)
        except OSError:
            os.close(fd)
            if blocking:
                raise
            return None
        os.ftruncate(fd, 0)
        os.write(fd, f"{host_name()} {os.getpid()}\n".encode())
        return cls(path, fd)

    def still_at_path(self) -> bool:
        """Whether the locked file is still the one at :attr:`path` (not removed or replaced since)."""
        try:
            return os.path.samestat(os.fstat(self._fd), os.stat(self.path))
        except OSError:
            return False

    def release(self) -> None:
        """Give the lock up (closing the file releases it)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> FileLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_holder(path: str | os.PathLike) -> str:
    """Return the ``host pid`` a lock file names (its last holder), or ``"unknown"``."""
    try:
        return Path(path).read_text().strip() or "unknown"
    except OSError:
        return "unknown"


if sys.platform == "win32":
    import msvcrt

    def _lock_fd(fd: int, blocking: bool) -> None:
        msvcrt.locking(fd, msvcrt.LK_LOCK if blocking else msvcrt.LK_NBLCK, 1)
else:
    import fcntl

    def _lock_fd(fd: int, blocking: bool) -> None:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))


def publish_exclusive(tmp: str | os.PathLike, final: str | os.PathLike) -> None:
    """Move a finished temporary file to ``final`` atomically, failing if ``final`` exists.

    A hard link then unlinking the temporary name: unlike :func:`os.replace`, a file another
    writer put there first is never overwritten (``FileExistsError``). File systems without
    hard links fall back to a check then a rename.
    """
    tmp, final = Path(tmp), Path(final)
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise
    except OSError:
        if final.exists():
            raise FileExistsError(str(final)) from None
        os.replace(tmp, final)
        return
    tmp.unlink()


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
