"""What a raw synthetic session shows: the backdrop, the skin, distractors, timing and the sensor."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import SettingsError

__all__ = ["BACKGROUNDS", "SCENES", "SKIN_TONES", "RawScene"]

#: Skin albedos, light to dark (sRGB, 0–255): roughly the Monk scale's 2, 4, 6, 7, 9 and 10.
SKIN_TONES: dict[str, tuple[float, float, float]] = {
    "light": (238.0, 205.0, 184.0),
    "fair": (224.0, 172.0, 140.0),
    "medium": (198.0, 138.0, 100.0),
    "tan": (164.0, 108.0, 74.0),
    "brown": (112.0, 72.0, 50.0),
    "dark": (72.0, 46.0, 34.0),
}

#: ``flat``: one grey everywhere (the easy case); ``desk``: a wooden desk, the room above it
#: and the phone with its screen off; ``screen``: the same with the screen showing app
#: content that changes from frame to frame.
BACKGROUNDS = ("flat", "desk", "screen")


@dataclass(frozen=True)
class RawScene:
    """The scene and sensor of a raw synthetic session (:func:`~autolabel.synth.make_raw_session`).

    Frame counts are frames of the session; the finger's own motion (tap, hover, drag) runs
    through the frames that show it. Presets: :data:`SCENES`; change a field with
    ``dataclasses.replace(SCENES["cluttered"], skin_rgb=SKIN_TONES["dark"])``.

    Attributes
    ----------
    background : one of :data:`BACKGROUNDS`.
    flat_grey : grey level (0–255) of the ``flat`` background.
    skin_rgb : the hand's skin albedo (sRGB, 0–255); :data:`SKIN_TONES` has a range.
    ambient : share of the light that is ambient, so that faces turned from the key light
        keep this fraction of their albedo (Lambertian shading for the rest).
    specular : strength of a soft highlight (0: matte skin).
    shadow : how much the hand's soft shadow darkens what lies under it (0: no shadow).
    hand_blob : draw the rest of the hand (palm and fist) behind the labelled finger.
    other_fingers : how many other fingers (0–3) to draw as capsules beside it: for an
        index finger the hand's middle, ring and little fingers, for a thumb the fingers
        that grip the phone's edge.
    other_curl_deg : how far the index hand's other fingers curl at each joint (90 is a
        fist; less leaves them hovering beside the index).
    leading_empty, middle_empty, trailing_empty : frames with no hand at all at the start,
        in the middle and at the end.
    list_no_finger : list those frames in ``session.json`` (``no_finger_frames``); users
        often do not.
    dwell_frames : the finger stays still this long (a long press at the lowest point of
        the first half's motion).
    leave_frames : the finger withdraws toward the user, leaves the top view across its
        lower edge and comes back, over this many frames of the second half.
    noise_sigma : σ of the sensor's Gaussian noise, in grey levels of the raw frame.
    jpeg_quality : JPEG quality (1–100) of ``frames/<stem>.jpg``; ``None`` writes lossless
        ``frames/<stem>.png``.
    motion_blur : exposure as a fraction of the frame interval: each view averages the
        hand over that span of its motion, centred on the frame's time (0: none).
    """

    background: str = "flat"
    flat_grey: int = 40
    skin_rgb: tuple[float, ...] = SKIN_TONES["fair"]
    ambient: float = 0.35
    specular: float = 0.0
    shadow: float = 0.0
    hand_blob: bool = False
    other_fingers: int = 0
    other_curl_deg: float = 60.0
    leading_empty: int = 0
    middle_empty: int = 0
    trailing_empty: int = 0
    list_no_finger: bool = True
    dwell_frames: int = 0
    leave_frames: int = 0
    noise_sigma: float = 0.0
    jpeg_quality: int | None = 95
    motion_blur: float = 0.0

    def __post_init__(self):
        if self.background not in BACKGROUNDS:
            raise SettingsError(f"RawScene.background must be one of {BACKGROUNDS}, got {self.background!r}")
        if not 0 <= self.flat_grey <= 255:
            raise SettingsError(f"RawScene.flat_grey must be a grey level 0–255, got {self.flat_grey}")
        if len(self.skin_rgb) != 3 or not all(0 <= c <= 255 for c in self.skin_rgb):
            raise SettingsError(f"RawScene.skin_rgb must be three levels 0–255, got {self.skin_rgb}")
        for name in ("ambient", "specular", "shadow", "motion_blur"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SettingsError(f"RawScene.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.other_fingers <= 3:
            raise SettingsError(f"RawScene.other_fingers must be 0–3, got {self.other_fingers}")
        for name in ("leading_empty", "middle_empty", "trailing_empty", "dwell_frames", "leave_frames"):
            if getattr(self, name) < 0:
                raise SettingsError(f"RawScene.{name} must be a count of frames ≥ 0, got {getattr(self, name)}")
        if self.noise_sigma < 0:
            raise SettingsError(f"RawScene.noise_sigma must be ≥ 0, got {self.noise_sigma}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise SettingsError(f"RawScene.jpeg_quality must be 1–100 or None, got {self.jpeg_quality}")

    @property
    def empty_frames(self) -> int:
        """Frames with no hand, all told."""
        return self.leading_empty + self.middle_empty + self.trailing_empty


#: Named scenes. ``flat``: the easy case (one skin tone over flat dark grey, the whole
#: hand away for the first two frames, fine JPEG). ``desk``: a phone with its screen off on
#: a wooden desk, the rest of the hand in view, a soft shadow. ``cluttered``: what users
#: have: the screen's app content changing under the finger, the rest of the hand and two
#: other fingers, no-finger frames at the start, in the middle and at the end that
#: ``session.json`` does not list, a long press, the finger leaving the top view, sensor
#: noise, streaming JPEG and motion blur.
SCENES: dict[str, RawScene] = {
    "flat": RawScene(leading_empty=2, noise_sigma=1.0, jpeg_quality=95),
    "desk": RawScene(
        background="desk", skin_rgb=SKIN_TONES["medium"], specular=0.1, shadow=0.35, hand_blob=True,
        leading_empty=3, noise_sigma=2.0, jpeg_quality=90,
    ),
    "cluttered": RawScene(
        background="screen", skin_rgb=SKIN_TONES["tan"], specular=0.15, shadow=0.45, hand_blob=True,
        other_fingers=2, other_curl_deg=50.0, leading_empty=3, middle_empty=4, trailing_empty=3,
        list_no_finger=False, dwell_frames=10, leave_frames=14, noise_sigma=3.0, jpeg_quality=80, motion_blur=0.5,
    ),
}
