"""full mode against the renderer's exact truth: accuracy targets, uncertainty, Monte Carlo."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import true_camera_reference

from calibration.model import CameraModel
from metrology.errors import MetrologyError
from metrology.full import (
    MONTE_CARLO_QUANTITIES,
    FullParameters,
    Window,
    full_reference,
    measure_full_frame,
    monte_carlo_uncertainties,
)
from metrology.synth import make_preset, render_background, render_frame
from metrology.synth.camera import scene_camera_model
from metrology.validate import run_validation

#: Series pooled by the validation tests: each renders the sweep under its own noise
#: seed and calibrates its own camera, so that the terms drawn once per series (the
#: calibration, the reference frame, the end model's shared offsets) are drawn
#: several times.
SERIES = 8


@pytest.fixture(scope="module")
def sweep_validation(tmp_path_factory):
    """The 31-frame sweep, 0 to 300 degrees, in 8 series, each camera calibrated from
    its own rendered views."""
    out = tmp_path_factory.mktemp("validation") / "sweep"
    return run_validation(
        out, preset="sweep", n_frames=31, calibration_views=20, plot=False, series=SERIES
    )


def _quantity(report, label, mode="full"):
    return next(q for q in report.quantities if q.label == label and q.mode == mode)


@pytest.mark.parametrize(
    "target",
    [
        "tip position RMS (mm)",
        "theta_tip max |error| (deg)",
        "arc length max |error| (relative)",
        "mean curvature max |error| (relative, |theta| >= 30 deg)",
    ],
)
def test_accuracy_targets_hold_from_0_to_300_degrees(sweep_validation, target):
    # The targets of the large-angle shape measurement (tip 0.02 mm RMS, theta
    # 0.5 deg, arc length 0.3%, mean curvature 2% beyond 30 deg), against the
    # renderer's exact truth, measured with calibrated (not the true) cameras.
    value, limit, passed = sweep_validation.checks[target]
    assert passed, f"{target}: {value:.4g} against {limit:g}"


def test_every_frame_is_measured_at_every_angle(sweep_validation):
    theta = _quantity(sweep_validation, "theta_tip (deg)")
    assert theta.error.size == 31 * SERIES
    assert np.all(np.isfinite(theta.error))
    assert theta.theta_deg.max() == pytest.approx(300.0)


def test_the_papers_method_breaks_where_full_mode_does_not(sweep_validation):
    paper = _quantity(sweep_validation, "chord angle (deg)", "paper")
    full = _quantity(sweep_validation, "chord angle (deg)", "full")
    beyond = np.abs(paper.theta_deg) >= 120
    # Past 90 degrees the lowest contour point is no longer the tip: the paper's
    # chord angle is off by degrees, full mode's by hundredths.
    assert np.nanmin(np.abs(paper.error[beyond])) > 5.0
    assert np.nanmax(np.abs(full.error)) < 0.05


FULL_LABELS = [
    "tip x (mm)",
    "tip y (mm)",
    "displacement (mm)",
    "deflection (mm)",
    "axial (mm)",
    "theta_tip (deg)",
    "chord angle (deg)",
    "arc length (mm)",
    "mean curvature (1/mm)",
    "tip path (mm)",
]


#: Median U / median |error| every quantity stays under: a guard against the
#: budget getting worse, not the target of 3, which none meets over these 8
#: series with the preset's layout (3.5 to 5.3). Their largest terms are drawn once
#: per series (the calibration's error; the reference tip's end locking, which with
#: one layout for every series is one draw for the whole run), so 8 series give 8
#: draws of them and the median is far from its expectation (``ipmc validate``'s
#: per-series block: the displacement's ratio from 1.5 to 10 between series of the
#: same sweep). The displacement, the deflection and the chord angle carry the
#: profiles' pixel locking at the ends (``full.PROFILE_LOCK_PX``), which small bends
#: need (the paper preset's coverage was 0.82-0.89 without it).
RATIO_GUARD = 6.5


@pytest.mark.parametrize("label", FULL_LABELS)
def test_error_is_within_u_in_90_percent_of_frames(sweep_validation, label):
    # |error| <= U (k = 2) in at least 90% of the pooled frames.
    assert _quantity(sweep_validation, label).summary()["coverage"] >= 0.9


@pytest.mark.parametrize("label", FULL_LABELS)
def test_u_is_not_inflated_beyond_the_guard(sweep_validation, label):
    # Not at the 3x target (a Gaussian error with an exact u gives 2 / 0.674 =
    # 2.97): a guard against the budget getting worse.
    assert _quantity(sweep_validation, label).summary()["u_ratio"] <= RATIO_GUARD


@pytest.fixture(scope="module")
def pinhole_scene():
    spec = make_preset("sweep", n_frames=7, dist_coeffs=())
    background = render_background(spec)
    frames = [render_frame(spec, i, background=background) for i in range(spec.n_frames)]
    parameters = FullParameters(
        circle_offset_mm=spec.background_offset_mm,
        camera_distance_mm=spec.distance_mm,
        blur_sigma_px=spec.blur_sigma_px,
    )
    reference = full_reference(frames[0][0], parameters=parameters)
    return spec, frames, parameters, reference


def test_parallax_corrected_scale_is_the_strips(pinhole_scene):
    spec, _, _, reference = pinhole_scene
    true_scale = spec.fx_px / spec.distance_mm
    # The circle 4 mm behind the strip would read 2% small; corrected, the scale
    # matches the strip's plane within its (tiny) uncertainty plus 1e-4 relative
    # for the rim's edge model.
    assert reference.scale.parallax_corrected
    assert abs(reference.scale.scale_px_per_mm - true_scale) < (
        3 * reference.scale.u_scale_px_per_mm + 1e-4 * true_scale
    )


def test_straight_reference_strip(pinhole_scene):
    _, frames, parameters, reference = pinhole_scene
    result = measure_full_frame(frames[0][0], reference, parameters=parameters)
    truth = frames[0][1]
    assert result.status == "ok"
    # Frame 0 hangs straight: theta and the displacement vanish to within their U.
    assert abs(result.values["theta_tip_deg"]) <= 2 * result.values["theta_tip_deg_u"] + 0.05
    assert result.values["displacement_mm"] == pytest.approx(0.0, abs=1e-12)
    assert result.values["arc_length_mm"] == pytest.approx(truth.arc_length_mm, rel=1e-3)


def test_monte_carlo_agrees_with_first_order(pinhole_scene):
    _, frames, parameters, reference = pinhole_scene
    rng = np.random.default_rng(7)
    for image, _ in frames[2::2]:
        result = measure_full_frame(image, reference, parameters=parameters)
        sampled = monte_carlo_uncertainties(
            result, reference, parameters=parameters, n_samples=150, rng=rng
        )
        for name in ("tip_x_mm", "tip_y_mm", "theta_tip_deg", "arc_length_mm", "chord_angle_deg"):
            first_order = result.values[f"{name}_u"]
            monte_carlo = sampled[f"{name}_u_mc"]
            # 150 draws estimate a standard deviation to about 6% (1 / sqrt(2 N));
            # the first-order model linearises the fit: agree within 25%.
            assert monte_carlo == pytest.approx(first_order, rel=0.25), name
    assert set(sampled) == {f"{name}_u_mc" for name in MONTE_CARLO_QUANTITIES}


def test_monte_carlo_samples_the_calibrations_lenses(sweep_validation):
    # With a calibrated camera the first-order budget takes the calibration's share
    # from lenses drawn from the model's covariance; the Monte Carlo draws one of
    # those lenses per sample (the points, the tip, T(0) and the axis it moves).
    # The first series' own scene and camera; the displacement's and the components'
    # calibration share is a large part of U there.
    import cv2

    from calibration.model import load_camera_model

    series = sweep_validation.out_dir / "series_0"
    camera = load_camera_model(series / "calibration" / "camera.yaml")
    parameters = FullParameters(circle_offset_mm=4.0, camera_distance_mm=200.0, blur_sigma_px=0.7)
    frames = [cv2.imread(str(series / "scene" / f"frame_{i:04d}.png")) for i in (0, 9, 18, 27)]
    reference = full_reference(frames[0], parameters=parameters, camera=camera)
    assert reference.calibration_draws is not None and reference.phi0_draws_rad is not None
    rng = np.random.default_rng(11)
    names = ("tip_x_mm", "tip_y_mm", "displacement_mm", "deflection_mm", "axial_mm")
    for image in frames[1:]:
        result = measure_full_frame(image, reference, parameters=parameters)
        sampled = monte_carlo_uncertainties(
            result, reference, parameters=parameters, n_samples=200, rng=rng
        )
        for name in (*names, "arc_length_mm"):
            # 200 draws: about 5 %; 32 lenses resampled add a little: within 25 %.
            assert sampled[f"{name}_u_mc"] == pytest.approx(
                result.values[f"{name}_u"], rel=0.25
            ), name


def test_camera_model_corrects_the_distortion():
    spec = make_preset("sweep", n_frames=7)
    background = render_background(spec)
    camera = scene_camera_model(spec)
    parameters = FullParameters(
        circle_offset_mm=spec.background_offset_mm,
        camera_distance_mm=spec.distance_mm,
        blur_sigma_px=spec.blur_sigma_px,
    )
    frames = [render_frame(spec, i, background=background) for i in range(spec.n_frames)]
    tip_rms, arc_max = {}, {}
    for label, model in (("raw", None), ("corrected", camera)):
        reference = full_reference(frames[0][0], parameters=parameters, camera=model)
        tip_errors, arc_errors = [], []
        for image, truth in frames[1:]:
            result = measure_full_frame(image, reference, parameters=parameters)
            tip_errors.append(
                math.hypot(
                    result.values["tip_x_mm"] - truth.tip_x_mm,
                    result.values["tip_y_mm"] - truth.tip_y_mm,
                )
            )
            arc_errors.append(result.values["arc_length_mm"] - truth.arc_length_mm)
        tip_rms[label] = math.sqrt(np.mean(np.square(tip_errors)))
        arc_max[label] = float(np.max(np.abs(arc_errors)))
    # The presets' mild barrel distortion (k1 = -0.06) moves the bent tips by up to
    # 0.02 mm and shortens the curled strip by 0.03-0.04 mm; the true model removes
    # that, down to the method's own error (0.005 mm, see the validation).
    assert tip_rms["corrected"] < 0.01
    assert tip_rms["raw"] > 2.0 * tip_rms["corrected"]
    assert arc_max["corrected"] < 0.01
    assert arc_max["raw"] > 0.02


def test_a_crop_with_a_camera_model_measures_the_same(pinhole_scene):
    spec, frames, parameters, _ = pinhole_scene
    matrix = np.array([[spec.fx_px, 0, spec.cx_px], [0, spec.fy_px, spec.cy_px], [0, 0, 1.0]])
    camera = CameraModel(
        image_width=spec.image_width_px,
        image_height=spec.image_height_px,
        camera_matrix=matrix,
        distortion_coefficients=np.array([-0.05, 0.02, 0, 0, 0]),
        lens_model="opencv5",
        backend="synthetic",
    )
    x0, y0 = 30, 0
    cropped = dataclasses.replace(parameters, crop_origin_px=(x0, y0), cropped=True)
    whole = full_reference(frames[0][0], parameters=parameters, camera=camera)
    part = full_reference(frames[0][0][y0:, x0:], parameters=cropped, camera=camera)
    for image, _ in frames[1:4]:
        a = measure_full_frame(image, whole, parameters=parameters)
        b = measure_full_frame(image[y0:, x0:], part, parameters=cropped)
        # The crop only shifts pixels: the points are moved back before the lens
        # model. Only the automatic threshold, taken over the cropped frame, differs a
        # little, which moves the results by about a hundredth of their u (1e-4 mm is
        # 0.001 px; theta's u is ~0.1 deg): a missing shift would be 30 px.
        tolerances = {
            "tip_x_mm": 1e-4,
            "tip_y_mm": 1e-4,
            "arc_length_mm": 1e-4,
            "theta_tip_deg": 1e-3,
        }
        for name, tolerance in tolerances.items():
            assert b.values[name] == pytest.approx(a.values[name], abs=tolerance), name
        assert b.centerline.tip_px[0] == pytest.approx(a.centerline.tip_px[0] - x0, abs=1e-3)


@pytest.mark.parametrize("frame", [2, 4, 6])
def test_search_near_the_previous_strip_measures_as_the_whole_frame(pinhole_scene, frame):
    # Looking for the strip only near where it was (the speed-up of a time series)
    # must give the whole frame's numbers: from the next frame's window (a small
    # move), and from a window far off (the strip has moved out: the whole frame
    # is searched again).
    _, frames, parameters, reference = pinhole_scene
    image = frames[frame][0]
    whole = measure_full_frame(image, reference, parameters=parameters)
    previous = measure_full_frame(frames[frame - 1][0], reference, parameters=parameters)
    far_off = Window(0, 40, 0, 40)
    for window in (previous.strip_window, far_off):
        near = measure_full_frame(
            image,
            reference,
            parameters=parameters,
            previous_mask=previous.strip_mask,
            previous_window=window,
        )
        assert near.status == whole.status == "ok"
        assert np.array_equal(near.strip_mask, whole.strip_mask)
        for name, value in whole.values.items():
            # Only the floating-point rounding of shifted coordinates differs.
            assert near.values[name] == pytest.approx(value, rel=1e-9, abs=1e-9, nan_ok=True), name


def test_a_camera_model_of_another_image_size_is_refused(pinhole_scene):
    # A model calibrated at another resolution would scale every point wrongly
    # (a 3% error, silently): the reference frame is refused, naming both sizes.
    spec, frames, parameters, _ = pinhole_scene
    camera = scene_camera_model(dataclasses.replace(spec, image_width_px=1280))
    with pytest.raises(MetrologyError, match=r"calibrated for 1280x\d+ images.*1100x700"):
        full_reference(frames[0][0], parameters=parameters, camera=camera)
    # A crop of a frame of the model's size is fine; one reaching past it is not.
    model = scene_camera_model(spec)
    crop = frames[0][0][:, :1000]
    inside = dataclasses.replace(parameters, crop_origin_px=(0, 0), cropped=True)
    assert full_reference(crop, parameters=inside, camera=model).scale.scale_px_per_mm > 0
    with pytest.raises(MetrologyError, match="crop at"):
        full_reference(
            crop,
            parameters=dataclasses.replace(parameters, crop_origin_px=(150, 0), cropped=True),
            camera=model,
        )


@pytest.mark.parametrize("noise_sigma", [1.0, 4.0])
def test_the_tips_along_u_follows_the_image_noise(noise_sigma):
    # The sweep's frame at 120 degrees under 12 noise seeds, with the true camera: the
    # tip's scatter along its tangent over the seeds is the end's noise. The crossing's
    # own estimate (the body's darkness noise from differences of neighbouring
    # profiles, which share pixels) is half of it; the end's u, at least sqrt(2) times
    # the body points' residual scatter (END_NOISE_PER_POINT_SCATTER), covers it at the
    # preset's read noise and at four times it. 12 seeds give a standard deviation to
    # about 21 %; measured 0.71-0.76 u, the crossing's 2.0-2.1 times its own.
    along, u_end, u_crossing = [], [], []
    for seed in range(1, 13):
        spec = make_preset("sweep", n_frames=31, seed=seed, noise_sigma=noise_sigma)
        background = render_background(spec)
        parameters, reference = true_camera_reference(spec, background)
        image, truth = render_frame(spec, 12, background=background)
        result = measure_full_frame(image, reference, parameters=parameters)
        s = reference.scale.scale_px_per_mm
        error = np.array(
            [
                result.values["tip_x_mm"] - truth.tip_x_mm,
                result.values["tip_y_mm"] - truth.tip_y_mm,
            ]
        )
        along.append(float(error @ result.tip_tangent) * s)
        u_end.append(result.u_tip_along_mm * s)
        u_crossing.append(result.centerline.u_tip_along_px)
    scatter = float(np.std(along, ddof=1))
    assert 0.45 * np.mean(u_end) < scatter < 1.3 * np.mean(u_end)
    assert scatter > 1.5 * np.mean(u_crossing)
