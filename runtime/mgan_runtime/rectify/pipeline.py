"""process_raw_photos: reading, detection, calibration, poses, rectification and checks, in order."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np

from .. import markers
from ..capture import Capture
from ..errors import MarkerError
from .calibrate import Calibration, calibrate, camera_position, estimate_pose, light_position
from .config import PLAUSIBLE_DISTANCE_CM, PREVIEW_MAX_SIDE, Intrinsics, ProgressFn, RectifyConfig
from .detect import Detection, coverage, detect_markers, edge_width, make_detector, side_px
from .output import overlay
from .photos import Photo, bits_of, read_photo, rot_points_cw, to_gray_u8
from .report import CaptureReport, PhotoReport, RawCaptureResult
from .warp import offset_to_cv, rectify_photo, saturated_fraction, turn_invariant

log = logging.getLogger(__name__)


def process_raw_photos(files: list[Path], config: RectifyConfig,
                       intrinsics: Intrinsics | None = None,
                       progress: ProgressFn | None = None) -> RawCaptureResult:
    """Detect, calibrate, pose, rectify and check raw photos; nothing is written.

    Args:
        files: the photos, in capture order (see :func:`list_photos`).
        config: frame size, depth, output and thresholds.
        intrinsics: a known camera (``--intrinsics``); calibrated from the photos when None.
        progress: called as ``progress(stage, done, total)`` with stage ``"detect"`` or
            ``"rectify"``.

    Returns:
        :class:`RawCaptureResult`; left-out photos are in ``report.photos`` with a reason.

    Raises:
        MarkerError: no photos, an unreadable photo, no usable photo, too few photos to
            calibrate, or a frame whose reprojection is inconsistent in every photo.
    """
    config.validate()
    if not files:
        raise MarkerError("no photos given")
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 4)

    detector = make_detector()
    photos: list[Photo] = []
    for k, path in enumerate(files):
        photos.append(_detect_photo(path, detector, config))
        log.info("%s: %d markers", path.name, photos[-1].det.count)
        if progress:
            progress("detect", k + 1, len(files))
    t_detect = lap()

    ref = _one_orientation(photos, intrinsics, config)
    candidates = [p for p in photos if not p.reason]
    if not candidates:
        _no_usable(photos)
    calib = _calibrate_camera(candidates, ref, intrinsics, config)
    kept = _estimate_poses(candidates, config)
    intr = kept[0].intr
    warnings = _calibration_warnings(calib, intr)
    t_calibrate = lap()

    for k, p in enumerate(kept):
        _rectify(p, config, warnings)
        if progress:
            progress("rectify", k + 1, len(kept))
    used = [p for p in kept if not p.reason]
    if not used:
        _no_usable(photos)
    t_rectify = lap()

    cams, lights, reports = _photo_reports(photos, config)
    warnings += _frame_warnings(reports, config)
    for w_ in warnings:
        log.warning("%s", w_)

    capture = Capture(np.stack([p.image for p in used]), np.array(cams), np.array(lights),
                      np.full(3, config.light_power), config.image_size,
                      [f"{i:02d}" for i in range(len(used))], str(files[0].parent))
    report = CaptureReport(config, intr, calib.rms_px if calib else None,
                           calib.focal_rel_std if calib else None, tuple(reports),
                           config.image_size, tuple(warnings),
                           (("detect", t_detect), ("calibrate", t_calibrate),
                            ("rectify", t_rectify)))
    stems = [p.path.stem for p in photos]
    overlays = {(p.path.stem if stems.count(p.path.stem) == 1 else p.path.name):
                overlay(p, r, config) for p, r in zip(photos, reports)}
    bits = 16 if any(p.bits == 16 for p in used) else 8
    return RawCaptureResult(capture, report, overlays, bits)


# --------------------------------------------------------------------------------------------
# The stages, in order: each marks the photos it leaves out with a reason


def _detect_photo(path: Path, detector, config: RectifyConfig) -> Photo:
    """Read one photo, detect its markers, keep a small BGR preview for the overlay and measure
    the blur at the tag borders; the reason is set when there are too few markers, they cover
    too little of the frame or the photo is blurred."""
    img = read_photo(path)                                             # [3, H, W]
    h, w = img.shape[1:]
    gray = to_gray_u8(img)
    det = detect_markers(gray, detector)
    scale = min(1.0, PREVIEW_MAX_SIDE / max(h, w))
    size_px = (max(1, round(w * scale)), max(1, round(h * scale)))
    preview = np.stack([cv2.resize(img[c], size_px, interpolation=cv2.INTER_AREA)
                        for c in (2, 1, 0)], -1)                           # BGR
    preview = np.clip(preview * 255 + 0.5, 0, 255).astype(np.uint8)
    p = Photo(path, w, h, bits_of(img), det, preview, scale)
    if det.count:
        width_px = edge_width(gray.astype(np.float32) / 255.0, det)
        side = float(np.median(side_px(det.corners)))
        # edge width in cm on the paper, then in pixels of a 256 px image of the crop
        width_cm = width_px / side * (config.size * markers.TAG_UNITS / markers.GRID_UNITS)
        p.blur = width_cm / config.image_size * 256.0
        p.blur_mm = width_cm * 10.0
    if det.count < config.min_markers:
        p.reason = (f"only {det.count} of 16 markers found (need {config.min_markers})"
                    if det.count else "no markers found")
    elif coverage(det.ids) < config.min_coverage:
        p.reason = (f"the {det.count} markers found span only "
                    f"{100 * coverage(det.ids):.0f}% of the frame (need "
                    f"{100 * config.min_coverage:.0f}%)")
    elif not p.blur <= config.max_blur:
        p.reason = (f"blurred: tag edges {p.blur:.1f} px wide at 256 px "
                    f"({p.blur_mm:.2f} mm; limit {config.max_blur:g} px)")
    return p


def _one_orientation(photos: list[Photo], intrinsics: Intrinsics | None,
                     config: RectifyConfig) -> tuple[int, int]:
    """Bring the usable photos to one camera's orientation and return its ``(width, height)``.

    The orientation is the intrinsics' or the most common one. A photo turned by 90 degrees
    (phone held the other way) is turned back when the lens model is symmetric under that turn
    (principal point at the centre, square pixels, no tangential terms), as the direction of
    the turn is unknown after EXIF orientation; a photo of another size gets a reason.
    """
    candidates = [p for p in photos if not p.reason]
    if intrinsics is not None:
        ref = (intrinsics.width, intrinsics.height)
        can_turn = turn_invariant(intrinsics)
    else:
        sizes = [(p.width, p.height) for p in candidates] or [(photos[0].width,
                                                               photos[0].height)]
        canon = [tuple(sorted(s)) for s in sizes]
        common = max(set(canon), key=canon.count)
        landscape = sum(1 for s in sizes if tuple(sorted(s)) == common and s[0] >= s[1])
        ref = (common[1], common[0]) if 2 * landscape >= canon.count(common) else common
        can_turn = config.lens_model == "simple"
    ref_aspect = ref[0] / ref[1]
    for p in candidates:
        same = (abs(p.width / p.height / ref_aspect - 1) < 0.005 if intrinsics is not None
                else (p.width, p.height) == ref)
        turned = (abs(p.height / p.width / ref_aspect - 1) < 0.005 if intrinsics is not None
                  else (p.height, p.width) == ref)
        if same:
            continue
        if turned and can_turn:
            p.rotated = True
            p.det = Detection(p.det.ids, rot_points_cw(p.det.corners, p.height),
                              p.det.corner_shift, p.det.dropped)
            p.width, p.height = p.height, p.width
        else:
            p.reason = (f"size {p.width}x{p.height} does not match the camera "
                        f"({ref[0]}x{ref[1]}{', intrinsics file' if intrinsics else ''}); "
                        f"one camera at one zoom is handled at a time")
    return ref


def _calibrate_camera(candidates: list[Photo], ref: tuple[int, int],
                      intrinsics: Intrinsics | None, config: RectifyConfig
                      ) -> Calibration | None:
    """Set each candidate's intrinsics: the given ones at its size, or a calibration from all
    candidates, repeated without the worst photo while some (not all) reproject badly.

    Returns:
        the :class:`Calibration`, or None when ``intrinsics`` were given.
    """
    if intrinsics is not None:
        for p in candidates:
            p.intr = intrinsics.for_size(p.width, p.height)
        return None
    if len(candidates) < config.min_calibration_photos:
        raise MarkerError(f"only {len(candidates)} photo(s) with enough markers; "
                          f"calibration needs {config.min_calibration_photos} (or give the "
                          f"camera intrinsics)")
    calib_set = list(candidates)
    while True:
        calib = calibrate([p.det for p in calib_set], ref[0], ref[1], config.size,
                          config.lens_model)
        errs = np.array(calib.per_photo_px)
        if np.all(errs <= config.max_reprojection_px) or np.all(
                errs > config.max_reprojection_px) \
                or len(calib_set) <= config.min_calibration_photos:
            break
        worst = int(np.argmax(errs))
        log.info("%s: reprojection %.2f px, calibrating again without it",
                 calib_set[worst].path.name, errs[worst])
        calib_set.pop(worst)
    for p in candidates:
        p.intr = calib.intrinsics
    return calib


def _estimate_poses(candidates: list[Photo], config: RectifyConfig) -> list[Photo]:
    """Each candidate's pose; a camera below the frame or a large reprojection error leaves it
    out. Returns the photos kept (at least one)."""
    for p in candidates:
        pose = estimate_pose(p.det, p.intr, config.size)
        c = camera_position(pose, 0.0)
        if c[2] <= 0:
            p.reason = "the camera comes out below the frame (a mirrored print or photo?)"
        elif pose.rms_px > config.max_reprojection_px:
            p.reason = (f"reprojection error {pose.rms_px:.2f} px > "
                        f"{config.max_reprojection_px:g} px (the frame moved or bent, or "
                        f"misdetected tags)")
        p.pose = pose
    kept = [p for p in candidates if not p.reason]
    if not kept:
        errs = ", ".join(f"{p.path.name} {p.pose.rms_px:.1f} px" for p in candidates)
        raise MarkerError(f"the marker corners do not fit the 16-tag frame layout in any "
                          f"photo (reprojection {errs}): not an mgan-capture / tag36h11_print "
                          f"frame, or tags moved")
    return kept


def _calibration_warnings(calib: Calibration | None, intr: Intrinsics) -> list[str]:
    """Warnings on a calibration: an uncertain focal length, an unusual field of view."""
    warnings: list[str] = []
    if calib is not None:
        f = intr.K[0, 0]
        fov = math.degrees(2 * math.atan(max(intr.width, intr.height) / (2 * f)))
        if not calib.focal_rel_std <= 0.01:
            warnings.append(f"focal length uncertain by {100 * calib.focal_rel_std:.1f}% "
                            f"(camera distances as much): tilt the phone more between photos, "
                            f"use more photos, or pass --intrinsics")
        if not 20 <= fov <= 130:
            warnings.append(f"calibrated field of view {fov:.0f} degrees is unusual for a "
                            f"phone camera: check the photos or pass --intrinsics")
    return warnings


def _rectify(p: Photo, config: RectifyConfig, warnings: list[str]) -> None:
    """Rectify one posed photo into ``p.image``, or set its reason (crop outside the photo,
    over-exposed); a clipped but kept highlight adds a warning."""
    img = read_photo(p.path)                                           # [3, H, W]
    if p.rotated:
        img = np.ascontiguousarray(np.rot90(img, k=-1, axes=(1, 2)))
    rect, outside = rectify_photo(img, p.intr, p.pose, config)
    p.saturated = saturated_fraction(rect)
    if outside > 0:
        p.reason = (f"{100 * outside:.1f}% of the crop lies outside the photo")
    elif p.saturated > config.max_saturated:
        p.reason = (f"over-exposed: {100 * p.saturated:.1f}% of the crop is clipped "
                    f"(saturated flash; limit {100 * config.max_saturated:.0f}%)")
    else:
        p.image = rect
        if p.saturated > min(config.warn_saturated, config.max_saturated):
            # a clipped highlight is data: the image model clamps at 1 as the camera does,
            # and near-normal views of glossy samples carry the specular lobe
            warnings.append(f"{p.path.name}: {100 * p.saturated:.1f}% of the crop is "
                            f"clipped (kept: the fit models the clipping; leave it out "
                            f"with --max-saturated {p.saturated * 0.99:.3g} if the "
                            f"highlight looks blown out)")


def _photo_reports(photos: list[Photo], config: RectifyConfig
                   ) -> tuple[list[np.ndarray], list[np.ndarray], list[PhotoReport]]:
    """A report per photo, and the camera and flash positions of the used ones, in order."""
    offset = np.asarray(config.flash_offset, np.float64)
    cams, lights, reports = [], [], []
    idx = 0
    for p in photos:
        common = dict(file=p.path.name, width=p.width, height=p.height, bits=p.bits,
                      rotated=p.rotated, markers=tuple(int(i) for i in p.det.ids),
                      dropped_markers=tuple(p.det.dropped),
                      blur=_num(p.blur), blur_mm=_num(p.blur_mm), saturated=p.saturated)
        if p.pose is not None:
            cam = camera_position(p.pose, config.depth)
            light = light_position(p.pose, offset_to_cv(offset, p.rotated), config.depth)
            common.update(reprojection_px=p.pose.rms_px, max_reprojection_px=p.pose.max_px,
                          camera_pos=tuple(map(float, cam)), light_pos=tuple(map(float, light)),
                          distance_cm=float(np.linalg.norm(cam)))
        if p.reason:
            reports.append(PhotoReport(status="left_out", reason=p.reason, **common))
            log.info("%s left out: %s", p.path.name, p.reason)
        else:
            reports.append(PhotoReport(status="used", index=idx, **common))
            cams.append(cam)
            lights.append(light)
            idx += 1
    return cams, lights, reports


def _frame_warnings(reports: list[PhotoReport], config: RectifyConfig) -> list[str]:
    """Warnings on the frame's settings: camera distances no phone capture has (a ``--size``
    in the wrong unit), a crop that reaches into the tags."""
    warnings = []
    dist = np.median([r.distance_cm for r in reports if r.status == "used"])
    lo, hi = PLAUSIBLE_DISTANCE_CM
    if not lo <= dist <= hi:
        warnings.append(f"median camera distance {dist:.1f} cm is outside {lo:g}-{hi:g} cm, "
                        f"implausible for a phone flash capture: is --size ({config.size:g}) "
                        f"the frame side in cm?")
    if config.crop > markers.INNER_EDGE:
        warnings.append(f"--crop {config.crop:g} reaches into the tags (inner edge at "
                        f"{markers.INNER_EDGE:.3f})")
    return warnings


def _num(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _no_usable(photos: list[Photo]):
    reasons = "; ".join(f"{p.path.name}: {p.reason}" for p in photos[:6])
    more = f"; ... ({len(photos) - 6} more)" if len(photos) > 6 else ""
    raise MarkerError(f"no usable photo among {len(photos)}: {reasons}{more}")
