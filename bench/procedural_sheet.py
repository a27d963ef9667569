"""Contact sheet of the procedural families, and their synthesis speed. Prints JSON.

    python bench/procedural_sheet.py OUT.png [--samples 3] [--size 256] [--tile 128]
                                             [--seed 0] [--timing-runs 10]

One row per family; each sample shows [albedo | normal | roughness | specular | flash render],
the render with the numpy renderer, camera and collocated flash at (0, 0, 16) cm, material
10 cm wide, light power 1500. The JSON gives, per family, the median and maximum wall time
and the median CPU time to synthesize one material at ``--size`` (ms), measured on seeds other
than the sheet's, and the machine's load average (the timings are only comparable at a low
load).
"""

import argparse
import json
import os
import platform
import time

import cv2
import numpy as np

from mgan_runtime.sysinfo import cpu_info


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="PNG path of the contact sheet")
    ap.add_argument("--samples", type=int, default=3, help="materials per family")
    ap.add_argument("--size", type=int, default=256, help="synthesis resolution (px)")
    ap.add_argument("--tile", type=int, default=128, help="side of each panel on the sheet")
    ap.add_argument("--seed", type=int, default=0, help="first seed of the sheet")
    ap.add_argument("--timing-runs", type=int, default=10, help="materials timed per family")
    ap.add_argument("--families", nargs="*", default=None, help="subset of families")
    args = ap.parse_args()

    from mgan_runtime.fileio import write_image
    from mgan_runtime.mapio import maps_to_images
    from mgan_runtime.render import render_flash
    from mgan_training.procedural import FAMILIES, synthesize_material

    families = tuple(args.families) if args.families else FAMILIES
    cam = np.array([[0.0, 0.0, 16.0]])
    t = args.tile
    label_w = 130
    rows = []
    for fi, fam in enumerate(families):
        panels = []
        for k in range(args.samples):
            rng = np.random.default_rng([args.seed, fi, k])
            mat = synthesize_material(fam, args.size, rng)
            imgs = maps_to_images(mat.maps)
            render = render_flash(mat.maps[None], cam, cam, 1500.0, 10.0)[0]
            for img in (imgs["albedo"], imgs["normal"], imgs["roughness"], imgs["specular"],
                        render):
                hwc = np.transpose(img, (1, 2, 0))
                panels.append(cv2.resize(hwc, (t, t), interpolation=cv2.INTER_AREA))
            panels.append(np.ones((t, 4, 3), np.float32))           # gap between samples
        row = np.concatenate(panels, axis=1)
        label = np.full((t, label_w, 3), 255, np.uint8)
        cv2.putText(label, fam, (4, t // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        rows.append(np.concatenate([label.astype(np.float32) / 255.0, row], axis=1))
        rows.append(np.ones((4, rows[-1].shape[1], 3), np.float32))
    sheet = np.concatenate(rows, axis=0)
    write_image(args.out, np.transpose(sheet, (2, 0, 1)))

    timing = {}
    for fi, fam in enumerate(families):
        rng = np.random.default_rng([args.seed, fi, 10**6])
        synthesize_material(fam, args.size, rng)                     # warm-up
        ts, cpu = [], []
        for k in range(args.timing_runs):
            rng = np.random.default_rng([args.seed, fi, 10**6 + 1 + k])
            t0, c0 = time.perf_counter(), time.process_time()
            synthesize_material(fam, args.size, rng)
            ts.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        timing[fam] = {"median_ms": round(float(np.median(ts)), 2),
                       "max_ms": round(float(np.max(ts)), 2),
                       "median_cpu_ms": round(float(np.median(cpu)), 2)}
    print(json.dumps({"sheet": str(args.out), "size": args.size,
                      "panels": ["albedo", "normal", "roughness", "specular", "flash render"],
                      "machine": platform.processor() or platform.machine(), "cpu": cpu_info(),
                      "load_average_1min": round(os.getloadavg()[0], 2),
                      "ms_per_material": timing}, indent=2))


if __name__ == "__main__":
    main()
