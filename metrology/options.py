"""One sample's measurement options, and the source and settings they make.

``ipmc measure`` builds a :class:`MeasureOptions` from its command line;
``ipmc batch`` builds one per sample from its manifest. Both then call
:func:`prepare_measurement`, so a sample measured alone and in a batch is
measured the same way. The field names are the long options of
``ipmc measure`` with ``_`` for ``-``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from metrology.errors import MetrologyError

__all__ = ["MeasureOptions", "parse_point", "prepare_measurement"]


@dataclass(frozen=True)
class MeasureOptions:
    """What ``ipmc measure`` is told about one sample.

    Every field is the ``ipmc measure`` option of the same name (``--circle-offset-mm``
    is ``circle_offset_mm``); see ``ipmc measure --help`` for their meaning. Paths
    are kept as given.
    """

    source: str
    mode: str = "paper"
    threshold: float | None = None
    blur: int = 5
    circle_diameter_mm: float = 50.0
    camera: Path | None = None
    reference: int | None = None
    circle_tolerance_mm: float = 0.0
    circle_offset_mm: float | None = None
    camera_distance_mm: float | None = None
    u_circle_offset_mm: float = 0.0
    u_camera_distance_mm: float = 0.0
    scale_px_per_mm: float | None = None
    u_scale_px_per_mm: float = 0.0
    clamp: str | None = None
    plane_board: Path | None = None
    board: str | None = None
    monte_carlo: int = 0
    seed: int = 0
    blur_sigma_px: float = 1.0
    start: int = 0
    stop: int | None = None
    step: int = 1
    roi: str | None = None
    fps: float | None = None

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, where: str = "options") -> MeasureOptions:
        """Options from a mapping (a manifest entry, parsed arguments).

        Keys may use ``-`` or ``_``; keys that are not options raise
        :class:`~metrology.errors.MetrologyError` naming them and ``where``.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        normalised = {str(key).replace("-", "_"): value for key, value in values.items()}
        unknown = sorted(set(normalised) - names)
        if unknown:
            raise MetrologyError(
                f"{where}: unknown option(s) {', '.join(unknown)}; "
                f"the options are those of 'ipmc measure'"
            )
        if "source" not in normalised:
            raise MetrologyError(f"{where}: no source given")
        for key in ("camera", "plane_board"):
            if normalised.get(key) is not None:
                normalised[key] = Path(normalised[key])
        normalised["source"] = str(normalised["source"])
        return cls(**normalised)


def parse_point(text: str, option: str) -> tuple[float, float]:
    """``"U,V"`` as two floats; a clear error naming ``option`` otherwise."""
    try:
        u, v = (float(part) for part in str(text).split(","))
    except ValueError:
        raise MetrologyError(f"{option} {text!r}: expected two numbers U,V in pixels") from None
    return u, v


def _plane_mapping(image_path: Path, board: str, camera):
    import cv2

    from metrology.plane import plane_from_board_image

    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise MetrologyError(f"--plane-board {image_path}: not a readable image")
    undistort = None
    if camera is not None:
        from functools import partial

        from calibration.undistort import undistort_points

        undistort = partial(undistort_points, camera)
    return plane_from_board_image(image, board, undistort=undistort, source=str(image_path))


def prepare_measurement(options: MeasureOptions):
    """Open the source and build the settings that ``options`` describe.

    Returns
    -------
    source : FrameSource
        The selected frames (cropped where the mode measures in source pixels).
    settings : MeasureSettings
        For :func:`~metrology.pipeline.run_measurement`.

    Raises
    ------
    MetrologyError
        An option is invalid, or a file it names cannot be read.
    """
    from metrology.frames import open_frames, parse_roi
    from metrology.full import FullParameters
    from metrology.paper import PaperParameters
    from metrology.pipeline import MeasureSettings

    try:
        parameters = PaperParameters(
            threshold=120.0 if options.threshold is None else options.threshold,
            blur_kernel_px=options.blur,
            circle_diameter_mm=options.circle_diameter_mm,
        )
    except ValueError as error:
        raise MetrologyError(str(error)) from None
    roi = parse_roi(options.roi) if options.roi else None
    camera = None
    if options.camera is not None:
        from calibration.model import load_camera_model

        camera = load_camera_model(options.camera)
    # Paper mode undistorts whole frames, so the crop must follow the undistortion;
    # full mode undistorts points, shifted back by the crop's origin.
    crop_in_source = camera is None or options.mode == "full"
    offset = (roi.x, roi.y) if roi is not None and crop_in_source else (0, 0)
    if (options.plane_board is None) != (options.board is None):
        raise MetrologyError("--plane-board IMAGE and --board SPEC go together")
    plane = None
    if options.plane_board is not None:
        plane = _plane_mapping(options.plane_board, options.board, camera)
    full = FullParameters(
        threshold=options.threshold,
        circle_diameter_mm=options.circle_diameter_mm,
        circle_tolerance_mm=options.circle_tolerance_mm,
        circle_offset_mm=options.circle_offset_mm,
        camera_distance_mm=options.camera_distance_mm,
        u_circle_offset_mm=options.u_circle_offset_mm,
        u_camera_distance_mm=options.u_camera_distance_mm,
        scale_px_per_mm=options.scale_px_per_mm,
        u_scale_px_per_mm=options.u_scale_px_per_mm,
        clamp_px=None if options.clamp is None else parse_point(options.clamp, "--clamp"),
        blur_sigma_px=options.blur_sigma_px,
        crop_origin_px=offset,
        cropped=roi is not None and crop_in_source,
        plane=plane,
    )
    preprocess = None
    if camera is not None and options.mode != "full":
        from metrology.undistortion import FrameUndistorter

        preprocess = FrameUndistorter(camera, roi=roi, model_path=options.camera)
    source = open_frames(
        options.source,
        start=options.start,
        stop=options.stop,
        step=options.step,
        roi=roi if crop_in_source else None,
        fps=options.fps,
    )
    settings = MeasureSettings(
        mode=options.mode,
        paper=parameters,
        full=full,
        camera=camera,
        reference_index=options.reference,
        preprocess=preprocess,
        monte_carlo=options.monte_carlo,
        seed=options.seed,
    )
    return source, settings
