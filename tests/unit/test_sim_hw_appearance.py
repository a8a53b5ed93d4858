"""sim_hw's renderer with its appearance knobs: the nominal look unchanged, each knob
doing what it says (mono sensor, gloss, gamma, gain, second style)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.vision.defects import highlights
from drivers.cameras.bundle import CaptureBundle
from sim_hw.objects import DefectSpec
from sim_hw.scene import CameraRig, render_scene
from sim_hw.scene.appearance import AXES, Appearance, random_appearance, second_style
from tests.scenes import sample_tuber

SPOT = (DefectSpec("dark_spot", (0.0, 0.0, 1.0), 5.0),)


@pytest.fixture(scope="module")
def rig() -> CameraRig:
    return CameraRig.default()


def _render(rig: CameraRig, ap: Appearance | None = None) -> CaptureBundle:
    kw = {} if ap is None else {"appearance": ap}
    return render_scene(sample_tuber(SPOT), 1, rig, np.random.default_rng(2), **kw)[0]


@pytest.fixture(scope="module")
def nominal(rig: CameraRig) -> CaptureBundle:
    return _render(rig)


def _obj(img: np.ndarray) -> np.ndarray:
    g = img if img.ndim == 2 else img.mean(axis=2)
    return np.asarray(g > 70)


def test_nominal_appearance_is_the_renderers_scene(rig: CameraRig, nominal: CaptureBundle) -> None:
    same = _render(rig, Appearance())
    for a, b in zip(
        nominal.pattern + nominal.led + nominal.relief,
        same.pattern + same.led + same.relief,
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


def test_mono_sensor_gives_grey_led_images(rig: CameraRig, nominal: CaptureBundle) -> None:
    mono = _render(rig, Appearance(mono=True))
    assert all(img.ndim == 2 for img in mono.led + mono.relief)
    np.testing.assert_array_equal(mono.pattern[0], nominal.pattern[0])
    # The grey image follows the colour one's brightness.
    c = nominal.led[0].astype(np.float64).mean(axis=2).ravel()
    g = mono.led[0].astype(np.float64).ravel()
    assert np.corrcoef(c, g)[0, 1] > 0.98


def test_gloss_saturates_and_the_raking_highlight_is_absent_from_the_relief(
    rig: CameraRig, nominal: CaptureBundle
) -> None:
    glossy = _render(rig, Appearance(specular=0.8))
    obj = _obj(nominal.led[0])
    sat_led = (glossy.led[0].min(axis=2) >= 250) & obj
    sat_relief = (glossy.relief[0].min(axis=2) >= 250) & obj
    assert not np.any((nominal.led[0].min(axis=2) >= 250) & obj)
    assert sat_led.sum() > 200
    assert sat_relief.sum() < sat_led.sum()
    # The vision's highlight mask finds them (and nothing on the matte skin).
    inner = obj & (np.arange(obj.shape[1])[None, :] >= 0)
    found = highlights(glossy.led[0], glossy.relief[0], inner)
    assert found[sat_led].mean() > 0.95
    assert not np.any(highlights(nominal.led[0], nominal.relief[0], inner))


def test_gamma_and_gain(rig: CameraRig, nominal: CaptureBundle) -> None:
    obj = _obj(nominal.led[0])
    base = float(nominal.led[0][obj].mean())
    assert float(_render(rig, Appearance(gamma=2.2)).led[0][obj].mean()) > base + 20
    assert float(_render(rig, Appearance(gain=0.6)).led[0][obj].mean()) < 0.7 * base


def test_second_style_differs(rig: CameraRig, nominal: CaptureBundle) -> None:
    ap = second_style(np.random.default_rng(1))
    assert (ap.texture, ap.spot_shape) == ("blotch", "ragged")
    other = _render(rig, Appearance(texture="blotch", spot_shape="ragged"))
    obj = _obj(nominal.led[0])
    diff = np.abs(other.led[0].astype(int) - nominal.led[0].astype(int))[obj]
    assert diff.mean() > 3.0


def test_knobs_are_validated() -> None:
    with pytest.raises(ValueError, match="texture"):
        Appearance(texture="stripes")
    with pytest.raises(ValueError, match="gamma"):
        Appearance(gamma=0.0)
    with pytest.raises(ValueError, match="specular"):
        Appearance(specular=-1.0)
    assert "mono" in AXES and any(a.mono for a in AXES["mono"])
    r = random_appearance(np.random.default_rng(3), mono=True)
    assert r.mono and r.texture == "waves"
