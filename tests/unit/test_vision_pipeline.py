"""Pipeline on seeded rendered scenes: reconstruction and localisation accuracy, goals."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.goals import InspectionStatus, Treatment
from controller.vision.defects import Candidate
from controller.vision.model3d import SurfaceModel, fit_surface
from controller.vision.pipeline import VisionPipeline, VisionSettings, default_settings
from drivers.cameras.bundle import CaptureBundle
from sim_hw.objects import DefectMix, DefectSpec, ProductRange, TuberSpec, generate_objects
from sim_hw.scene import CameraRig, GroundTruth, render_scene
from tests.scenes import sample_tuber


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    return (v[0] / n, v[1] / n, v[2] / n)


@pytest.fixture(scope="module")
def rig() -> CameraRig:
    return CameraRig.default()


@pytest.fixture(scope="module")
def pipe(rig: CameraRig) -> VisionPipeline:
    return VisionPipeline(rig.calibration, default_settings("svm"))


@pytest.fixture(scope="module")
def spotted(rig: CameraRig) -> tuple[CaptureBundle, GroundTruth]:
    defects = (
        DefectSpec("dark_spot", (0.0, 0.0, 1.0), 5.0),
        DefectSpec("greening", _unit((0.45, -0.55, 0.7)), 4.0),
    )
    return render_scene(sample_tuber(defects), 1, rig, np.random.default_rng(11))


def test_reconstruction_accuracy(
    rig: CameraRig, pipe: VisionPipeline, spotted: tuple[CaptureBundle, GroundTruth]
) -> None:
    objs = generate_objects(np.random.default_rng(77), 2, ProductRange(), DefectMix(), (30, 60))
    scenes = [spotted] + [
        render_scene(o, i, rig, np.random.default_rng(i)) for i, o in enumerate(objs)
    ]
    for bundle, gt in scenes:
        an = pipe.analyse(bundle)
        pts = gt.surface_distance(an.points_b)
        surf = gt.surface_distance(an.model.sample_points(observed_only=True))
        assert np.median(pts) < 0.7
        assert np.percentile(pts, 90) < 2.0
        assert np.median(surf) < 0.7
        assert np.percentile(surf, 90) < 2.0
        # Object centre and height in B.
        assert np.linalg.norm(an.model.centre_b[:2] - np.asarray(gt.centre_b)[:2]) < 3.0


def test_defects_located_and_goals(
    pipe: VisionPipeline, spotted: tuple[CaptureBundle, GroundTruth]
) -> None:
    bundle, gt = spotted
    res = pipe.inspect(bundle)
    assert res.status is InspectionStatus.OK
    assert len(res.goals) == len(gt.defects)
    lo = pipe.settings.l_offset_mm
    for d in gt.defects:
        dist = [math.dist(g.surface_mm, d.centre_b) for g in res.goals]
        g = res.goals[int(np.argmin(dist))]
        assert min(dist) < 1.5
        assert g.defect_class == d.defect_class
        assert np.dot(g.normal, d.normal_b) > math.cos(math.radians(15))
        assert g.area_mm2 == pytest.approx(d.area_mm2, rel=0.35)
        s, n = np.asarray(g.surface_mm), np.asarray(g.normal)
        if g.treatment is Treatment.MILL:
            np.testing.assert_allclose(g.approach_dir, -n, atol=1e-9)
            np.testing.assert_allclose(g.goal_mm, s + lo * n, atol=1e-9)
        else:
            assert g.treatment is Treatment.WATER_JET
            np.testing.assert_allclose(g.approach_dir, (0.0, 0.0, -1.0))
            np.testing.assert_allclose(g.goal_mm, s + lo * np.array([0.0, 0.0, 1.0]), atol=1e-9)
    assert res.surface_mm is not None and len(res.surface_mm) > 1000


@pytest.mark.parametrize("seed", [4, 8])
def test_relief_defects_located_at_their_true_centre(
    rig: CameraRig, pipe: VisionPipeline, seed: int
) -> None:
    # A large bump (seen by its shading only) and a large dent: the goal's surface
    # point is the true centre - the bump's top, the dent's bottom - within a fraction
    # of the defect's radius (bump 6 mm: half of it; dent 5.5 mm: 1.5 mm), although
    # stereo smooths the relief and the bump's region leans to its shaded downstream
    # flank (taken as is, the bump's centroid is 3.1-3.3 mm off in these scenes; at its
    # response peak 0.9-1.2 mm).
    defects = (
        DefectSpec("bump", _unit((0.3, -0.5, 0.8)), 6.0, 2.4),
        DefectSpec("dent", _unit((0.1, 0.5, 0.8)), 5.5, -2.0),
    )
    bundle, gt = render_scene(sample_tuber(defects, seed), 1, rig, np.random.default_rng(seed))
    res = pipe.inspect(bundle)
    assert res.status is InspectionStatus.OK
    for d, bound in zip(gt.defects, (3.0, 1.5), strict=True):
        dist = [math.dist(g.surface_mm, d.centre_b) for g in res.goals]
        assert dist, f"{d.defect_class} not found"
        g = res.goals[int(np.argmin(dist))]
        assert g.defect_class == d.defect_class
        assert min(dist) < bound


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_single_view_bump_located_by_its_response_peak(
    rig: CameraRig, pipe: VisionPipeline, seed: int
) -> None:
    # A 6 mm bump on the flank that only module 1 sees: its region holds mostly one
    # flank, so the region's own centroid lands 2.4-4.2 mm from the top in these
    # scenes; the point where the bump response peaks (the shading's slope towards the
    # raking LED, largest at the top), lifted by the relief offset, 1.3-1.9 mm.
    defects = (DefectSpec("bump", _unit((-0.1, 0.8, 0.55)), 6.0, 2.4),)
    bundle, gt = render_scene(sample_tuber(defects, seed), 1, rig, np.random.default_rng(seed))
    an = pipe.analyse(bundle)
    bumps = [d for d in an.detections if d.defect_class == "bump"]
    assert len(bumps) == 1
    assert {c.module for c in bumps[0].candidates} == {1}
    assert all(c.peak_b is not None for c in bumps[0].candidates)
    assert all(math.dist(c.centroid_b, gt.defects[0].centre_b) > 2.3 for c in bumps[0].candidates)
    assert math.dist(bumps[0].centroid_b, gt.defects[0].centre_b) < 2.2


@pytest.mark.parametrize("seed", [2, 3])
def test_neighbouring_defects_both_found(rig: CameraRig, pipe: VisionPipeline, seed: int) -> None:
    # A dent 4.6 mm (edge to edge) from a large greening patch: their strong pixels
    # touch, and both must still come out as defects of their own.
    tuber = TuberSpec(
        object_index=0,
        semi_axes_mm=(38.8, 23.2, 18.8),
        deform=(0.029, 0.026, -0.018, 0.71, -0.012),
        yaw_deg=-16.3,
        y_mm=-6.0,
        gap_before_mm=44.0,
        defects=(
            DefectSpec("dent", (-0.4951, 0.5800, 0.6469), 5.4, -2.3),
            DefectSpec("greening", (-0.4448, -0.2156, 0.8693), 6.6),
        ),
        texture_seed=1864631472,
    )
    bundle, gt = render_scene(tuber, 1, rig, np.random.default_rng(seed), velocity_mm_s=300.0)
    res = pipe.inspect(bundle)
    assert len(res.goals) == 2
    for d in gt.defects:
        dist = [math.dist(g.surface_mm, d.centre_b) for g in res.goals]
        g = res.goals[int(np.argmin(dist))]
        assert g.defect_class == d.defect_class
        assert min(dist) < 2.5


def test_ignored_class_gets_no_goal(
    rig: CameraRig, spotted: tuple[CaptureBundle, GroundTruth]
) -> None:
    st = default_settings("svm")
    st = replace(st, treatments={**st.treatments, "greening": "ignore"})
    res = VisionPipeline(rig.calibration, st).inspect(spotted[0])
    assert [g.defect_class for g in res.goals] == ["dark_spot"]


def test_defect_free_object_has_no_goals(rig: CameraRig, pipe: VisionPipeline) -> None:
    for seed in (5, 6):
        bundle, _ = render_scene(sample_tuber((), seed), 2, rig, np.random.default_rng(seed))
        res = pipe.inspect(bundle)
        assert res.status is InspectionStatus.OK
        assert res.goals == ()


def test_bad_bundle_is_uninspected(
    pipe: VisionPipeline, spotted: tuple[CaptureBundle, GroundTruth]
) -> None:
    bundle = spotted[0]
    small = CaptureBundle(
        bundle.meta, tuple(p[:100] for p in bundle.pattern), bundle.led, bundle.relief
    )
    res = pipe.inspect(small)
    assert res.status is InspectionStatus.UNINSPECTED
    assert "cam0_pattern.png" in res.reason
    empty = CaptureBundle(
        bundle.meta, tuple(np.zeros_like(p) for p in bundle.pattern), bundle.led, bundle.relief
    )
    res2 = pipe.inspect(empty)
    assert res2.status is InspectionStatus.UNINSPECTED


def test_bundle_without_relief_exposure_is_inspected(
    pipe: VisionPipeline, spotted: tuple[CaptureBundle, GroundTruth]
) -> None:
    """A two-exposure bundle (laser and LED, no relief exposure) is inspected with the
    cues that remain: both colour defects found where they are."""
    bundle, gt = spotted
    two = CaptureBundle(
        replace(bundle.meta, relief_counts=None, relief_t_s=None), bundle.pattern, bundle.led
    )
    res = pipe.inspect(two)
    assert res.status is InspectionStatus.OK, res.reason
    got = sorted(g.defect_class for g in res.goals)
    assert got == ["dark_spot", "greening"]
    for g in res.goals:
        truth = next(d for d in gt.defects if d.defect_class == g.defect_class)
        assert math.dist(g.surface_mm, truth.centre_b) < 2.5


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match=r"l_offset_mm = 5.0: must be > sqrt\(3\)"):
        VisionSettings(l_offset_mm=5.0, voxel_mm=4.0)
    with pytest.raises(ValueError, match=r"vision\.treatments\.dent = 'laser'"):
        VisionSettings(treatments={"dent": "laser"})
    with pytest.raises(ValueError, match="svm or knn"):
        VisionSettings(classifier="tree")


class _ByFirstFeature:
    """A stand-in classifier: feature 0 is the index of the class it is sure of."""

    classes_ = np.array(["bump", "dark_spot", "dent", "greening", "none"])

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        p = np.full((x.shape[0], len(self.classes_)), 0.001)
        p[np.arange(x.shape[0]), x[:, 0].astype(int)] = 1.0
        return np.asarray(p / p.sum(axis=1, keepdims=True))


_CAP_CENTRE = np.array([-40.0, 0.0, 20.0])


def _cap_model() -> SurfaceModel:
    """The closed surface of a sphere of 20 mm radius about ``_CAP_CENTRE``."""
    d = np.random.default_rng(3).normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    return fit_surface(_CAP_CENTRE + 20.0 * d[d[:, 2] > -0.2])


def _cap_candidate(module: int, cls: int, u: tuple[float, float, float]) -> Candidate:
    """A 5 mm candidate of ``module`` on the cap along the unit direction ``u``, of the
    class index ``cls`` for :class:`_ByFirstFeature`."""
    return Candidate(
        module,
        (np.zeros(1, np.intp),) * 2,
        _CAP_CENTRE + 20.0 * np.array(u),
        np.array([0.0, 0.0, 1.0]),
        math.pi * 2.5**2,
        0.9,
        np.array([float(cls)]),
    )


def test_one_views_two_bump_regions_merge_other_classes_do_not(rig: CameraRig) -> None:
    c = _CAP_CENTRE
    model = _cap_model()
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), _ByFirstFeature())
    # A bump's lit and shaded flanks, 4 mm apart, 5 mm across each, in module 0.
    left, right = _unit((-0.1, 0.0, 1.0)), _unit((0.1, 0.0, 1.0))

    def cands(cls: int) -> list[Candidate]:
        return [_cap_candidate(0, cls, u) for u in (left, right)]

    bumps = pipe._classify_and_merge(cands(0), model)
    assert len(bumps) == 1 and bumps[0].defect_class == "bump"
    assert abs(float(bumps[0].centroid_b[0]) - c[0]) < 0.5  # between the two flanks
    assert len(pipe._classify_and_merge(cands(1), model)) == 2  # two dark spots stay two


def test_a_dent_rim_seen_as_a_bump_is_dropped(rig: CameraRig) -> None:
    # A dent's downstream rim faces the raking LED and can come out as a bump: beside
    # a dent detection of that module (closer than the sum of their radii, 5 mm for
    # these 5 mm candidates) it is dropped; the same bump seen by the other module
    # only, or further off, stays.
    model = _cap_model()
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), _ByFirstFeature())

    def cand(module: int, cls: int, x_mm: float) -> Candidate:
        return _cap_candidate(module, cls, _unit((x_mm / 20.0, 0.0, 1.0)))

    dent, bump = 2, 0
    dets = pipe._classify_and_merge([cand(0, dent, 0.0), cand(0, bump, 4.0)], model)
    assert [x.defect_class for x in dets] == ["dent"]
    dets = pipe._classify_and_merge([cand(0, dent, 0.0), cand(1, bump, 4.0)], model)
    assert sorted(x.defect_class for x in dets) == ["bump", "dent"]
    dets = pipe._classify_and_merge([cand(0, dent, 0.0), cand(0, bump, 7.0)], model)
    assert sorted(x.defect_class for x in dets) == ["bump", "dent"]


def test_a_member_not_of_the_detections_class_does_not_move_it(rig: CameraRig) -> None:
    # A dent seen by both modules, 0.5 mm apart, and beside it in module 1 a region
    # its classifier calls none, 3 mm off: it chains into the group (within the
    # cross-view merge distance of module 0's dent), but the detection stays where the
    # two dent regions put it, with their size.
    model = _cap_model()
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), _ByFirstFeature())

    def cand(module: int, cls: int, x_mm: float, r_mm: float = 2.5) -> Candidate:
        c = _cap_candidate(module, cls, _unit((x_mm / 20.0, 0.0, 1.0)))
        c.area_mm2 = math.pi * r_mm**2
        return c

    dent, none = 2, 4
    pair = [cand(0, dent, 0.0), cand(1, dent, 0.5)]
    (ref,) = pipe._classify_and_merge(pair, model)
    (got,) = pipe._classify_and_merge([*pair, cand(1, none, 3.0, r_mm=4.0)], model)
    assert got.defect_class == "dent" and len(got.candidates) == 3
    assert float(np.linalg.norm(got.centroid_b - ref.centroid_b)) < 1e-6
    assert got.area_mm2 == pytest.approx(ref.area_mm2)


def test_a_dent_on_a_flank_is_located_down_the_slope(
    rig: CameraRig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The overhead LED shades a dent's up-slope inner wall and its region leans up the
    # slope: the detection is moved down it, along the surface, by
    # DOWNSLOPE_SHIFT x radius x sin^2(slope); on the top it is not moved.
    import controller.vision.pipeline as pl

    model = _cap_model()
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), _ByFirstFeature())
    dent = 2
    share = pl.DOWNSLOPE_SHIFT["dent"]
    assert share > 0.0

    def located(u: tuple[float, float, float], shift: float) -> np.ndarray:
        monkeypatch.setitem(pl.DOWNSLOPE_SHIFT, "dent", shift)
        (det,) = pipe._classify_and_merge([_cap_candidate(0, dent, u)], model)
        return np.asarray(det.centroid_b)

    flank = _unit((0.0, 0.8, 0.6))
    moved = located(flank, share) - located(flank, 0.0)
    n = np.asarray(model.normal_at(np.asarray([_CAP_CENTRE + 20.0 * np.array(flank)]))[0])
    tz = np.array([0.0, 0.0, 1.0]) - n[2] * n
    sin_slope = float(np.linalg.norm(tz))
    assert sin_slope > 0.7
    down = -tz / sin_slope
    assert float(moved @ down) == pytest.approx(share * 2.5 * sin_slope**2, rel=0.05)
    assert float(np.linalg.norm(moved - (moved @ down) * down)) < 1e-6
    top = located((0.0, 0.0, 1.0), share) - located((0.0, 0.0, 1.0), 0.0)
    assert float(np.linalg.norm(top)) < 0.02


def test_a_dents_goal_lies_below_the_measured_surface_by_what_stereo_smoothed_off(
    rig: CameraRig,
) -> None:
    # Stereo keeps sigma^2 / (sigma^2 + w^2) of a Gaussian dent's depth: the goal of a
    # dent goes below its region's measured point along the normal, deeper for a wider
    # dent up to a few mm of radius, by a share of its radius that falls as the dent
    # widens (a wide dent is measured nearly as deep as it is).
    from controller.vision.pipeline import dent_depth_below_measured

    model = _cap_model()
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), _ByFirstFeature())
    dent = 2
    depths = []
    for r in (2.0, 3.5, 5.0, 7.0):
        c = _cap_candidate(0, dent, (0.0, 0.0, 1.0))
        c.area_mm2 = math.pi * r * r
        (det,) = pipe._classify_and_merge([c], model)
        n = np.asarray(det.normal_b)
        depth = float((c.centroid_b - det.centroid_b) @ n)
        assert depth == pytest.approx(dent_depth_below_measured(r), abs=0.02)
        depths.append((r, depth))
    assert depths[0][1] < depths[1][1] < depths[2][1]
    shares = [d / r for r, d in depths]
    assert shares[0] > shares[1] > shares[2] > shares[3]
    assert 0.0 < depths[0][1] < 1.0 and depths[-1][1] < 0.15 * depths[-1][0]


def test_a_region_whose_response_peaks_on_a_bump_is_labelled_a_bump() -> None:
    # Training labels: a region holding one flank of a bump has its centroid off the
    # bump, but the pipeline locates a bump detection at the response's peak, so where
    # that lies on a true bump the region is a bump; elsewhere (or on another class)
    # it stays what its centroid lies on.
    from harness.training import label_candidates
    from sim_hw.scene import GtDefect

    up = (0.0, 0.0, 1.0)
    gt = GroundTruth(
        0,
        sample_tuber(()),
        30.0,
        (0.0, 0.0, 0.0),
        (
            GtDefect("bump", (0.0, 0.0, 20.0), up, 4.0, 50.0),
            GtDefect("dent", (30.0, 0.0, 20.0), up, 4.0, 50.0),
        ),
        0.0,
        5.0,
    )

    def cand(
        centroid: tuple[float, float, float], peak: tuple[float, float, float] | None
    ) -> Candidate:
        c = Candidate(
            0,
            (np.zeros(1, np.intp),) * 2,
            np.array(centroid),
            np.array(up),
            20.0,
            0.9,
            np.zeros(1),
        )
        c.peak_b = None if peak is None else np.array(peak)
        return c

    cands = [
        cand((8.0, 0.0, 20.0), (1.0, 0.0, 20.0)),  # flank region, peak on the bump
        cand((8.0, 0.0, 20.0), (15.0, 0.0, 20.0)),  # peak off every defect
        cand((8.0, 0.0, 20.0), None),  # no response peak
        cand((22.0, 0.0, 20.0), (29.0, 0.0, 20.0)),  # peak on the dent: not relabelled
        cand((29.0, 0.0, 20.0), (1.0, 0.0, 20.0)),  # centroid on the dent: a dent
    ]
    assert label_candidates(cands, gt) == ["bump", "none", "none", "none", "dent"]


def test_colour_defects_found_under_a_strong_white_balance(rig: CameraRig) -> None:
    """A white balance far off the nominal one tints the belt and the skin; the belt,
    grey, brings the images back before the object is cut out, and the skin's own
    colour is the reference of the spots' contrast: both colour defects found where
    they are, nothing else."""
    from sim_hw.scene.appearance import Appearance

    pipe = VisionPipeline(rig.calibration, default_settings("svm"))
    defects = (
        DefectSpec("dark_spot", (0.0, 0.0, 1.0), 5.0),
        DefectSpec("greening", _unit((0.45, -0.55, 0.7)), 4.0),
    )
    look = Appearance(white_balance=(1.3, 1.0, 0.75))
    bundle, gt = render_scene(
        sample_tuber(defects), 1, rig, np.random.default_rng(11), appearance=look
    )
    res = pipe.inspect(bundle)
    assert res.status is InspectionStatus.OK, res.reason
    assert sorted(g.defect_class for g in res.goals) == ["dark_spot", "greening"]
    for g in res.goals:
        truth = next(d for d in gt.defects if d.defect_class == g.defect_class)
        assert math.dist(g.surface_mm, truth.centre_b) < 2.0


def test_glossy_defect_free_object_has_no_goals(rig: CameraRig) -> None:
    """A glossy skin's highlights (saturated, moving between the exposures, the raking
    LED's absent from the relief one) are masked before any candidate is scored."""
    from sim_hw.scene.appearance import Appearance

    pipe = VisionPipeline(rig.calibration, default_settings("svm"))
    look = Appearance(specular=0.8)
    for seed in (5, 6):
        bundle, _ = render_scene(
            sample_tuber((), seed), 2, rig, np.random.default_rng(seed), appearance=look
        )
        res = pipe.inspect(bundle)
        assert res.status is InspectionStatus.OK
        assert res.goals == ()
