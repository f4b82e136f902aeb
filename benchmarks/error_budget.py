"""Full mode's errors split into a repeatable bias and noise, against the reported u.

Run ``uv run python -m benchmarks.error_budget [--seeds N] [--frames I,J,...]``.
It renders frames of the ``sweep`` preset (0 to 300 degrees) under N noise
seeds, 1 to N (seed 0 is the one ``ipmc validate`` uses, so what is derived here
is checked there on other data): the noise, dust and splashes change, the shape
does not. It measures
them with the scene's true camera model, so calibration adds no error, against
each seed's own reference frame. Then it prints, per quantity and frame:

* the mean error over the seeds: the method's bias at that shape, the same in
  every repetition;
* the standard deviation: the noise that u models;
* the mean reported u.

For an honest u, the noise's std should be about u, with the bias small
beside it. ``reference axis`` reports the reference frame's phi(0) against its
``u_phi0``; the true axis is vertical, phi(0) = 0. The clamp C's error is shown
too, with its correlation with phi(0)'s.

Last, the figures behind full mode's model terms (``metrology/full.py``), from
the tip's error in pixels split along and across the true tip tangent:
``END_COMMON_PX`` (the mean error, the same in every frame, per image
coordinate); for ``END_FRAME_PX``, the along-tangent bias left after it (its RMS
over shapes, and how fast it changes with the bending angle) and the tip's
scatter over noise seeds; ``ARC_END_MODEL_PX`` (the arc length's bias) and
``AXIS_MODEL_RAD`` (the axis's bias). "Robust" figures are 1.4826 times the
median absolute value, which a few large biases do not inflate as they do an
RMS.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from metrology.full import FullParameters, full_reference, measure_full_frame
from metrology.synth import make_preset, render_background, render_frame
from metrology.synth.camera import scene_camera_model
from metrology.validate import with_sub_pixel_geometry

#: A Gaussian's standard deviation over its median absolute value: the "robust"
#: figures below estimate a deviation this way, which a few large biases do not
#: inflate as they do an RMS.
ROBUST = 1.4826

QUANTITIES = (
    "theta_tip_deg",
    "tip_x_mm",
    "tip_y_mm",
    "arc_length_mm",
    "mean_curvature_per_mm",
    "displacement_mm",
    "axial_mm",
    "deflection_mm",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.error_budget",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seeds", type=int, default=12, help="noise seeds per frame")
    parser.add_argument(
        "--clamp-angles",
        default="0",
        help="clamp angles in degrees, dealt to the seeds in turn (e.g. -6,-3,0,3,6: the "
        "strip's edges then cross the pixel grid at other phases)",
    )
    parser.add_argument(
        "--frames",
        default="1,3,5,7,9,11,13,15,17,19,21,23,25,27,29,30",
        help="sweep frames (0-30, 10 degrees apart)",
    )
    parser.add_argument(
        "--draw-geometry",
        action="store_true",
        help="draw each seed's sub-pixel layout (clamp column, strip length, camera "
        "distance) as ipmc validate --draw-geometry does, so that the pixel grid's phases "
        "at the clamp, along the strip and at the reference tip change between seeds",
    )
    args = parser.parse_args(argv)
    frames = [int(part) for part in args.frames.split(",")]
    clamp_angles = [float(part) for part in args.clamp_angles.split(",")]
    errors = {(f, q): [] for f in frames for q in QUANTITIES}
    reported = {(f, q): [] for f in frames for q in QUANTITIES}
    axis, u_axis, clamp, u_clamp, theta = [], [], [], [], {}
    components: dict[int, tuple[float, float]] = {}
    tip_px: dict[int, list[np.ndarray]] = {f: [] for f in frames}
    arc_px: dict[int, list[float]] = {f: [] for f in frames}
    for seed in range(1, args.seeds + 1):
        angle = clamp_angles[(seed - 1) % len(clamp_angles)]
        spec = make_preset("sweep", n_frames=31, seed=seed, clamp_angle_deg=angle, check=False)
        if args.draw_geometry:
            spec = with_sub_pixel_geometry(spec)
        scale = spec.scale_px_per_mm_sample_plane
        background = render_background(spec)
        parameters = FullParameters(
            circle_offset_mm=spec.background_offset_mm,
            camera_distance_mm=spec.distance_mm,
            blur_sigma_px=spec.blur_sigma_px,
        )
        reference = full_reference(
            render_frame(spec, 0, background=background)[0],
            parameters=parameters,
            camera=scene_camera_model(spec),
        )
        axis.append(reference.phi0_rad - math.radians(angle))
        u_axis.append(reference.u_phi0_rad)
        clamp.append(reference.clamp_px[0] - spec.clamp_u_px)
        u_clamp.append(reference.u_clamp_px)
        for frame in frames:
            image, truth = render_frame(spec, frame, background=background)
            result = measure_full_frame(image, reference, parameters=parameters)
            theta[frame] = truth.theta_tip_deg
            components[frame] = (truth.deflection_mm, truth.axial_mm)
            # In the strip's own frame (the clamp turned back to vertical), where the
            # true tip tangent is theta_tip.
            tip_px[frame].append(
                scale
                * _turn_back(
                    np.array(
                        [
                            result.values["tip_x_mm"] - truth.tip_x_mm,
                            result.values["tip_y_mm"] - truth.tip_y_mm,
                        ]
                    ),
                    math.radians(angle),
                )
            )
            arc_px[frame].append(scale * (result.values["arc_length_mm"] - truth.arc_length_mm))
            for name in QUANTITIES:
                errors[frame, name].append(result.values[name] - getattr(truth, name))
                reported[frame, name].append(result.values[f"{name}_u"])
        print(f"seed {seed}/{args.seeds} measured", file=sys.stderr)
    print(
        f"{args.seeds} noise seeds, clamp angles {args.clamp_angles} deg"
        f"{', sub-pixel layout drawn per seed' if args.draw_geometry else ''}, true camera model; "
        "error = measured - true"
    )
    print(
        f"reference axis phi(0): mean {np.mean(axis):+.2e} rad, std {np.std(axis, ddof=1):.2e}, "
        f"mean u {np.mean(u_axis):.2e}"
    )
    print(
        f"clamp C, u: mean error {np.mean(clamp):+.4f} px, std {np.std(clamp, ddof=1):.4f}, "
        f"mean u {np.mean(u_clamp):.4f}; correlation with the phi(0) error "
        f"{np.corrcoef(clamp, axis)[0, 1]:+.2f}"
    )
    print(f"{'quantity':24} {'theta':>6} {'bias':>11} {'noise std':>11} {'mean u':>11}")
    for name in QUANTITIES:
        for frame in frames:
            e = np.asarray(errors[frame, name])
            u = np.asarray(reported[frame, name])
            print(
                f"{name:24} {theta[frame]:6.0f} {e.mean():+11.5f} {e.std(ddof=1):11.5f} "
                f"{u.mean():11.5f}"
            )
    print()
    print("pooled over frames and seeds:")
    print(f"  {'quantity':24} {'rms error':>10} {'median u':>10} {'|e|<=U':>7} {'U/|e|':>6}")
    for name in QUANTITIES:
        e = np.abs(np.concatenate([errors[frame, name] for frame in frames]))
        u = np.concatenate([reported[frame, name] for frame in frames])
        print(
            f"  {name:24} {np.sqrt(np.mean(e**2)):10.5f} {np.median(u):10.5f} "
            f"{np.mean(e <= 2 * u):7.2f} {2 * np.median(u) / np.median(e):6.2f}"
        )
    theta_e = np.radians(np.concatenate([errors[frame, "theta_tip_deg"] for frame in frames]))
    theta_u = np.radians(np.concatenate([reported[frame, "theta_tip_deg"] for frame in frames]))
    print_end_model(frames, theta, tip_px, arc_px, float(np.mean(axis)))
    # An axis error delta turns the components: axial by +delta x deflection and the
    # deflection by -delta x axial. Their mean errors over seeds say how large the
    # axis error is that the components see (AXIS_MODEL_RAD).
    deflection = np.array([components[f][0] for f in frames])
    axial = np.array([components[f][1] for f in frames])
    axial_bias = np.array([np.mean(errors[f, "axial_mm"]) for f in frames])
    deflection_bias = np.array([np.mean(errors[f, "deflection_mm"]) for f in frames])
    seen_in_axial = float(axial_bias @ deflection / (deflection @ deflection))
    seen_in_deflection = float(-(deflection_bias @ axial) / (axial @ axial))
    # A real axis error turns both components alike: fitted to both at once, the
    # biases that project onto only one of them weigh less.
    seen_in_both = float(
        (axial_bias @ deflection - deflection_bias @ axial)
        / (deflection @ deflection + axial @ axial)
    )
    print(
        f"  axis error the components see (AXIS_MODEL_RAD): {seen_in_axial:+.2e} rad from "
        f"the axial errors, {seen_in_deflection:+.2e} rad from the deflection's, "
        f"{seen_in_both:+.2e} rad from both"
    )
    # What theta_tip's u lacks, if anything: the spline's end tangents amplify the
    # points' small shape-dependent biases, which the residual scatter may not show.
    missing = math.sqrt(max(float(np.mean(theta_e**2) - np.mean(theta_u**2)), 0.0))
    print(
        f"  theta_tip beyond its reported u: rms error {np.sqrt(np.mean(theta_e**2)):.2e} rad, "
        f"rms u {np.sqrt(np.mean(theta_u**2)):.2e}, missing {missing:.2e} rad"
    )
    return 0


def _turn_back(vector: np.ndarray, angle_rad: float) -> np.ndarray:
    """``vector`` turned by ``-angle_rad`` (angles from +y towards +x)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([vector[0] * c - vector[1] * s, vector[1] * c + vector[0] * s])


def print_end_model(
    frames: list[int],
    theta_deg: dict[int, float],
    tip_px: dict[int, list[np.ndarray]],
    arc_px: dict[int, list[float]],
    axis_bias_rad: float,
) -> None:
    """The model terms' figures: the tip's common offset, its shape-dependent bias
    along the tip tangent, the arc length's bias and the axis's (all over seeds)."""
    bias = np.array([np.mean(tip_px[f], axis=0) for f in frames])  # (F, 2), px
    common = bias.mean(axis=0)
    # The true tangent at the tip: the axis is vertical, so phi(L) = theta_tip.
    phi = np.radians([theta_deg[f] for f in frames])
    tangent = np.column_stack([np.sin(phi), np.cos(phi)])
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    along = np.sum((bias - common) * tangent, axis=1)
    across = np.sum((bias - common) * normal, axis=1)
    noise = np.array([np.std(tip_px[f], axis=0, ddof=1) for f in frames])
    # The tip's scatter about each shape's mean, along the tangent, pooled.
    scatter = np.concatenate(
        [
            (np.asarray(tip_px[f]) - np.mean(tip_px[f], axis=0)) @ t
            for f, t in zip(frames, tangent, strict=True)
        ]
    )
    arc_bias = np.array([np.mean(arc_px[f]) for f in frames])
    print()
    print("model terms (px unless stated), from the tip's error against the true tip tangent:")
    print(
        f"  common offset (END_COMMON_PX): x {common[0]:+.4f}, y {common[1]:+.4f}; "
        f"rms per coordinate {np.sqrt(np.mean(common**2)):.4f}"
    )
    print(
        f"  shape-dependent bias after it, along the tangent (END_FRAME_PX): rms "
        f"{np.sqrt(np.mean(along**2)):.4f}, robust {ROBUST * np.median(np.abs(along)):.4f}, "
        f"max {np.abs(along).max():.4f}; across: rms "
        f"{np.sqrt(np.mean(across**2)):.4f}"
    )
    # How fast the along-tangent bias changes with the shape: its correlation
    # between neighbouring measured shapes (uncentred: the model's bias has mean 0),
    # as a decay length in bending angle.
    spacing = np.diff([theta_deg[f] for f in frames])
    neighbours = float(np.sum(along[1:] * along[:-1]) / np.sum(along**2))
    length = -float(np.median(spacing)) / math.log(neighbours) if 0 < neighbours < 1 else math.inf
    print(
        f"  its correlation between shapes {np.median(spacing):.0f} degrees apart: "
        f"{neighbours:.2f}, a decay length of {length:.0f} degrees"
    )
    print(
        f"  tip noise over seeds (END_FRAME_PX): rms std {np.sqrt(np.mean(noise**2)):.4f}; "
        f"robust {ROBUST * np.median(np.abs(scatter)):.4f}"
    )
    print(
        f"  arc length bias (ARC_END_MODEL_PX): rms {np.sqrt(np.mean(arc_bias**2)):.4f}, "
        f"robust {ROBUST * np.median(np.abs(arc_bias)):.4f}, "
        f"from {arc_bias.min():+.4f} to {arc_bias.max():+.4f}"
    )
    print(f"  reference axis bias (AXIS_MODEL_RAD): {axis_bias_rad:+.2e} rad")
    shared, residual = series_along_offsets(tip_px, tangent)
    print(
        f"  along-tangent offset shared by a series' frames (END_SHARED_PX): mean "
        f"{shared.mean():+.4f}, std over seeds {shared.std(ddof=1):.4f}, rms "
        f"{np.sqrt(np.mean(shared**2)):.4f}; along-tangent bias left after it "
        f"(END_FRAME_PX): rms {np.sqrt(np.mean(residual**2)):.4f}"
    )


def series_along_offsets(
    tip_px: dict[int, list[np.ndarray]], tangent: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each seed's tip errors fitted as ``c + b t_f``: a common offset c and an offset
    b along every frame's own tip tangent, the same in all the seed's frames.

    Returns the b of each seed (px) and, per frame, the along-tangent error left
    after it, averaged over seeds (the shape-dependent bias, px).
    """
    errors = np.stack([np.asarray(tip_px[f]) for f in tip_px], axis=1)  # (seeds, F, 2)
    n_frames = errors.shape[1]
    design = np.zeros((2 * n_frames, 3))
    design[:, 0] = tangent.reshape(-1)
    design[0::2, 1] = 1.0
    design[1::2, 2] = 1.0
    solution = np.linalg.lstsq(design, errors.reshape(errors.shape[0], -1).T, rcond=None)[0]
    left = errors - (design @ solution).T.reshape(errors.shape)
    along_left = np.sum(left.mean(axis=0) * tangent, axis=1)
    return solution[0], along_left


if __name__ == "__main__":
    sys.exit(main())
