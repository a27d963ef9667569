"""Benchmark of ``mgan-capture`` on 12-megapixel photos: seconds per photo on this CPU.

Synthesizes ``--photos`` raw flash photos (4000 x 3000 JPEG by default) of a rendered
material in the printed frame through a distorted pinhole camera, then runs the raw-photo
pipeline and splits its time into the per-photo read + marker detection + blur check, the
calibration and pose share, and the per-photo re-read + rectification + checks. Prints JSON.

    python bench/capture.py [--photos 5] [--width 4000 --height 3000] [--resolution 1024]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mgan_runtime.sysinfo import cpu_info


def _material(rng: np.random.Generator, res: int) -> np.ndarray:
    import cv2
    maps = np.empty((1, 9, res, res), np.float32)
    for c in range(9):
        noise = rng.normal(size=(12, 12)).astype(np.float32)
        maps[0, c] = cv2.resize(noise, (res, res), interpolation=cv2.INTER_CUBIC)
    maps[0, 0:3] = -0.1 + 0.2 * maps[0, 0:3]
    maps[0, 3:5] *= 0.15
    maps[0, 5] = 0.6 + 0.1 * maps[0, 5]
    maps[0, 6:9] = -0.5 + 0.1 * maps[0, 6:9]
    return np.clip(maps, -1, 1)


def main(argv=None) -> int:
    import cv2

    from mgan_runtime import rectify as rectify_pkg
    from mgan_runtime.render import render_flash

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=5)
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    size, depth, W, H = 10.0, 0.1, args.width, args.height
    f = 0.78 * W                                   # a 65 degree horizontal field of view
    K = ((f, 0.0, (W - 1) / 2), (0.0, f, (H - 1) / 2), (0.0, 0.0, 1.0))
    intr = rectify_pkg.Intrinsics(K, (-0.08, 0.04, 0.0, 0.0, 0.0), W, H)
    extent, mres = 9.0, 512
    maps = _material(rng, mres)
    t_synth = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mgan-bench-capture-") as tmp:
        raw = Path(tmp)
        truth = []
        for k in range(args.photos):
            a = 2 * np.pi * k / max(args.photos, 1)
            r = 0.0 if k == 0 else 4.0
            cam = np.array([r * np.cos(a), r * np.sin(a), 16.0 + rng.uniform(-1, 1)])
            pose = rectify_pkg.look_at(cam, (rng.uniform(-.3, .3), rng.uniform(-.3, .3), 0),
                              rng.uniform(-8, 8))
            c = cam + [0, 0, depth]
            truth.append(c)
            mat = render_flash(maps, c[None], c[None], 1500.0, extent)[0]
            photo = rectify_pkg.simulate_photo(intr, pose, size, depth, mat, extent, supersample=1)
            hwc = np.transpose(photo, (1, 2, 0))[:, :, ::-1]
            hwc = np.clip(hwc * 255 + rng.normal(0, 2.0, hwc.shape) + 0.5, 0, 255)
            ok, buf = cv2.imencode(".jpg", hwc.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 92])
            (raw / f"IMG_{k:04d}.jpg").write_bytes(buf.tobytes())
        t_synth = time.perf_counter() - t_synth

        files = rectify_pkg.list_photos(raw)
        config = rectify_pkg.RectifyConfig(size=size, depth=depth, resolution=args.resolution)
        t0 = time.perf_counter()
        result = rectify_pkg.process_raw_photos(files, config)
        t_total = time.perf_counter() - t0
        n = len(files)
        used = len(result.report.used)
        sec = dict(result.report.seconds)
        dists = [np.linalg.norm(p.camera_pos) for p in result.report.used]
        errors = [np.linalg.norm(np.subtract(p.camera_pos, truth[files.index(raw / p.file)]))
                  / np.linalg.norm(truth[files.index(raw / p.file)])
                  for p in result.report.used]

    out = {
        "benchmark": "mgan-capture raw photos -> capture",
        "photo_size": [W, H],
        "megapixels": round(W * H / 1e6, 2),
        "photos": n,
        "used": used,
        "resolution": args.resolution,
        "seconds_per_photo": {
            "read_detect_blur": round(sec["detect"] / n, 3),
            "calibration_and_pose_share": round(sec["calibrate"] / n, 3),
            "read_rectify_check": round(sec["rectify"] / used, 3),
            "total": round(t_total / n, 3),
        },
        "seconds_total": round(t_total, 3),
        "synthesis_seconds": round(t_synth, 2),
        "calibration_rms_px": result.report.calibration_rms_px,
        "median_camera_distance_cm": round(float(np.median(dists)), 3),
        "max_camera_position_error_percent": round(100 * float(np.max(errors)), 3),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "cpu": cpu_info(),
        "python": sys.version.split()[0],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
