"""Candidate defect regions in a registered LED view, and their features.

Input per stereo module: the LED image registered onto the module's rectified-left
pattern window (belt travel between the exposures undone), the object mask, per-pixel
B points (mm) and their radial deviation from the smooth closed surface (mm).

Candidates: colour and brightness residuals against the surrounding skin (a
normalized Gaussian estimate over the object that ignores outliers), in CIE Lab,
scaled by their robust spread; pixels far off (hysteresis 4 / 2.5 sigma) form regions,
strongest seed first. Two defects close together can share one seed: the part of a
seed clear of the region it produced seeds again.

Features (one row per region, :data:`FEATURE_NAMES`): mean dL, da, db against the
skin; 10th and 90th percentile and spread of dL; shading dipoles along the image
direction of +Z and along image x (about M's X: the raking LED lights from upstream, so
a bump is bright on its upstream flank, a dent on its downstream one); equivalent
diameter (mm) and area (mm^2); elongation; mean, min and max 3D deviation from the
smooth surface (mm); the cosine between view ray and normal; the mean dL of the ring
around the region; the mean relief slope; the largest and smallest relief of the laser
dots (triangulated one by one) over the region grown by 2 px (mm), and how near a
measured dot comes (1: a dot in it; ~0: none near, so no relief seen either way); the
largest bump response over the grown region and its scale (:func:`bump_response`: the
LED image over the relief image, taken with the raking LED off, is the raking LED's
shading with the skin's colour cancelled; its slope towards the light peaks across a
bump's top). Peaks of the bump response away from every contrast region are candidate
regions too.

Each candidate also has the B point where the bump response peaks over its grown region
(the pipeline locates bumps there: the response is the shading's slope towards the
light, which peaks at a bump's top) and a shading centroid (:func:`shading_centroid`):
its region grown by a pixel, the B points weighted by the brightness slope along x of
the LED image alone (the pipeline's fallback for a bump without a response peak).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

FloatArray = NDArray[np.float64]

FEATURE_NAMES = (
    "dL",
    "da",
    "db",
    "dL_p10",
    "dL_p90",
    "dL_std",
    "dipole",
    "dipole_x",
    "diameter_mm",
    "area_mm2",
    "elongation",
    "dev_mean_mm",
    "dev_min_mm",
    "dev_max_mm",
    "view_cos",
    "ring_dL",
    "relief",
    "dot_relief_max_mm",
    "dot_relief_min_mm",
    "dot_cover",
    "bump_z",
    "bump_sigma_px",
    "bump_lobe_weak",
    "bump_lobe_strong",
)

COLOUR_FEATURES = ("da", "db")
"""Features a monochrome camera cannot give (its classifiers go without them)."""
RELIEF_FEATURES = ("bump_z", "bump_sigma_px", "bump_lobe_weak", "bump_lobe_strong")
"""Features of the relief exposure (a two-exposure bundle's classifiers go without)."""

# Specular highlights (the LEDs' mirror images in a glossy skin; see :func:`highlights`):
# saturated pixels (all channels); pixels brighter than the local skin in every channel
# with the white excess of gloss (in colour), or far brighter; in the LED and the relief
# exposure; where the relief exposure is there, a highlight of the raking LED is also one
# whose LED / relief ratio is far above the ratio around it (it is absent from the relief
# frame). Grown by HIGHLIGHT_GROW_PX, they are taken out of the skin before any
# candidate is sought or scored.
HIGHLIGHT_SATURATED_DN = 250
HIGHLIGHT_BRIGHT = 0.45
"""Relative brightness over the local skin of a highlight in grey (no colour to tell
gloss by)."""
HIGHLIGHT_WHITE_RISE = 0.1
"""Least rise (natural log) of the blue channel over the local skin's of a white
highlight."""
HIGHLIGHT_WHITE = 1.4
"""Least ratio of the blue channel's log rise to the red one's of a white highlight
(gloss adds the same light to every channel, so the skin's darkest channel, blue, rises
most; shading and the skin's own texture raise all alike)."""
HIGHLIGHT_WHITE_GREEN = 1.08
"""Least ratio of the green channel's log rise to the red one's of a white highlight."""
HIGHLIGHT_WHITE_CLIPPED = 1.2
"""The same against the green channel's rise, where red clips."""
HIGHLIGHT_SKIN_SIGMA_PX = 6.0
HIGHLIGHT_RATIO = 1.5
"""LED / relief ratio over the local ratio (a normalized blur) of a raking LED's
highlight (which is also brighter than the skin around it by half HIGHLIGHT_BRIGHT)."""
HIGHLIGHT_GROW_PX = 2

# A colour view's skin (the median of its object pixels clear of highlights, per
# channel; nominal scenes of development seed 611, DN): its chromaticity is what a
# view's skin is brought to before its contrast is taken (:func:`skin_normalised`),
# the classifiers having learnt the contrast of defects against this skin.
SKIN_BGR = (87.0, 124.0, 168.0)

STRONG_SIGMA = 4.0
WEAK_SIGMA = 2.5
BACKGROUND_SIGMA_PX = 8.0
L_BACKGROUND_SIGMA_PX = 7.0
RIM_PX = 7.0
RELIEF_SIGMA_PX = 3.0
RELIEF_FLOOR = 0.01
HALF_PEAK = 0.45
FAINT_PEAK = 8.0
REST_GAP_PX = 3
# A seed's rest is another defect only where its contrast rises again, by this much
# (sigma), above where it meets the region found first; a rest that falls off from
# that region is its halo (or skin texture joined to it).
REST_RISE = 1.0
# Under the raking LED (from upstream) a bump is bright on its upstream flank and dark
# on its downstream one, so the brightness falls fastest along x across its top; its
# region (by contrast) can hold one flank more than the other. The shading centroid:
# the B points of the region grown by this much (px), weighted by the positive
# brightness slope (the relief channel of :func:`residuals`).
SHADING_GROW_PX = 1
# The relief exposure: the LED image over the relief image (same LEDs without the raking
# one) is the raking LED's shading alone, the skin's colour and mottling cancelled. Its
# detail (the ratio less a normalized blur of BUMP_BACKGROUND_SIGMA_PX) is smoothed at
# each of BUMP_SIGMAS_PX and differentiated along the image direction towards the
# raking LED: a bump's lit flank faces it, so the derivative peaks across the bump's
# top; in robust spreads of the object's pixels, the largest over the scales.
BUMP_BACKGROUND_SIGMA_PX = 8.0
BUMP_SIGMAS_PX = (1.5, 2.5, 4.0)
# Where a bump's lobes are read, in scales from its top (the first inside the view).
LOBE_SHARES = (2.0, 1.5, 1.0)
# Peaks of that response above BUMP_SEED_SIGMA, deeper than BUMP_SEED_EDGE_PX inside the
# silhouette (where the ratio also follows the object's own curvature) and clear of
# every region found from the contrast by their scale's radius and BUMP_SEED_GAP_PX,
# are candidate regions too: a disc of twice their scale.
BUMP_SEED_SIGMA = 10.0
BUMP_SEED_EDGE_PX = 12.0
BUMP_SEED_GAP_PX = 3.0


@dataclass
class Candidate:
    """A candidate region of one module's view, with its 3D data in B."""

    module: int
    pixels: tuple[NDArray[np.intp], NDArray[np.intp]]
    centroid_b: FloatArray
    normal_b: FloatArray
    area_mm2: float
    view_cos: float
    features: FloatArray
    shading_centroid_b: FloatArray | None = None
    shading_pixels: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None
    # The B point of the bump response's largest value over the region grown by 2 px
    # (None where the response is nowhere positive there or the point is not measured).
    peak_b: FloatArray | None = None


def _norm_blur(
    val: NDArray[np.float32], weight: NDArray[np.float32], sigma: float
) -> NDArray[np.float32]:
    num = cv2.GaussianBlur(val * weight, (0, 0), sigma)
    den = cv2.GaussianBlur(weight, (0, 0), sigma)
    return np.asarray(num / np.maximum(den, 1e-4), dtype=np.float32)


def find_candidates(
    led_bgr: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    points_b: NDArray[np.float32],
    deviation_mm: NDArray[np.float32],
    pixel_area_mm2: NDArray[np.float32],
    normals_b: NDArray[np.float32],
    view_b: NDArray[np.float32],
    up_image: FloatArray,
    module: int,
    min_area_px: int = 8,
    max_radius_px: float = 14.0,
    relief_mm: NDArray[np.float32] | None = None,
    relief_z: NDArray[np.float32] | None = None,
    dot_cover: NDArray[np.float32] | None = None,
    relief_bgr: NDArray[np.uint8] | None = None,
    toward_light: FloatArray | None = None,
) -> list[Candidate]:
    """Candidate regions and their features in one registered view.

    Args:
        led_bgr: (h, w, 3) registered LED image.
        mask: (h, w) object mask.
        points_b: (h, w, 3) B points (mm) of the object pixels (NaN elsewhere).
        deviation_mm: (h, w) radial deviation of the measured surface from the smooth
            closed surface (mm, + outward), NaN where not measured.
        pixel_area_mm2: (h, w) surface area seen by each pixel.
        normals_b: (h, w, 3) unit surface normals.
        view_b: (h, w, 3) unit vectors from the surface towards the camera.
        up_image: (2,) unit image direction of +Z at the object.
        module: module index (kept in the candidates).
        min_area_px: smallest strong core kept (px).
        max_radius_px: largest radius of a faint region around its seed's peak (px).
        relief_mm, relief_z: (h, w) relief from the laser dots (mm, + outward, and in
            robust spreads; see :mod:`controller.vision.dots`), zero where none; the
            z adds to the image contrast, the mm give features.
        dot_cover: (h, w) nearness of a measured dot (1 at a dot, falling off as its
            relief does; zero where none).
        relief_bgr: (h, w, 3) registered relief image (raking LED off); without it
            the bump response is zero and seeds no candidate.
        toward_light: (2,) unit image direction towards the raking LED (upstream).
    """
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if inner.sum() < 50:
        return []
    # Highlights first, in the images as the camera gave them (grey: brightness only).
    inner = inner & ~highlights(led_bgr, relief_bgr, inner)
    if inner.sum() < 50:
        return []
    raw_led = led_bgr
    if led_bgr.ndim == 2:  # a monochrome camera: grey as colour (no chroma)
        led_bgr = np.asarray(cv2.cvtColor(led_bgr, cv2.COLOR_GRAY2BGR), np.uint8)
        raw_led = led_bgr
    else:
        led_bgr = skin_normalised(led_bgr, inner)
    if relief_bgr is not None and relief_bgr.ndim == 2:
        relief_bgr = np.asarray(cv2.cvtColor(relief_bgr, cv2.COLOR_GRAY2BGR), np.uint8)
    res, z = residuals(led_bgr, inner)
    if relief_mm is None or relief_z is None or dot_cover is None:
        relief_mm = np.zeros(mask.shape, np.float32)
        relief_z = relief_mm
        dot_cover = relief_mm
    z = np.sqrt(z * z + np.where(inner, relief_z, 0.0) ** 2).astype(np.float32)
    if relief_bgr is not None:
        toward = np.array([-1.0, 0.0]) if toward_light is None else toward_light
        bump = bump_response(raw_led, relief_bgr, inner, toward)
    else:
        bump = BumpResponse.none(mask.shape)
    # Seeds away from the silhouette, where shading and the belt blur the colours.
    edge = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    seed_ok = edge > RIM_PX
    strong = ((z > STRONG_SIGMA) & seed_ok).astype(np.uint8)
    weak = ((z > WEAK_SIGMA) & (edge > RIM_PX - 3.0)).astype(np.uint8)
    # Join the bright and dark lobes of a shading pattern before labelling.
    joined = cv2.morphologyEx(weak, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) & (
        edge > RIM_PX - 3.0
    ).astype(np.uint8)
    _n, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    ns, seeds, sstats, _ = cv2.connectedComponentsWithStats(strong, connectivity=8)
    view = _View(
        res,
        points_b,
        deviation_mm,
        pixel_area_mm2,
        normals_b,
        view_b,
        up_image,
        inner,
        module,
        relief_mm,
        dot_cover,
        bump,
    )
    out: list[Candidate] = []
    taken = np.zeros(z.shape, bool)
    # Strongest seeds first, so that a faint seed inside a strong region is skipped.
    peaks = np.zeros(ns)
    if ns > 1:
        peaks[1:] = ndimage.maximum(z, seeds, np.arange(1, ns))
    boxes = ndimage.find_objects(seeds)
    queue: list[tuple[float, NDArray[np.intp], NDArray[np.intp]]] = []
    for k in range(1, ns):
        box = boxes[k - 1]
        if box is None or sstats[k, cv2.CC_STAT_AREA] < min_area_px:
            continue
        by, bx = np.nonzero(seeds[box] == k)
        queue.append((float(peaks[k]), by + box[0].start, bx + box[1].start))
    queue.sort(key=lambda q: -q[0])
    while queue:
        _peak, sy, sx = queue.pop(0)
        if taken[sy, sx].mean() > 0.5:
            continue
        j = int(np.bincount(labels[sy, sx]).argmax())
        if j == 0:
            continue
        x, y = stats[j, cv2.CC_STAT_LEFT], stats[j, cv2.CC_STAT_TOP]
        w, h = stats[j, cv2.CC_STAT_WIDTH], stats[j, cv2.CC_STAT_HEIGHT]
        comp = labels[y : y + h, x : x + w] == j
        zc = np.where(comp, z[y : y + h, x : x + w], 0.0)
        # The region: half the seed's peak contrast (tight on strong spots, the full
        # extent of faint ones), the connected part holding the seed, lobes joined.
        peak = float(np.percentile(z[sy, sx], 95))
        thr = max(WEAK_SIGMA, HALF_PEAK * peak)
        sel = (zc > thr).astype(np.uint8)
        if peak < FAINT_PEAK:
            # A faint seed would spread over the skin texture: keep it to a disc
            # around its peak (no relief defect is wider than ~15 mm).
            top = int(np.argmax(z[sy, sx]))
            iy, ix = int(sy[top]), int(sx[top])
            gy, gx = np.mgrid[y : y + h, x : x + w]
            sel &= ((gy - iy) ** 2 + (gx - ix) ** 2 <= max_radius_px**2).astype(np.uint8)
            sel = cv2.morphologyEx(sel, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) & comp
        m2, lab2 = cv2.connectedComponents(sel.astype(np.uint8), connectivity=8)
        if m2 <= 1:
            continue
        hits = lab2[sy - y, sx - x]
        hits = hits[hits > 0]
        if hits.size == 0:
            continue
        keep = lab2 == int(np.bincount(hits).argmax())
        ys, xs = np.nonzero(keep)
        ys = ys + y
        xs = xs + x
        # A faint seed's region may swallow a stronger one found before: skip it then.
        overlap = taken[ys, xs]
        if overlap.mean() > 0.3:
            continue
        ys, xs = ys[~overlap], xs[~overlap]
        if ys.size < min_area_px:
            continue
        taken[ys, xs] = True
        region = np.zeros(z.shape, bool)
        region[ys, xs] = True
        # Two defects close together can share one seed: what is left of it clear of
        # this region seeds again (strongest first, as before).
        for rest in _seed_rest(sy, sx, ys, xs, z, min_area_px):
            queue.append(rest)
            queue.sort(key=lambda q: -q[0])
        cand = _describe(ys, xs, region, view)
        if cand is not None:
            out.append(cand)
    if relief_bgr is not None:
        out += _bump_candidates(view, np.asarray(edge, dtype=np.float32), taken, min_area_px)
    return out


def highlights(
    led_bgr: NDArray[np.uint8], relief_bgr: NDArray[np.uint8] | None, inner: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """Specular highlights over ``inner`` of a registered LED view (see
    ``HIGHLIGHT_*``): in the LED image and, where given, in the relief image (the
    modules' LEDs light both, 1/49 s apart, so their highlights sit elsewhere on the
    skin in each), and the raking LED's (in the LED image only: far above the LED /
    relief ratio around them); grown by ``HIGHLIGHT_GROW_PX``."""
    spec = _frame_highlights(led_bgr, inner)
    if relief_bgr is not None:
        spec |= _frame_highlights(relief_bgr, inner)
        lum = _lum(led_bgr)
        r = _lum(relief_bgr)
        ratio = ((lum + 3.0) / (r + 3.0)).astype(np.float32)
        wk = (inner & ~spec).astype(np.float32)
        # Normalized blurs of the ratio and the brightness (the weight's blur once).
        den = np.maximum(cv2.GaussianBlur(wk, (0, 0), HIGHLIGHT_SKIN_SIGMA_PX), 1e-4)
        both = (
            cv2.GaussianBlur(np.dstack([ratio * wk, lum * wk]), (0, 0), HIGHLIGHT_SKIN_SIGMA_PX)
            / den[..., None]
        )
        local, bg = both[..., 0], both[..., 1]
        spec |= (ratio > HIGHLIGHT_RATIO * local) & (lum > (1.0 + HIGHLIGHT_BRIGHT / 2) * bg)
    spec &= inner
    if not np.any(spec):
        return spec
    g = 2 * HIGHLIGHT_GROW_PX + 1
    return np.asarray(cv2.dilate(spec.astype(np.uint8), np.ones((g, g), np.uint8)) > 0) & inner


def skin_normalised(led_bgr: NDArray[np.uint8], inner: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """A colour view with its skin's chromaticity brought to ``SKIN_BGR``'s: blue and
    red scaled so that the median of ``inner``'s pixels has the blue / green and red /
    green ratios of ``SKIN_BGR`` (green, the brightness, as it is; rounded,
    saturated). The contrast of a spot against the skin, per channel a ratio, stays as
    it is, while white balance and the skin's tint cancel (and with them the shift
    they give the spots' Lab colour differences, which the classifiers learnt on the
    nominal skin)."""
    sub = led_bgr[inner]
    if sub.shape[0] < 50:
        return led_bgr
    med = np.maximum(np.median(sub, axis=0).astype(np.float64), 1.0)
    gains = np.asarray(SKIN_BGR, np.float64) / med
    gains /= gains[1]
    return np.asarray(cv2.transform(led_bgr, np.diag(gains).astype(np.float32)), np.uint8)


def _lum(img: NDArray[np.uint8]) -> NDArray[np.float32]:
    """The mean of the channels (float32; a grey image as it is)."""
    if img.ndim == 2:
        return img.astype(np.float32)
    f = img.astype(np.float32)
    return np.asarray((f[..., 0] + f[..., 1] + f[..., 2]) / np.float32(3.0), np.float32)


def _frame_highlights(img: NDArray[np.uint8], inner: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Highlights of one exposure (colour BGR or grey) over ``inner``, not grown.

    Against the local skin (a normalized blur of the pixels not far from the view's
    median brightness, nor whiter than its skin, nor already taken as highlights; two
    passes), per channel in log space (so gain, exposure, white balance and the skin's
    albedo cancel, and gamma only scales): saturated (every channel), or in colour
    brighter with the white excess of gloss: the blue channel (the skin's darkest)
    rising by more than HIGHLIGHT_WHITE_RISE and HIGHLIGHT_WHITE times the red one's
    (where red clips, HIGHLIGHT_WHITE_CLIPPED times the green one's; where green
    clips too, bright skin can look the same: not taken); a lit flank rises alike in
    every channel, greening falls in red. In grey: far brighter (HIGHLIGHT_BRIGHT), the only cue."""
    f = img.astype(np.float32)
    grey = f.ndim == 2
    low = img if grey else np.minimum(np.minimum(img[..., 0], img[..., 1]), img[..., 2])
    sat = low >= HIGHLIGHT_SATURATED_DN
    lum = _lum(img)
    if not np.any(inner):
        return sat & inner
    # Rises of the pixel's neighbourhood (sensor noise alone rises by chance); all
    # channels in one (h, w[, 3]) array, in log space.
    fb = np.asarray(cv2.GaussianBlur(f, (0, 0), 1.0), np.float32)
    log_fb = np.log(fb + np.float32(3.0))
    med = float(np.median(lum[inner]))
    skin = inner & (lum < 1.5 * med + 10.0) & (lum > 0.4 * med) & ~sat
    if not grey:
        white = log_fb[..., 0] - log_fb[..., 2]
        skin &= white < float(np.median(white[inner])) + HIGHLIGHT_WHITE_RISE
        clip_r = img[..., 2] >= HIGHLIGHT_SATURATED_DN
        clip_g = img[..., 1] >= HIGHLIGHT_SATURATED_DN
    spec = sat & inner
    sig = HIGHLIGHT_SKIN_SIGMA_PX
    for _ in range(2):
        wk = (skin & ~spec).astype(np.float32)
        den = np.maximum(cv2.GaussianBlur(wk, (0, 0), sig), np.float32(1e-4))
        num = cv2.GaussianBlur(fb * (wk if grey else wk[..., None]), (0, 0), sig)
        bg = num / (den if grey else den[..., None])
        rise = log_fb - np.log(bg + np.float32(3.0))
        if grey:
            found = rise > math.log1p(HIGHLIGHT_BRIGHT)
        else:
            rb, rg, rr = (rise[..., c] for c in range(3))
            ref = np.where(clip_r, rg, rr)
            k = np.where(clip_r, np.float32(HIGHLIGHT_WHITE_CLIPPED), np.float32(HIGHLIGHT_WHITE))
            found = (ref > 0.0) & (rb > HIGHLIGHT_WHITE_RISE) & (rb > k * ref) & ~clip_g
            # ... and green, the middle channel, rising between them (a bruise's blue
            # can rise on a dark skin, green and red not).
            found &= clip_r | (rg > HIGHLIGHT_WHITE_GREEN * rr)
        new = (sat | found) & inner
        if np.array_equal(new, spec):  # the skin is what it was: so is the next pass
            break
        spec = new
    return spec


@dataclass
class BumpResponse:
    """The bump response of a view (see ``BUMP_*`` above).

    Attributes:
        z: (h, w) the largest positive response over the scales, in robust spreads
            (zero where none is positive, and off the object).
        sigma: (h, w) the scale (px) of that response (zero where none).
        signed: per scale of ``BUMP_SIGMAS_PX``, the signed response (h, w).
        toward: (2,) unit image direction towards the raking LED.
        valid: per scale, where the response is defined (the object's pixels at least
            the smoothing's reach from its edge).
    """

    z: NDArray[np.float32]
    sigma: NDArray[np.float32]
    signed: tuple[NDArray[np.float32], ...]
    toward: FloatArray
    valid: tuple[NDArray[np.bool_], ...]

    @classmethod
    def none(cls, shape: tuple[int, ...]) -> BumpResponse:
        zero = np.zeros(shape[:2], np.float32)
        off = np.zeros(shape[:2], bool)
        return cls(
            zero,
            zero,
            tuple(zero for _ in BUMP_SIGMAS_PX),
            np.array([-1.0, 0.0]),
            tuple(off for _ in BUMP_SIGMAS_PX),
        )

    def lobes(self, y: int, x: int) -> tuple[float, float]:
        """The signed response one scale's diameter (2 sigma) on either side of (y, x)
        along the light's direction, at the scale of (y, x), as shares of the response
        there, the weaker (larger) first: a bump's top has a dark lobe on both sides (its
        lit flank ends upstream, its shaded one downstream), the bright rim of a dent
        only on one (the dent's middle).

        Where 2 sigma falls outside the response's valid area (``valid``), 1.5 then 1
        sigma is taken; a side with none of them valid takes the other side's value,
        (0, 0) if neither has one. Near the silhouette a bump's far lobe is often not
        seen, and read as 0 it made the bump look like the ratio's own trend at the rim
        (of the training candidates with a response over 10 spreads, 215 of the 274
        skin ones and 35 of the 263 bumps had a lobe of 0)."""
        peak = float(self.z[y, x])
        sig = float(self.sigma[y, x])
        if peak <= 0.0 or sig <= 0.0:
            return 0.0, 0.0
        k = BUMP_SIGMAS_PX.index(sig)
        img, ok = self.signed[k], self.valid[k]
        h, w = img.shape
        vals: list[float] = []
        for sgn in (1.0, -1.0):
            for share in LOBE_SHARES:
                ly = round(y + sgn * share * sig * self.toward[1])
                lx = round(x + sgn * share * sig * self.toward[0])
                if 0 <= ly < h and 0 <= lx < w and ok[ly, lx]:
                    vals.append(float(img[ly, lx]) / peak)
                    break
        if not vals:
            return 0.0, 0.0
        return max(vals), min(vals)


def bump_response(
    led_bgr: NDArray[np.uint8],
    relief_bgr: NDArray[np.uint8],
    inner: NDArray[np.bool_],
    toward_light: FloatArray,
) -> BumpResponse:
    """The bump response of a view (see ``BUMP_*`` above and :class:`BumpResponse`)."""
    a = led_bgr.astype(np.float32).sum(axis=2)
    b = relief_bgr.astype(np.float32).sum(axis=2)
    w = inner.astype(np.float32)
    ratio = np.where(inner, (a + 3.0) / (b + 3.0), 0.0).astype(np.float32)
    detail = ratio - _polynomial_background(ratio, w, BUMP_BACKGROUND_SIGMA_PX)
    best = np.zeros(inner.shape, np.float32)
    best_s = np.zeros(inner.shape, np.float32)
    signed: list[NDArray[np.float32]] = []
    valid: list[NDArray[np.bool_]] = []
    tx, ty = np.float32(toward_light[0]), np.float32(toward_light[1])
    for sig in BUMP_SIGMAS_PX:
        sm = _norm_blur(detail, w, sig)
        grad = np.gradient(sm)
        gy, gx = np.asarray(grad[0], np.float32), np.asarray(grad[1], np.float32)
        d = (gx * tx + gy * ty) * np.float32(sig)
        k = math.ceil(sig) + 1
        ok = cv2.erode(inner.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
        valid.append(ok)
        if not np.any(ok):
            signed.append(np.zeros(inner.shape, np.float32))
            continue
        scale = max(_mad(d[ok]), 1e-6)
        zs = np.where(ok, d / np.float32(scale), 0.0).astype(np.float32)
        signed.append(zs)
        up = zs > best
        best[up] = zs[up]
        best_s[up] = np.float32(sig)
    return BumpResponse(
        best, best_s, tuple(signed), np.asarray(toward_light, np.float64), tuple(valid)
    )


def _polynomial_background(
    val: NDArray[np.float32], weight: NDArray[np.float32], sigma: float, degree: int = 2
) -> NDArray[np.float32]:
    """``val`` smoothed by a weighted local polynomial fit of ``degree`` (Gaussian
    window ``sigma``; normalized convolution of that order): unlike a normalized blur,
    the object's own shading (a ramp, a bend) comes out nearly unchanged up to the
    edge of the weight, where it is steepest. Fitted at half resolution (the fit is
    smooth at ``sigma``) and brought back by linear interpolation.

    Per pixel the fit is in coordinates about the pixel itself, so its value there is
    the constant term; the normal equations' entries are the weight (and the weighted
    values) correlated with the separable kernels ``G(dx) dx^a G(dy) dy^b``."""
    full = val.shape
    area = cv2.INTER_AREA
    wv = np.asarray(cv2.resize(val * weight, None, fx=0.5, fy=0.5, interpolation=area), np.float32)
    wt = np.asarray(cv2.resize(weight, None, fx=0.5, fy=0.5, interpolation=area), np.float32)
    sig = sigma / 2.0
    r = math.ceil(3.0 * sig)
    d = np.arange(-r, r + 1, dtype=np.float64) / sig
    g = np.exp(-0.5 * d * d)
    kern = [np.asarray(g * d**a, np.float32) for a in range(2 * degree + 1)]
    powers = [(i, k - i) for k in range(degree + 1) for i in range(k, -1, -1)]
    n = len(powers)
    cache: dict[tuple[int, int, int], NDArray[np.float32]] = {}

    def corr(src: NDArray[np.float32], a: int, b: int, tag: int) -> NDArray[np.float32]:
        if (a, b, tag) not in cache:
            cache[(a, b, tag)] = np.asarray(
                cv2.sepFilter2D(src, cv2.CV_32F, kern[a], kern[b], borderType=cv2.BORDER_CONSTANT)
            )
        return cache[(a, b, tag)]

    # The normal equations, one plane per entry, solved by Gaussian elimination over all
    # pixels at once (symmetric positive definite where there is weight).
    m: list[list[NDArray[np.floating[Any]]]] = [
        [corr(wt, i1 + i2, j1 + j2, 0) for i2, j2 in powers] for i1, j1 in powers
    ]
    eps = np.float32(1e-4 * float(g.sum()) ** 2)
    for k in range(n):
        m[k][k] = m[k][k] + eps
    rhs: list[NDArray[np.floating[Any]]] = [corr(wv, i1, j1, 1) for i1, j1 in powers]
    for k in range(n):
        inv = np.float32(1.0) / m[k][k]
        for row in range(k + 1, n):
            f = m[row][k] * inv
            for col in range(k, n):
                m[row][col] = m[row][col] - f * m[k][col]
            rhs[row] = rhs[row] - f * rhs[k]
    coef: list[NDArray[np.floating[Any]]] = list(rhs)
    for row in range(n - 1, -1, -1):
        acc = rhs[row]
        for col in range(row + 1, n):
            acc = acc - m[row][col] * coef[col]
        coef[row] = acc / m[row][row]
    fit = np.where(m[0][0] > eps * 10, coef[0], 0.0).astype(np.float32)
    up = np.asarray(cv2.resize(fit, (full[1], full[0]), interpolation=cv2.INTER_LINEAR))
    return np.asarray(np.where(weight > 0, up, val), dtype=np.float32)


def _bump_candidates(
    view: _View, edge: NDArray[np.float32], taken: NDArray[np.bool_], min_area_px: int
) -> list[Candidate]:
    """Candidates seeded by the bump response's peaks (see ``BUMP_SEED_*``); marks
    their pixels in ``taken``."""
    bump_z, bump_s, inner = view.bump.z, view.bump.sigma, view.inner
    local_max = bump_z >= cv2.dilate(bump_z, np.ones((5, 5), np.uint8))
    peaks = np.nonzero(local_max & (bump_z > BUMP_SEED_SIGMA) & (edge > BUMP_SEED_EDGE_PX))
    if peaks[0].size == 0:
        return []
    order = np.argsort(-bump_z[peaks])
    out: list[Candidate] = []
    hh, ww = bump_z.shape
    for i in order:
        py, px = int(peaks[0][i]), int(peaks[1][i])
        r = 2.0 * float(bump_s[py, px])
        clear = cv2.distanceTransform((~taken).astype(np.uint8), cv2.DIST_L2, 3)
        if clear[py, px] < r + BUMP_SEED_GAP_PX:
            continue
        ri = math.ceil(r)
        y0, y1 = max(py - ri, 0), min(py + ri + 1, hh)
        x0, x1 = max(px - ri, 0), min(px + ri + 1, ww)
        gy, gx = np.mgrid[y0:y1, x0:x1]
        disc = ((gy - py) ** 2 + (gx - px) ** 2 <= r * r) & inner[y0:y1, x0:x1]
        ys, xs = np.nonzero(disc)
        if ys.size < min_area_px:
            continue
        ys, xs = ys + y0, xs + x0
        taken[ys, xs] = True
        region = np.zeros(bump_z.shape, bool)
        region[ys, xs] = True
        cand = _describe(ys, xs, region, view)
        if cand is not None:
            out.append(cand)
    return out


def _seed_rest(
    sy: NDArray[np.intp],
    xs_: NDArray[np.intp],
    ry: NDArray[np.intp],
    rx: NDArray[np.intp],
    z: NDArray[np.float32],
    min_area_px: int,
) -> list[tuple[float, NDArray[np.intp], NDArray[np.intp]]]:
    """Parts of a seed (pixels ``sy, xs_``) more than ``REST_GAP_PX`` from the convex
    hull of the region found from it (pixels ``ry, rx``; so not the gaps inside one
    defect) and at least twice ``min_area_px`` large, as new seeds (peak, ys, xs); only
    those whose contrast rises by ``REST_RISE`` above where they meet that region."""
    y0, y1 = int(sy.min()), int(sy.max()) + 1
    x0, x1 = int(xs_.min()), int(xs_.max()) + 1
    free = np.zeros((y1 - y0, x1 - x0), np.uint8)
    free[sy - y0, xs_ - x0] = 1
    g = REST_GAP_PX
    hull = cv2.convexHull(np.stack([rx - x0, ry - y0], axis=1).astype(np.int32))
    near = np.zeros_like(free)
    cv2.fillConvexPoly(near, hull, 1)
    grown = np.asarray(cv2.dilate(near, np.ones((2 * g + 1, 2 * g + 1), np.uint8)), np.uint8)
    free &= 1 - grown
    if int(free.sum()) < 2 * min_area_px:
        return []
    contact = cv2.dilate(grown, np.ones((3, 3), np.uint8)) > 0
    n, lab, st, _ = cv2.connectedComponentsWithStats(free, connectivity=8)
    out = []
    for i in range(1, n):
        if st[i, cv2.CC_STAT_AREA] < 2 * min_area_px:
            continue
        ly, lx = np.nonzero(lab == i)
        py, px = ly + y0, lx + x0
        zr = z[py, px]
        peak = float(zr.max())
        touch = contact[ly, lx]
        if np.any(touch) and peak < float(zr[touch].max()) + REST_RISE:
            continue
        out.append((peak, py, px))
    return out


def residuals(
    led_bgr: NDArray[np.uint8], inner: NDArray[np.bool_]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Residuals against the surrounding skin and their combined z-score.

    Returns (res, z): ``res`` (h, w, 4) = (relative L change, a change, b change) in
    CIE Lab (L as a fraction of the skin's, a and b in Lab units), then the relief
    slope (fall of the smoothed relative L along image x, per px); ``z`` (h, w) the
    root sum of squares of the four over their robust spread (floors 6 %, 1.5 units,
    1.5 units, 0.01), zero outside ``inner``.
    """
    lab = np.asarray(
        cv2.cvtColor(led_bgr.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab), dtype=np.float32
    )
    floors = np.array([0.06, 1.5, 1.5])
    sigmas = (L_BACKGROUND_SIGMA_PX, BACKGROUND_SIGMA_PX, BACKGROUND_SIGMA_PX)
    chans = [np.ascontiguousarray(lab[..., c]) for c in range(3)]
    weight = inner.astype(np.float32)
    # The three colour channels, then the relief slope.
    res = np.zeros((*inner.shape, 4), np.float32)
    z = np.zeros(inner.shape, np.float32)
    for _ in range(2):
        # The normalized blur of each channel (as _norm_blur), the weight's blur once
        # per sigma.
        den = {s: np.maximum(cv2.GaussianBlur(weight, (0, 0), s), 1e-4) for s in set(sigmas)}
        bg = [
            np.asarray(cv2.GaussianBlur(chans[c] * weight, (0, 0), sigmas[c]) / den[sigmas[c]])
            for c in range(3)
        ]
        res[..., 0] = (chans[0] - bg[0]) / np.maximum(bg[0], 5.0)
        res[..., 1] = chans[1] - bg[1]
        res[..., 2] = chans[2] - bg[2]
        sel = weight > 0
        scale = np.maximum(np.array([_mad(res[..., c][sel]) for c in range(3)]), floors)
        # Root sum of squares in float64, summed in channel order.
        q = [res[..., c] / scale[c] for c in range(3)]
        z = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).astype(np.float32)
        weight = (inner & (z < WEAK_SIGMA)).astype(np.float32)
    # Relief under the raking light: a bright upstream and a dark downstream flank,
    # i.e. a brightness slope along image x (about M's X) at the defect's scale.
    sm = _norm_blur(res[..., 0].astype(np.float32), inner.astype(np.float32), RELIEF_SIGMA_PX)
    slope = np.zeros_like(sm)
    k = round(RELIEF_SIGMA_PX)
    slope[:, k:-k] = (sm[:, : -2 * k] - sm[:, 2 * k :]) / 2.0
    inner_k = cv2.erode(inner.astype(np.uint8), np.ones((1, 2 * k + 1), np.uint8)) > 0
    slope[~inner_k] = 0.0
    s_scale = max(_mad(slope[inner_k]) if np.any(inner_k) else 0.0, RELIEF_FLOOR)
    z = np.sqrt(z * z + (slope / s_scale) ** 2).astype(np.float32)
    res[..., 3] = slope
    zb = np.asarray(cv2.GaussianBlur(z, (0, 0), 0.8), dtype=np.float32)
    zb[~inner] = 0.0
    return res, zb


def _mad(v: NDArray[np.float32]) -> float:
    if v.size == 0:
        return 1.0
    med = float(_median(v))
    return float(1.4826 * _median(np.abs(v - med)))


# _median selects from a bracket of the values: from a sample of every
# _MEDIAN_STRIDE-th value, the ranks within _MEDIAN_SPAN of the sample's middle.
_MEDIAN_STRIDE = 16
_MEDIAN_SPAN = 64


def _median(v: NDArray[np.float32]) -> np.floating[Any]:
    """``np.median(v)`` of a 1-D array (a scalar of its dtype), by selection within a
    bracket of the middle values (the same order statistics, averaged as np.median
    does); falls back to np.median for small or non-finite arrays and when the
    bracket misses."""
    n = v.size
    if n < 64 * _MEDIAN_STRIDE or not np.isfinite(v).all():
        return np.median(v)
    k_hi = n // 2
    k_lo = k_hi - 1 if n % 2 == 0 else k_hi
    sample = np.sort(v[::_MEDIAN_STRIDE])
    j = sample.size // 2
    lo = sample[max(j - _MEDIAN_SPAN, 0)]
    hi = sample[min(j + _MEDIAN_SPAN, sample.size - 1)]
    below = int(np.count_nonzero(v < lo))
    mid = v[(v >= lo) & (v <= hi)]
    if not (below <= k_lo and k_hi < below + mid.size):
        return np.median(v)
    part = np.partition(mid, [k_lo - below, k_hi - below])
    return part[k_lo - below : k_hi - below + 1].mean()


@dataclass(frozen=True)
class _View:
    """One registered view's per-pixel data, as :func:`find_candidates` takes it (see
    its arguments), for describing its regions."""

    res: NDArray[np.float32]
    points_b: NDArray[np.float32]
    deviation_mm: NDArray[np.float32]
    pixel_area_mm2: NDArray[np.float32]
    normals_b: NDArray[np.float32]
    view_b: NDArray[np.float32]
    up_image: FloatArray
    inner: NDArray[np.bool_]
    module: int
    relief_mm: NDArray[np.float32]
    dot_cover: NDArray[np.float32]
    bump: BumpResponse


def _describe(
    ys: NDArray[np.intp], xs: NDArray[np.intp], region: NDArray[np.bool_], view: _View
) -> Candidate | None:
    """The candidate of the region (pixels ``ys, xs``; ``region`` the same as a mask)
    with its features, or None where too few of its pixels have a B point."""
    res, points_b, deviation_mm = view.res, view.points_b, view.deviation_mm
    pixel_area_mm2, normals_b, view_b = view.pixel_area_mm2, view.normals_b, view.view_b
    up_image, inner, module = view.up_image, view.inner, view.module
    relief_mm, dot_cover, bump = view.relief_mm, view.dot_cover, view.bump
    pts = points_b[ys, xs].astype(np.float64)
    ok = np.isfinite(pts[:, 0])
    if ok.sum() < 4:
        return None
    area_px = pixel_area_mm2[ys, xs].astype(np.float64)
    area_px = np.where(np.isfinite(area_px), area_px, 0.0)
    wts = area_px[ok]
    if wts.sum() <= 0:
        return None
    centroid = (pts[ok] * wts[:, None]).sum(axis=0) / wts.sum()
    area = float(area_px.sum())
    nrm = normals_b[ys, xs][ok].astype(np.float64).mean(axis=0)
    nrm /= max(float(np.linalg.norm(nrm)), 1e-9)
    vc = float(np.clip(np.sum(view_b[ys, xs][ok].mean(axis=0) * nrm), 0.0, 1.0))
    # The region's residuals, one channel per row (float32, as stored).
    rv = np.ascontiguousarray(res[ys, xs].T)
    dl = rv[0].astype(np.float64)
    da = rv[1].astype(np.float64)
    db = rv[2].astype(np.float64)
    # Shading dipole over the region grown by 2 px, along the image "up" direction
    # (in the region's box with a margin: the same as over the whole view).
    hh, ww = region.shape
    y0, y1 = max(int(ys.min()) - 3, 0), min(int(ys.max()) + 4, hh)
    x0, x1 = max(int(xs.min()) - 3, 0), min(int(xs.max()) + 4, ww)
    reg_c = region[y0:y1, x0:x1]
    inner_c = inner[y0:y1, x0:x1]
    grown = cv2.dilate(reg_c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    gy, gx = np.nonzero(grown & inner_c)
    gy, gx = gy + y0, gx + x0
    cy, cx = float(ys.mean()), float(xs.mean())
    proj = (gx - cx) * up_image[0] + (gy - cy) * up_image[1]
    dip = float(np.sum(res[gy, gx, 0] * proj) / max(float(np.sum(np.abs(proj))), 1.0))
    projx = gx - cx
    dipx = float(np.sum(res[gy, gx, 0] * projx) / max(float(np.sum(np.abs(projx))), 1.0))
    near = grown & inner_c
    rel = relief_mm[y0:y1, x0:x1][near]
    rel_max = float(rel.max()) if rel.size else 0.0
    rel_min = float(rel.min()) if rel.size else 0.0
    cover_px = dot_cover[y0:y1, x0:x1][near]
    cover = float(cover_px.max()) if cover_px.size else 0.0
    bz = bump.z[y0:y1, x0:x1]
    bz_near = np.where(near, bz, -1.0)
    top = np.unravel_index(int(np.argmax(bz_near)), bz.shape)
    bump_peak = max(float(bz_near[top]), 0.0)
    bump_sig = float(bump.sigma[y0:y1, x0:x1][top]) if bump_peak > 0 else 0.0
    lobe_weak, lobe_strong = bump.lobes(int(top[0]) + y0, int(top[1]) + x0)
    ring = grown & ~reg_c & inner_c
    ring_dl = float(res[y0:y1, x0:x1, 0][ring].mean()) if np.any(ring) else 0.0
    dev = deviation_mm[ys, xs].astype(np.float64)
    dev = dev[np.isfinite(dev)]
    dev_mean = float(dev.mean()) if dev.size else 0.0
    dev_min, dev_max = (float(v) for v in np.percentile(dev, [10, 90])) if dev.size else (0.0, 0.0)
    if xs.size >= 3:
        cov = np.cov(np.stack([xs, ys]).astype(np.float64))
        ev = np.linalg.eigvalsh(cov)
        elong = float(math.sqrt(max(ev[1], 1e-6) / max(ev[0], 1e-6)))
    else:
        elong = 1.0
    diameter = 2.0 * math.sqrt(max(area, 0.0) / math.pi)
    dl_p10, dl_p90 = np.percentile(dl, [10, 90])
    feats = np.array(
        [
            dl.mean(),
            da.mean(),
            db.mean(),
            dl_p10,
            dl_p90,
            dl.std(),
            dip,
            dipx,
            diameter,
            area,
            min(elong, 10.0),
            dev_mean,
            dev_min,
            dev_max,
            vc,
            ring_dl,
            float(rv[3].mean()),
            rel_max,
            rel_min,
            cover,
            bump_peak,
            bump_sig,
            lobe_weak,
            lobe_strong,
        ],
        dtype=np.float64,
    )
    shade = shading_centroid(ys, xs, res[..., 3], points_b, inner)
    cand = Candidate(module, (ys, xs), centroid, nrm, area, vc, feats)
    if shade is not None:
        cand.shading_centroid_b, cand.shading_pixels = shade
    if bump_peak > 0.0:
        peak = points_b[int(top[0]) + y0, int(top[1]) + x0].astype(np.float64)
        if np.isfinite(peak[0]):
            cand.peak_b = peak
    return cand


def shading_centroid(
    ys: NDArray[np.intp],
    xs: NDArray[np.intp],
    slope: NDArray[np.float32],
    points_b: NDArray[np.float32],
    inner: NDArray[np.bool_],
    grow_px: int = SHADING_GROW_PX,
) -> tuple[FloatArray, tuple[NDArray[np.intp], NDArray[np.intp]]] | None:
    """Mean B point of the region (pixels ``ys, xs``) grown by ``grow_px``, weighted by
    the positive brightness slope (fall of L along image x; see :func:`residuals`),
    and the pixels that carry weight; None where no pixel does."""
    hh, ww = slope.shape
    g = grow_px
    y0, y1 = max(int(ys.min()) - g, 0), min(int(ys.max()) + g + 1, hh)
    x0, x1 = max(int(xs.min()) - g, 0), min(int(xs.max()) + g + 1, ww)
    reg = np.zeros((y1 - y0, x1 - x0), np.uint8)
    reg[ys - y0, xs - x0] = 1
    grown = cv2.dilate(reg, np.ones((2 * g + 1, 2 * g + 1), np.uint8)) > 0
    pts = points_b[y0:y1, x0:x1]
    s = slope[y0:y1, x0:x1]
    sel = grown & inner[y0:y1, x0:x1] & np.isfinite(pts[..., 0]) & (s > 0)
    py, px = np.nonzero(sel)
    if py.size < 3:
        return None
    w = s[py, px].astype(np.float64)
    p = (pts[py, px].astype(np.float64) * w[:, None]).sum(axis=0) / w.sum()
    return np.asarray(p, dtype=np.float64), (py + y0, px + x0)
