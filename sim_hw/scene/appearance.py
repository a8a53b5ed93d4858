"""How a rendered scene looks: skin, defects, gloss, lights and sensor, varied on purpose.

:class:`Appearance` holds the renderer's appearance knobs; its defaults are the
renderer's nominal scene (bundles number for number as without it). The robustness
suite of the vision pipeline varies them one axis at a time and all together (domain
randomisation, :func:`random_appearance`):

* skin: albedo (``skin_gain``, ``skin_tint`` per BGR channel), texture family
  (``texture``: ``waves`` - the nominal mottling by 3D plane waves - or ``blotch``:
  a cellular texture of darker patches and lenticels, the second scene style) and its
  strength (``mottling``, ``grain``);
* defects: contrast of the colour defects (``spot_strength``: share of the nominal
  blend; 0.3 is a faint spot at ~0.8 of the skin, 1.0 the nominal ~0.15);
  ``spot_shape`` (``disc`` or ``ragged``: lobed, irregular outlines); whether a dent
  has its bruise colour (``dent_bruise``);
* gloss: a Blinn-Phong highlight of every LED (``specular`` strength, ``shininess``);
* lights: ``led_power`` (the modules' LEDs), ``raking_power`` and the raking LED's
  position offset (``raking_offset_mm``, M);
* sensor: ``gain``, ``noise_dn`` (sigma of the additive noise), ``blur_px`` (optics
  PSF sigma), ``gamma`` (encoding: out = 255 (in / 255)^(1 / gamma)), white balance
  (``white_balance`` per BGR channel), ``mono`` (a monochrome sensor: LED and relief
  images grey, Mono8, its response a weighted sum of the channels).

Nothing here is the vision pipeline's: the plant's truth and the vision's model are
never the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

MONO_WEIGHTS_BGR = (0.16, 0.50, 0.34)
"""A monochrome CCD's response to the renderer's B, G and R (sums to 1)."""


@dataclass(frozen=True)
class Appearance:
    """The appearance knobs (see the module docstring); defaults: the nominal scene."""

    skin_gain: float = 1.0
    skin_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    texture: str = "waves"
    mottling: float = 1.0
    grain: float = 1.0
    spot_strength: float = 1.0
    spot_shape: str = "disc"
    dent_bruise: bool = True
    specular: float = 0.0
    shininess: float = 60.0
    led_power: float = 1.0
    raking_power: float = 1.0
    raking_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gain: float = 1.0
    noise_dn: float = 1.5
    blur_px: float = 0.7
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mono: bool = False

    def __post_init__(self) -> None:
        if self.texture not in ("waves", "blotch"):
            raise ValueError(f"texture = {self.texture!r}: must be waves or blotch")
        if self.spot_shape not in ("disc", "ragged"):
            raise ValueError(f"spot_shape = {self.spot_shape!r}: must be disc or ragged")
        for name in ("skin_gain", "led_power", "gain", "gamma", "shininess"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} = {v}: must be > 0")
        for name in ("mottling", "grain", "spot_strength", "specular", "raking_power"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} = {v}: must be >= 0")
        if self.noise_dn < 0 or self.blur_px < 0:
            raise ValueError("noise_dn and blur_px must be >= 0")

    @property
    def sensor_nominal(self) -> bool:
        """Whether gain, gamma, white balance and mono are the nominal ones."""
        return (
            self.gain == 1.0
            and self.gamma == 1.0
            and self.white_balance == (1.0, 1.0, 1.0)
            and not self.mono
        )


NOMINAL = Appearance()


AXES: dict[str, tuple[Appearance, ...]] = {
    # Each axis: the nominal scene with one knob (group) taken well beyond the training
    # ranges of random_appearance where that makes sense.
    "skin_albedo": (
        Appearance(skin_gain=0.55),
        Appearance(skin_gain=1.25, skin_tint=(1.3, 1.05, 0.8)),
    ),
    "texture": (Appearance(mottling=2.5, grain=2.0), Appearance(texture="blotch")),
    "spot_contrast": (Appearance(spot_strength=0.35), Appearance(spot_strength=1.1)),
    "dent_without_bruise": (Appearance(dent_bruise=False),),
    "gloss": (Appearance(specular=0.35, shininess=40.0), Appearance(specular=0.8)),
    "led": (
        Appearance(led_power=0.6),
        Appearance(raking_power=0.6, raking_offset_mm=(60.0, 40.0, -60.0)),
    ),
    "gain": (Appearance(gain=0.6), Appearance(gain=1.35)),
    "noise": (Appearance(noise_dn=4.0),),
    "blur": (Appearance(blur_px=1.4),),
    "gamma": (Appearance(gamma=0.7), Appearance(gamma=2.2)),
    "white_balance": (
        Appearance(white_balance=(1.3, 1.0, 0.75)),
        Appearance(white_balance=(0.8, 1.0, 1.25)),
    ),
    "mono": (Appearance(mono=True),),
}
"""The robustness suite's axes of variation (see :data:`AXES` values)."""


def random_appearance(rng: np.random.Generator, mono: bool = False) -> Appearance:
    """A randomised appearance (domain randomisation; the training distribution): every
    knob drawn over a range around the nominal scene, narrower than the robustness
    suite's :data:`AXES` go; ``mono`` as given, the texture family always ``waves`` and
    spot shapes always discs (``blotch`` and ``ragged`` are the held-out second style)."""
    u = rng.uniform
    spec = float(u(0.0, 0.5)) if rng.random() < 0.4 else 0.0
    return Appearance(
        skin_gain=float(u(0.7, 1.15)),
        skin_tint=(float(u(0.85, 1.2)), float(u(0.92, 1.08)), float(u(0.85, 1.08))),
        mottling=float(u(0.6, 1.6)),
        grain=float(u(0.6, 1.5)),
        spot_strength=float(u(0.45, 1.1)),
        dent_bruise=bool(rng.random() < 0.5),
        specular=spec,
        shininess=float(u(30.0, 90.0)),
        led_power=float(u(0.75, 1.2)),
        raking_power=float(u(0.75, 1.25)),
        raking_offset_mm=(float(u(-40, 40)), float(u(-30, 30)), float(u(-40, 40))),
        gain=float(u(0.75, 1.25)),
        noise_dn=float(u(0.5, 3.0)),
        blur_px=float(u(0.5, 1.1)),
        gamma=float(np.exp(u(math.log(0.8), math.log(1.8)))),
        white_balance=(float(u(0.85, 1.2)), 1.0, float(u(0.85, 1.2))),
        mono=mono,
    )


def second_style(rng: np.random.Generator, mono: bool = False) -> Appearance:
    """The held-out scene style: blotchy cellular skin, ragged spots, randomised
    otherwise as :func:`random_appearance`."""
    return replace(random_appearance(rng, mono), texture="blotch", spot_shape="ragged")
