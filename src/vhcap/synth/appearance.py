"""The appearance matrix of the synthetic studio: what the person wears, how the room is lit, the floor, the camera.

Segmentation that works on one look can fail on the next (dark trousers on a dark floor, a shirt the colour of skin, a
dim room, a webcam's flicker and auto white balance), so every take names its :class:`Appearance`. The default is the
studio as it always was, pixel for pixel; :data:`MATRIX` is the named standard set of variants that tests and
benchmarks sweep, and :func:`matrix_settings` makes the take settings of one of them.

Every record is a frozen dataclass of plain values (str, float, bool, tuples), so ``dataclasses.asdict`` gives the JSON
that ``truth.npz`` stores with the take's settings. Albedos are linear BGR in 0..1, like the renderer's.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # studio imports this module, so the reverse import waits for matrix_settings
    from vhcap.synth.studio import TakeSettings

from vhcap.synth.body import SHIRT_BGR, SKIN_BGR, TROUSERS_BGR
from vhcap.synth.render import Light

#: Cloth colours, linear BGR albedo. ``blue`` and ``green`` are the studio's shirt and trousers; ``beige`` sits close to
#: the studio skin on purpose (a costume a skin detector has to tell apart by shading and outline, not hue).
CLOTH_BGR: dict[str, tuple[float, float, float]] = {
    "blue": SHIRT_BGR,
    "green": TROUSERS_BGR,
    "black": (0.035, 0.035, 0.040),
    "charcoal": (0.10, 0.10, 0.11),
    "mid_grey": (0.30, 0.30, 0.30),
    "white": (0.80, 0.80, 0.78),
    "navy": (0.30, 0.11, 0.06),
    "red": (0.10, 0.10, 0.62),
    "brown": (0.10, 0.18, 0.32),
    "khaki": (0.34, 0.50, 0.58),
    "beige": (0.47, 0.62, 0.80),
}

#: Skin albedo, linear BGR: the studio's tone, and Fitzpatrick types I (very light) to VI (very dark). Linear albedos of
#: real skin are low (type VI reflects well under 15 % in red), and lighter types redden less than they lighten.
SKIN_TONES: dict[str, tuple[float, float, float]] = {
    "studio": SKIN_BGR,
    "I": (0.62, 0.72, 0.90),
    "II": (0.52, 0.63, 0.82),
    "III": (0.38, 0.50, 0.70),
    "IV": (0.24, 0.34, 0.52),
    "V": (0.13, 0.19, 0.32),
    "VI": (0.06, 0.08, 0.11),
}

SHIRT_PATTERNS: tuple[str, ...] = ("plain", "stripes")
HAIR_STYLES: tuple[str, ...] = ("none", "short_dark", "long", "cap")
#: Hair and cap colours, linear BGR.
HAIR_BGR: dict[str, tuple[float, float, float]] = {
    "short_dark": (0.030, 0.035, 0.045),
    "long": (0.07, 0.12, 0.20),
    "cap": (0.45, 0.18, 0.08),  # a mid-blue cap: clothes, not hair, but the same head-covering job
}

#: Lamp positions (metres, studio frame) by direction; "default" keeps the position of ``TakeSettings.light``.
LAMP_POSITIONS: dict[str, tuple[float, float, float] | None] = {
    "default": None,
    "front_left": (-1.7, -2.3, 2.8),
    "front_right": (1.9, -2.2, 2.8),
    "overhead": (0.1, -0.3, 3.05),
    "low_side": (2.9, -0.9, 0.95),  # below shoulder height: shadows several metres long across the floor
}
#: The second, weaker lamp (behind and to the person's right, so its shadow falls apart from the first one's), as a
#: fraction of the first lamp's direct light. It adds no ambient: the room's bounce light is already in the first.
SECOND_LAMP_POSITION = (-1.9, 1.3, 2.9)
SECOND_LAMP_SHARE = 0.5
LIGHT_LEVELS = (0.4, 1.5)

FLOORS: tuple[str, ...] = ("tiles", "green", "wood", "plain")
CODECS: tuple[str, ...] = ("mjpg", "h264")


def _check_choice(name: str, value: object, allowed: object) -> None:
    if value not in allowed:  # type: ignore[operator]
        raise ValueError(f"{name} must be one of {', '.join(map(str, allowed))}; got {value!r}")  # type: ignore[call-overload]


@dataclass(frozen=True)
class Look:
    """The person: clothes, skin, hair. Colour names index :data:`CLOTH_BGR` and :data:`SKIN_TONES`."""

    shirt: str = "blue"
    trousers: str = "green"
    shirt_pattern: str = "plain"  # "stripes": horizontal bands of ``shirt`` and ``stripe_colour``, render.STRIPE_PERIOD wide
    stripe_colour: str = "white"
    skin: str = "studio"
    hair: str = "none"  # HAIR_STYLES: hair and caps are clothes-labelled primitives over the top and back of the head

    def __post_init__(self) -> None:
        for name, value, allowed in (("shirt", self.shirt, CLOTH_BGR), ("trousers", self.trousers, CLOTH_BGR),
                                     ("stripe_colour", self.stripe_colour, CLOTH_BGR),
                                     ("shirt_pattern", self.shirt_pattern, SHIRT_PATTERNS),
                                     ("skin", self.skin, SKIN_TONES), ("hair", self.hair, HAIR_STYLES)):
            _check_choice(f"Look.{name}", value, allowed)


@dataclass(frozen=True)
class Lighting:
    """How the room is lit, applied to ``TakeSettings.light`` (see :meth:`lamps`)."""

    level: float = 1.0  # multiplies every lamp's direct light and the ambient: 0.4 (dim) .. 1.5 (bright)
    direction: str = "default"  # LAMP_POSITIONS
    second_lamp: bool = False

    def __post_init__(self) -> None:
        lo, hi = LIGHT_LEVELS
        if not lo <= self.level <= hi:
            raise ValueError(f"Lighting.level must be in {lo}..{hi}, got {self.level}")
        _check_choice("Lighting.direction", self.direction, LAMP_POSITIONS)

    def lamps(self, base: Light) -> tuple[Light, ...]:
        """The lamps of the room: ``base`` moved to ``direction`` (unless "default") and scaled by ``level``, then the
        second lamp if asked for. The default lighting returns ``(base,)`` unchanged, so an explicit ``--light`` keeps
        working exactly as before and combines with a level or a second lamp."""
        position = LAMP_POSITIONS[self.direction]
        first = base if position is None else replace(base, position=position)
        if self.level != 1.0:
            first = replace(first, intensity=first.intensity * self.level, ambient=first.ambient * self.level)
        if not self.second_lamp:
            return (first,)
        second = replace(first, position=SECOND_LAMP_POSITION, intensity=SECOND_LAMP_SHARE * first.intensity,
                         ambient=0.0)
        return first, second


@dataclass(frozen=True)
class CameraModel:
    """What the camera does to the light on top of sensor noise (``TakeSettings.noise``) and compression.

    All zero and MJPG is the studio's camera, as before. Effects are drawn from their own random stream (seeded by the
    take's seed), so switching one on leaves the sensor noise of every pixel unchanged.
    """

    codec: str = "mjpg"  # "mjpg" (.avi, intra-frame) or "h264" (.mp4, inter-frame; see studio.video_writer)
    flicker: float = 0.0  # relative amplitude of 100 Hz mains light seen by a rolling shutter
    exposure_jitter: float = 0.0  # per-frame relative gain, standard deviation
    white_balance_jitter: float = 0.0  # per-frame per-channel relative gain, standard deviation
    chroma_noise: float = 0.0  # low-frequency colour noise, standard deviation in 8-bit levels
    vignetting: float = 0.0  # relative fall-off of light at the image corners (static)

    def __post_init__(self) -> None:
        _check_choice("CameraModel.codec", self.codec, CODECS)
        for name in ("flicker", "exposure_jitter", "white_balance_jitter", "chroma_noise", "vignetting"):
            value = getattr(self, name)
            top = 20.0 if name == "chroma_noise" else 0.5
            if not 0.0 <= value <= top:
                raise ValueError(f"CameraModel.{name} must be in 0..{top:g}, got {value}")

    @property
    def suffix(self) -> str:
        """File suffix of its videos."""
        return ".avi" if self.codec == "mjpg" else ".mp4"


#: A typical USB webcam under mains light, with auto exposure and auto white balance hunting a little.
WEBCAM = CameraModel(codec="h264", flicker=0.02, exposure_jitter=0.01, white_balance_jitter=0.005, chroma_noise=1.5,
                     vignetting=0.25)
CAMERA_MODELS: dict[str, CameraModel] = {"studio": CameraModel(), "webcam": WEBCAM}


@dataclass(frozen=True)
class Appearance:
    """Person, light, floor and camera of a take; the default is the studio as it always was."""

    look: Look = field(default_factory=Look)
    lighting: Lighting = field(default_factory=Lighting)
    floor: str = "tiles"  # FLOORS: grey tiles, green carpet, wood planks, plain light grey (the board stays on all)
    camera: CameraModel = field(default_factory=CameraModel)

    def __post_init__(self) -> None:
        _check_choice("Appearance.floor", self.floor, FLOORS)

    @classmethod
    def from_dict(cls, d: dict) -> Appearance:
        """The inverse of ``dataclasses.asdict``: an appearance from the JSON a take stores."""
        return cls(look=Look(**d["look"]), lighting=Lighting(**d["lighting"]), floor=d["floor"],
                   camera=CameraModel(**d["camera"]))


def _a(look: Look = Look(), *, level: float = 1.0, direction: str = "default", second_lamp: bool = False,
       floor: str = "tiles", webcam: bool = False) -> Appearance:
    return Appearance(look=look, lighting=Lighting(level=level, direction=direction, second_lamp=second_lamp),
                      floor=floor, camera=WEBCAM if webcam else CameraModel())


#: The standard appearance matrix. Together the variants cover every colour, skin tone, hair style, light direction,
#: floor and both camera models; about half use the :data:`WEBCAM` model (see :data:`MATRIX_NOTES`).
MATRIX: dict[str, Appearance] = {
    "studio": Appearance(),
    "red_black_front_right": _a(Look(shirt="red", trousers="black"), direction="front_right", webcam=True),
    "grey_white_dark_dim": _a(Look(shirt="mid_grey", trousers="white", skin="VI"), level=0.65, webcam=True),
    "charcoal_navy": _a(Look(shirt="charcoal", trousers="navy", skin="IV"), webcam=True),
    "white_black_skin1": _a(Look(shirt="white", trousers="black", skin="I"), direction="front_left"),
    "beige_khaki": _a(Look(shirt="beige", trousers="khaki", skin="III")),
    "striped_brown_long_hair": _a(Look(shirt="brown", trousers="charcoal", shirt_pattern="stripes",
                                       stripe_colour="beige", skin="V", hair="long")),
    "dim_40": _a(Look(skin="II"), level=0.4, webcam=True),
    "bright_150": _a(Look(shirt="white", trousers="mid_grey", skin="II"), level=1.5),
    "overhead": _a(Look(shirt="navy", trousers="khaki", hair="short_dark"), direction="overhead"),
    "low_side_charcoal": _a(Look(shirt="white", trousers="charcoal", skin="IV"), direction="low_side", webcam=True),
    "two_lamps": _a(Look(shirt="red", trousers="navy", skin="III"), second_lamp=True),
    "green_floor": _a(Look(shirt="khaki", trousers="brown", skin="V"), floor="green"),
    "wood_floor": _a(Look(shirt="black", trousers="beige", skin="I", hair="short_dark"), floor="wood", webcam=True),
    "plain_floor_grey": _a(Look(shirt="blue", trousers="mid_grey", skin="II"), floor="plain", webcam=True),
    "cap_stripes_webcam": _a(Look(shirt="white", trousers="navy", shirt_pattern="stripes", stripe_colour="navy",
                                  skin="VI", hair="cap"), second_lamp=True, webcam=True),
}

MATRIX_NOTES: dict[str, str] = {
    "studio": "today's studio: blue shirt, green trousers, studio skin, one lamp, grey tiles, studio camera",
    "red_black_front_right": "red shirt, black trousers, lamp front-right; webcam",
    "grey_white_dark_dim": "mid-grey shirt, white trousers, skin VI, light level 0.65; webcam",
    "charcoal_navy": "charcoal shirt, navy trousers (dark on dark), skin IV; webcam",
    "white_black_skin1": "white shirt, black trousers, skin I, lamp front-left",
    "beige_khaki": "beige shirt close to skin, khaki trousers, skin III",
    "striped_brown_long_hair": "brown shirt with beige stripes, charcoal trousers, skin V, long hair",
    "dim_40": "studio clothes, skin II, light level 0.4; webcam",
    "bright_150": "white shirt, mid-grey trousers, skin II, light level 1.5",
    "overhead": "navy shirt, khaki trousers, short dark hair, lamp overhead",
    "low_side_charcoal": "white shirt, charcoal trousers, skin IV, low lamp at the side (long shadows); webcam",
    "two_lamps": "red shirt, navy trousers, skin III, a second weaker lamp (two shadows)",
    "green_floor": "khaki shirt, brown trousers, skin V, green carpet",
    "wood_floor": "black shirt, beige trousers, skin I, short dark hair, wooden floor; webcam",
    "plain_floor_grey": "blue shirt, mid-grey trousers, skin II, textureless light-grey floor; webcam",
    "cap_stripes_webcam": "white shirt with navy stripes, navy trousers, skin VI, cap, two lamps; webcam",
}


def matrix_settings(
    name: str, *, size: tuple[int, int] = (320, 240), frames: int = 60, motion: str = "mix", seed: int = 0,
) -> TakeSettings:
    """Take settings of the matrix variant ``name`` (a :data:`MATRIX` key)."""
    # studio imports this module, so this import waits until it is needed
    from vhcap.synth.studio import TakeSettings

    if name not in MATRIX:
        raise ValueError(f"unknown appearance variant {name!r}; known: {', '.join(MATRIX)}")
    return TakeSettings(motion=motion, size=size, frames=frames, seed=seed, appearance=MATRIX[name])
