"""Full mode's errors split into a repeatable bias and noise, against the reported u.

Run ``uv run python -m benchmarks.error_budget [--seeds N] [--frames I,J,...]``.
It renders frames of the ``sweep`` preset (0 to 300 degrees) under N noise
seeds: the noise, dust and splashes change, the shape does not. It measures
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
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from metrology.full import FullParameters, full_reference, measure_full_frame
from metrology.synth import make_preset, render_background, render_frame
from metrology.synth.camera import scene_camera_model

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
        "--frames", default="5,10,15,20,25,30", help="sweep frames (0-30, 10 degrees apart)"
    )
    args = parser.parse_args(argv)
    frames = [int(part) for part in args.frames.split(",")]
    errors = {(f, q): [] for f in frames for q in QUANTITIES}
    reported = {(f, q): [] for f in frames for q in QUANTITIES}
    axis, u_axis, clamp, u_clamp, theta = [], [], [], [], {}
    for seed in range(args.seeds):
        spec = make_preset("sweep", n_frames=31, seed=seed)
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
        axis.append(reference.phi0_rad)
        u_axis.append(reference.u_phi0_rad)
        clamp.append(reference.clamp_px[0] - spec.clamp_u_px)
        u_clamp.append(reference.u_clamp_px)
        for frame in frames:
            image, truth = render_frame(spec, frame, background=background)
            result = measure_full_frame(image, reference, parameters=parameters)
            theta[frame] = truth.theta_tip_deg
            for name in QUANTITIES:
                errors[frame, name].append(result.values[name] - getattr(truth, name))
                reported[frame, name].append(result.values[f"{name}_u"])
        print(f"seed {seed + 1}/{args.seeds} measured", file=sys.stderr)
    print(f"{args.seeds} noise seeds, true camera model; error = measured - true")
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
