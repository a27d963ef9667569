"""The records a raw capture reports: per photo, per capture, and the whole result."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..capture import Capture
from ..fileio import (
    jsonable,
)
from .config import Intrinsics, RectifyConfig


@dataclass(frozen=True)
class PhotoReport:
    """What happened to one raw photo."""

    file: str                        # file name in the raw folder
    status: str                      # "used" or "left_out"
    reason: str = ""                 # why it was left out
    index: int | None = None         # its view index in the capture (NN.png)
    width: int = 0                   # photo size after EXIF orientation, px
    height: int = 0
    bits: int = 8                    # 8 or 16 (16 when the values are not all n/255)
    rotated: bool = False            # turned 90 degrees clockwise to match the other photos
    markers: tuple = ()              # tag ids used
    dropped_markers: tuple = ()      # (id, why) of tags seen but not used
    reprojection_px: float | None = None       # RMS corner reprojection error, px
    max_reprojection_px: float | None = None   # largest corner reprojection error, px
    camera_pos: tuple | None = None  # capture frame, cm
    light_pos: tuple | None = None   # capture frame, cm
    distance_cm: float | None = None  # camera to the centre of the material
    blur: float | None = None        # tag-edge 10-90 % width, px of a 256 px crop
    blur_mm: float | None = None     # the same on the paper, mm
    saturated: float | None = None   # fraction of crop pixels with a clipped channel


@dataclass(frozen=True)
class CaptureReport:
    """The calibration and per-photo outcome of :func:`process_raw_photos`."""

    config: RectifyConfig
    intrinsics: Intrinsics
    calibration_rms_px: float | None      # None when the intrinsics came from a file
    focal_rel_std: float | None
    photos: tuple                         # PhotoReport per raw photo, by name
    image_size: float                     # cm, written to image_size.txt
    warnings: tuple = ()
    seconds: tuple = ()                   # (stage, wall seconds): detect, calibrate, rectify

    @property
    def used(self) -> list[PhotoReport]:
        return [p for p in self.photos if p.status == "used"]

    @property
    def left_out(self) -> list[PhotoReport]:
        return [p for p in self.photos if p.status != "used"]

    def to_dict(self) -> dict:
        cfg = asdict(self.config)
        cfg["flash_offset"] = list(cfg["flash_offset"])
        return {
            "format": "mgan-capture-report",
            "format_version": 1,
            "config": cfg,
            "image_size_cm": self.image_size,
            "camera": self.intrinsics.to_dict(),
            "calibration_rms_px": self.calibration_rms_px,
            "focal_rel_std": self.focal_rel_std,
            "photos": [jsonable(asdict(p)) for p in self.photos],
            "warnings": list(self.warnings),
            "seconds": dict(self.seconds),
        }


@dataclass
class RawCaptureResult:
    """Output of :func:`process_raw_photos`, written by :func:`write_raw_capture`.

    Attributes:
        capture: the rectified views (``images`` ``[N, 3, R, R]``) and their geometry.
        report: calibration and per-photo outcome.
        overlays: file stem (the full name when two photos share a stem) -> uint8 BGR
            ``[h, w, 3]`` detection overlay, for every photo.
        bits: bit depth of the written images (16 when any used photo is 16-bit).
    """

    capture: Capture
    report: CaptureReport
    overlays: dict = field(default_factory=dict)
    bits: int = 8
