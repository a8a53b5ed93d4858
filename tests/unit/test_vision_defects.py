"""Candidate seeds: what is left of a seed after its region seeds again only when it
is another defect."""

from __future__ import annotations

import numpy as np
import pytest

from controller.vision.defects import STRONG_SIGMA, _seed_rest


def _blob(h: int, w: int, cy: float, cx: float, peak: float, sigma: float) -> np.ndarray:
    gy, gx = np.mgrid[0:h, 0:w]
    return peak * np.exp(-((gy - cy) ** 2 + (gx - cx) ** 2) / (2.0 * sigma**2))


def _rests(z: np.ndarray, region_thr: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    sy, sx = np.nonzero(z > STRONG_SIGMA)
    ry, rx = np.nonzero(z > region_thr)
    return _seed_rest(sy, sx, ry, rx, z.astype(np.float32), 8)


def test_halo_of_one_defect_does_not_seed_again() -> None:
    # One strong spot: the seed (z > 4) reaches well past its half-peak region, and its
    # contrast falls off all the way out.
    z = _blob(80, 80, 40.0, 40.0, 30.0, 9.0)
    assert _rests(z, 0.45 * 30.0) == []


def test_second_defect_in_the_same_seed_seeds_again() -> None:
    # A fainter defect joined to the strong one by the strong one's flank.
    z = np.maximum(_blob(80, 120, 40.0, 35.0, 30.0, 9.0), _blob(80, 120, 40.0, 78.0, 9.0, 4.0))
    rests = _rests(z, 0.45 * 30.0)
    assert len(rests) == 1
    peak, ys, xs = rests[0]
    assert 8.0 < peak <= 9.0
    assert abs(float(xs.mean()) - 78.0) < 6.0 and abs(float(ys.mean()) - 40.0) < 3.0


# --- the relief exposure's bump response ------------------------------------------------


def _lit_object(
    bump: bool, texture: float, size: int = 180, seed: int = 0, height_mm: float = 1.2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LED and relief images (BGR uint8) of a Lambertian ellipsoid cap seen from above,
    2 px per mm, lit by an LED above (both exposures) and a raking LED from -x (the
    LED exposure only), with an albedo mottling of relative strength ``texture`` and
    optionally a bump (radius 4 mm, ``height_mm`` high; a dent if negative) at (110, 90)
    px; and the object mask."""
    import cv2

    rng = np.random.default_rng(seed)
    gy, gx = np.mgrid[0:size, 0:size].astype(np.float64)
    u, v = (gx - size / 2) / 2.0, (gy - size / 2) / 2.0  # mm
    a, b, c = 40.0, 32.0, 25.0
    q = 1.0 - (u / a) ** 2 - (v / b) ** 2
    mask = q > 0.02
    z = c * np.sqrt(np.clip(q, 0.0, None))
    if bump:
        z = z + height_mm * np.exp(-((gx - 110) ** 2 + (gy - 90) ** 2) / (2.0 * 8.0**2))
    dzdy, dzdx = np.gradient(z, 0.5)
    n = np.stack([-dzdx, -dzdy, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    top = np.array([0.0, 0.0, 1.0])
    rake = np.array([-0.77, 0.0, 0.64])
    s_top = 0.12 + 0.38 * np.clip(n @ top, 0.0, None)
    s_rake = 0.45 * np.clip(n @ rake, 0.0, None)
    mott = cv2.GaussianBlur(rng.normal(size=(size, size)), (0, 0), 6.0)
    albedo = 0.6 * (1.0 + texture * mott / mott.std())
    noise = rng.normal(0.0, 1.5, (2, size, size))
    led = np.clip(albedo * (s_top + s_rake) * 320.0 + noise[0], 0, 255)
    rel = np.clip(albedo * s_top * 320.0 + noise[1], 0, 255)
    led3 = np.repeat(np.where(mask, led, 8.0)[..., None], 3, -1).astype(np.uint8)
    rel3 = np.repeat(np.where(mask, rel, 8.0)[..., None], 3, -1).astype(np.uint8)
    return led3, rel3, mask


def _far_from_bump(shape: tuple[int, int]) -> np.ndarray:
    gy, gx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (gx - 110) ** 2 + (gy - 90) ** 2 > 24**2


def test_bump_response_finds_a_bump_and_not_the_skin() -> None:
    import cv2

    from controller.vision.defects import BUMP_SEED_SIGMA, bump_response

    led, rel, mask = _lit_object(bump=True, texture=0.15)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    resp = bump_response(led, rel, inner, np.array([-1.0, 0.0]))
    z, sig = resp.z, resp.sigma
    near = ~_far_from_bump(z.shape)
    assert float(z[near].max()) > BUMP_SEED_SIGMA
    # The skin's mottling and the object's own shading up to its silhouette stay below.
    assert float(z[~near].max()) < BUMP_SEED_SIGMA
    top = np.unravel_index(int(np.argmax(np.where(near, z, 0.0))), z.shape)
    assert abs(int(top[1]) - 110) <= 8 and abs(int(top[0]) - 90) <= 6
    assert float(sig[top]) > 0.0


def test_bump_response_cancels_the_skin_colour() -> None:
    """The ratio of the two exposures removes the albedo: on a strongly mottled skin
    the bump still stands out of the rest of the object, where the LED image alone
    (over a flat image) does not tell it from the mottling."""
    import cv2

    from controller.vision.defects import bump_response

    plain = _lit_object(bump=True, texture=0.0)
    mottled = _lit_object(bump=True, texture=0.3)
    inner = cv2.erode(plain[2].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    toward = np.array([-1.0, 0.0])
    z0 = bump_response(plain[0], plain[1], inner, toward).z
    z1 = bump_response(mottled[0], mottled[1], inner, toward).z
    near = ~_far_from_bump(z0.shape)
    assert float(z1[near].max()) == pytest.approx(float(z0[near].max()), rel=0.2)
    assert float(z1[near].max()) > 1.5 * float(z1[~near].max())
    z2 = bump_response(mottled[0], np.full_like(mottled[1], 128), inner, toward).z
    assert float(z2[near].max()) < 1.2 * float(z2[~near].max())


def test_polynomial_background_keeps_a_bend_up_to_the_edge() -> None:
    """A quadratic shading comes out of the local quadratic fit unchanged, up to two
    pixels from the edge of the weight (the fit is made at half resolution); a
    normalized blur bends it there."""
    from controller.vision.defects import _norm_blur, _polynomial_background

    gy, gx = np.mgrid[0:120, 0:160].astype(np.float32)
    val = (1.0 + 0.004 * gx + 0.00005 * (gx - 60) ** 2 - 0.00003 * gy * gx).astype(np.float32)
    weight = np.zeros_like(val)
    weight[20:100, 30:140] = 1.0
    fit = _polynomial_background(val, weight, 8.0)
    inside = np.zeros_like(weight, dtype=bool)
    inside[22:98, 32:138] = True
    assert float(np.abs(fit - val)[inside].max()) < 3e-3
    blur = _norm_blur(val, weight, 8.0)
    assert float(np.abs(blur - val)[inside].max()) > 10 * float(np.abs(fit - val)[inside].max())


def test_bump_lobes_tell_a_bump_from_a_dent_rim() -> None:
    """Across a bump's top the response has a dark lobe on both sides along the light;
    the strongest response near a dent is on its bright rim, with the dent's middle (a
    deep negative lobe) on one side only."""
    import cv2

    from controller.vision.defects import bump_response

    def strongest(height_mm: float) -> tuple[float, tuple[float, float]]:
        led, rel, mask = _lit_object(bump=True, texture=0.15, height_mm=height_mm)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        resp = bump_response(led, rel, inner, np.array([-1.0, 0.0]))
        near = ~_far_from_bump(resp.z.shape)
        y, x = np.unravel_index(int(np.argmax(np.where(near, resp.z, 0.0))), resp.z.shape)
        return float(resp.z[y, x]), resp.lobes(int(y), int(x))

    bump_z, (bump_weak, bump_strong) = strongest(1.2)
    dent_z, (dent_weak, dent_strong) = strongest(-1.2)
    assert bump_weak < 0.0 and bump_strong < 0.0
    assert dent_weak > 0.0 and dent_strong < -0.5
    assert dent_z < bump_z


def test_bump_lobes_near_the_silhouette_read_what_is_seen() -> None:
    """A lobe whose 2-sigma point falls off the response's valid area is read nearer
    the top; a side with nothing valid takes the other side's value: near the
    silhouette a bump's far lobe is unseen, and must not read as a missing lobe (0)."""
    from controller.vision.defects import BumpResponse

    h, w, sig = 40, 60, 2.5
    z = np.zeros((h, w), np.float32)
    z[20, 30] = 20.0
    sigma = np.where(z > 0, np.float32(sig), np.float32(0.0)).astype(np.float32)
    signed = np.zeros((h, w), np.float32)
    signed[20, 30] = 20.0
    signed[20, 25] = -8.0  # 2 sigma towards the light (-x)
    signed[20, 35] = -6.0  # 2 sigma away from it
    signed[20, 32] = -4.0  # 1 sigma away from it (2.5 px, rounded to even)
    valid = np.ones((h, w), bool)
    zeros = np.zeros((h, w), np.float32)

    def lobes(valid_mask: np.ndarray) -> tuple[float, float]:
        sigs = tuple(signed if s == sig else zeros for s in (1.5, 2.5, 4.0))
        masks = tuple(valid_mask for _ in sigs)
        resp = BumpResponse(z, sigma, sigs, np.array([-1.0, 0.0]), masks)
        return resp.lobes(20, 30)

    assert lobes(valid) == pytest.approx((-6.0 / 20.0, -8.0 / 20.0))
    # The far side's 2 sigma and 1.5 sigma points off the view: its 1 sigma point.
    edge = valid.copy()
    edge[:, 34:] = False
    assert lobes(edge) == pytest.approx((-4.0 / 20.0, -8.0 / 20.0))
    # The far side unseen: both lobes are the near side's.
    edge[:, 31:] = False
    assert lobes(edge) == pytest.approx((-8.0 / 20.0, -8.0 / 20.0))
    # Neither side seen.
    none = np.zeros((h, w), bool)
    none[20, 30] = True
    assert lobes(none) == (0.0, 0.0)


# --- specular highlights and the skin's own colour ----------------------------------------


SKIN = np.array([0.40, 0.60, 0.76])  # BGR albedo of a potato skin


def _colour_view(
    gloss: float = 0.0,
    patch: tuple[float, float, float] | None = None,
    skin: np.ndarray = SKIN,
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0),
    gamma: float = 1.0,
    gloss_at: tuple[int, int] = (60, 60),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lit colour view (BGR uint8) of an ellipsoid cap, 180 px square: Lambert shading
    on a mottled ``skin`` albedo, a white additive highlight of peak ``gloss`` (share of
    full scale) at ``gloss_at``, optionally a patch of albedo ``patch`` at (110, 110)
    (radius 10 px), then white balance ``wb`` and gamma encoding; and the object mask
    and the patch's pixels."""
    import cv2

    rng = np.random.default_rng(seed)
    size = 180
    gy, gx = np.mgrid[0:size, 0:size].astype(np.float64)
    u, v = (gx - size / 2) / 2.0, (gy - size / 2) / 2.0
    q = 1.0 - (u / 40.0) ** 2 - (v / 32.0) ** 2
    mask = q > 0.02
    shade = 0.25 + 0.75 * np.sqrt(np.clip(q, 0.0, None))
    mott = cv2.GaussianBlur(rng.normal(size=(size, size)), (0, 0), 6.0)
    alb = skin[None, None, :] * (1.0 + 0.1 * mott / mott.std())[..., None]
    spot = (gx - 110) ** 2 + (gy - 110) ** 2 <= 10**2
    if patch is not None:
        alb[spot] = np.asarray(patch)
    lin = alb * shade[..., None] * 300.0
    hy, hx = gloss_at
    lin += (gloss * 255.0 * np.exp(-((gx - hx) ** 2 + (gy - hy) ** 2) / (2.0 * 6.0**2)))[..., None]
    lin = lin * np.asarray(wb)[None, None, :] + rng.normal(0.0, 1.5, lin.shape)
    lin = 255.0 * (np.clip(lin, 0.0, 255.0) / 255.0) ** (1.0 / gamma)
    img = np.where(mask[..., None], lin, 30.0)
    return np.clip(img, 0, 255).astype(np.uint8), mask, spot


def _inner(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


def _near(shape: tuple[int, ...], cy: int, cx: int, r: float) -> np.ndarray:
    gy, gx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (gx - cx) ** 2 + (gy - cy) ** 2 <= r * r


@pytest.mark.parametrize(
    ("wb", "gamma"),
    [((1.0, 1.0, 1.0), 1.0), ((1.3, 1.0, 0.75), 1.0), ((0.8, 1.0, 1.25), 2.2), ((1, 1, 1), 0.7)],
)
def test_a_white_highlight_is_masked_and_a_green_patch_is_not(
    wb: tuple[float, float, float], gamma: float
) -> None:
    """Gloss adds the LEDs' white light: its faint tail (not saturated) is found by the
    blue channel rising more than green, green more than red, against the local skin,
    under any white balance and gamma; greening (green up, red down) is kept."""
    from controller.vision.defects import highlights

    img, mask, spot = _colour_view(gloss=0.25, patch=(0.30, 0.60, 0.40), wb=wb, gamma=gamma)
    found = highlights(img, None, _inner(mask))
    core = _near(img.shape, 60, 60, 5.0)
    assert found[core].mean() > 0.95
    assert not np.any(found & spot)
    # Nothing far from the highlight (the matte skin, its mottling, the shading).
    assert not np.any(found & ~_near(img.shape, 60, 60, 22.0))


def test_no_highlight_on_matte_skin_dark_or_bright() -> None:
    from controller.vision.defects import highlights

    for skin in (SKIN, 0.55 * SKIN, np.minimum(1.35 * SKIN, 1.0)):
        img, mask, _ = _colour_view(skin=skin, patch=(0.07, 0.10, 0.15))
        assert not np.any(highlights(img, None, _inner(mask)))


def test_a_bruise_brighter_than_a_dark_skin_is_not_a_highlight() -> None:
    """On a dark skin a bruise's colour is bluer and brighter than the skin: blue rises,
    but green does not rise more than red, as gloss would make it."""
    from controller.vision.defects import highlights

    img, mask, spot = _colour_view(skin=0.55 * SKIN, patch=(0.40, 0.33, 0.44))
    assert not np.any(highlights(img, None, _inner(mask)) & spot)


def test_a_highlight_of_the_relief_exposure_is_masked_too() -> None:
    """The modules' LEDs light both exposures, 1/49 s apart: their highlights sit at
    different places on the skin in each, and both are taken out."""
    from controller.vision.defects import highlights

    led, mask, _ = _colour_view(gloss=0.3, gloss_at=(60, 60))
    rel, _, _ = _colour_view(gloss=0.3, gloss_at=(60, 80), seed=1)
    found = highlights(led, rel, _inner(mask))
    assert found[_near(led.shape, 60, 60, 4.0)].all()
    assert found[_near(led.shape, 60, 80, 4.0)].all()


def test_grey_highlights_by_brightness() -> None:
    import cv2

    from controller.vision.defects import highlights

    img, mask, spot = _colour_view(gloss=0.6, patch=(0.07, 0.10, 0.15))
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    found = highlights(grey, None, _inner(mask))
    assert found[_near(img.shape, 60, 60, 4.0)].all()
    assert not np.any(found & spot)
    plain, _, _ = _colour_view(patch=(0.07, 0.10, 0.15))
    assert not np.any(highlights(cv2.cvtColor(plain, cv2.COLOR_BGR2GRAY), None, _inner(mask)))


def test_skin_normalised_contrast_does_not_depend_on_white_balance_or_tint() -> None:
    """The residuals of a dark spot against the skin, after the skin's chromaticity is
    brought to the classifiers' skin, are nearly the same under a strong white balance
    and on a tinted skin as on the nominal one."""
    from controller.vision.defects import residuals, skin_normalised

    ref, mask, spot = _colour_view(patch=(0.07, 0.10, 0.15))
    inner = _inner(mask)
    want = residuals(skin_normalised(ref, inner), inner)[0][spot].mean(axis=0)
    # The spot's albedo is the same share of the skin's, per channel.
    for tint, wb in ((np.ones(3), (1.3, 1.0, 0.75)), (np.array([1.2, 1.0, 0.9]), (1, 1, 1))):
        patch = tuple(tint * np.array([0.07, 0.10, 0.15]))
        img, _, _ = _colour_view(patch=patch, skin=tint * SKIN, wb=wb)  # type: ignore[arg-type]
        got = residuals(skin_normalised(img, inner), inner)[0][spot].mean(axis=0)
        raw = residuals(img, inner)[0][spot].mean(axis=0)
        # dL (a share of the skin's L) within 0.05, da and db within 2 Lab units;
        # closer than without the normalisation.
        assert abs(got[0] - want[0]) < 0.05
        assert np.all(np.abs(got[1:3] - want[1:3]) < 2.0)
        assert np.abs(got[1:3] - want[1:3]).sum() < np.abs(raw[1:3] - want[1:3]).sum()
