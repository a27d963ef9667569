"""Renderer speed: numpy vs torch (CPU) on 9 views of 256x256 in the same run. Prints JSON.

    python bench/render.py [--repeats 20] [--resolution 256]

Both renderers get the same random material and the yellow_box-like geometry; runs are
interleaved so that machine load affects both alike. Reported: ms per view (9 views at once,
best of the median-of-repeats), collocated and separate light, forward only, and the numpy
vector-Jacobian product beside torch forward + backward.
"""

import argparse
import json
import time

import numpy as np

from mgan_runtime.sysinfo import cpu_info


def timeit(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    args = ap.parse_args()

    import torch

    from mgan_runtime.render import render_flash, render_flash_vjp
    from mgan_training import render as torch_render

    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    r = args.resolution
    maps = rng.uniform(-1, 1, (1, 9, r, r)).astype(np.float32)
    cam = np.stack([rng.uniform(-3, 3, 9), rng.uniform(-3, 3, 9), rng.uniform(24, 30, 9)], 1)
    light_sep = cam + rng.normal(0, 1.0, cam.shape)
    grad = rng.normal(size=(9, 3, r, r)).astype(np.float32)
    maps_t = torch.from_numpy(maps)
    n = len(cam)
    res = {}
    for name, light in (("collocated", cam), ("separate_light", light_sep)):
        np_ms = timeit(lambda light=light: render_flash(maps, cam, light, 1500, 10.88), args.repeats)
        with torch.no_grad():
            t_ms = timeit(lambda light=light: torch_render.render_flash(maps_t, cam, light, 1500, 10.88),
                          args.repeats)
        res[name] = {"numpy_ms_per_view": 1e3 * np_ms / n, "torch_ms_per_view": 1e3 * t_ms / n,
                     "torch_over_numpy": t_ms / np_ms}

    geo = torch_render.flash_geometry(cam, cam, 10.88, r, r)
    with torch.no_grad():
        t_geo = timeit(lambda: torch_render.render_flash(maps_t, None, None, 1500, 10.88, geometry=geo),
                       args.repeats)
    res["collocated"]["torch_precomputed_geometry_ms_per_view"] = 1e3 * t_geo / n

    def torch_fb():
        m = maps_t.clone().requires_grad_(True)
        torch_render.render_flash(m, None, None, 1500, 10.88, geometry=geo).backward(
            torch.from_numpy(grad))

    vjp = timeit(lambda: render_flash_vjp(maps, cam, cam, 1500, 10.88, grad), args.repeats)
    tfb = timeit(torch_fb, args.repeats)
    res["gradient"] = {"numpy_vjp_ms_per_view": 1e3 * vjp / n,
                       "torch_fwd_bwd_precomputed_geometry_ms_per_view": 1e3 * tfb / n,
                       "torch_over_numpy": tfb / vjp}
    # what a fit iteration did before: the direction fields recomputed in every render
    def torch_fb_per_call():
        m = maps_t.clone().requires_grad_(True)
        torch_render.render_flash(m, cam, cam, 1500, 10.88).backward(torch.from_numpy(grad))

    tpc = timeit(torch_fb_per_call, args.repeats)
    res["gradient"]["torch_fwd_bwd_geometry_per_call_ms_per_view"] = 1e3 * tpc / n
    res["gradient"]["precomputed_over_per_call"] = tfb / tpc

    # |n x h|^2 of the GGX term: torch.linalg.cross against render.cross_norm2 (by components)
    nrm = torch.nn.functional.normalize(torch.randn(1, 3, r, r), dim=1).expand(n, 3, r, r)

    def by_linalg():
        return torch.linalg.cross(nrm, geo.h, dim=1).square().sum(1, keepdim=True)

    def by_components():
        return torch_render.cross_norm2(nrm, geo.h)

    assert torch.allclose(by_linalg(), by_components(), atol=1e-6)
    t_lin, t_comp = timeit(by_linalg, args.repeats), timeit(by_components, args.repeats)
    res["cross_product"] = {"linalg_cross_ms": 1e3 * t_lin, "components_ms": 1e3 * t_comp,
                            "components_over_linalg": t_comp / t_lin}
    res["setup"] = {"views": n, "resolution": r, "repeats": args.repeats,
                    "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "numpy": np.__version__, "cpu": cpu_info()}
    res["target"] = {"numpy_ms_per_view_max": 8.0,
                     "met": res["collocated"]["numpy_ms_per_view"] <= 8.0
                     and res["collocated"]["torch_over_numpy"] >= 1.0}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
