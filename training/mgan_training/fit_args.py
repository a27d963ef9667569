"""mgan-fit's command line: its parser and the checks of the arguments before anything runs."""

from __future__ import annotations

import math

from mgan_runtime.cliutil import ArgParser
from mgan_runtime.errors import MganError
from mgan_runtime.maps import CLAMP_PRESETS, Clamps

from .fit.config import (
    LATENT_ITERATIONS,
    PIXEL_ITERATIONS,
    REFINE_COVERAGE_GROUPS,
    REFINE_COVERAGE_SIGMA,
    REFINE_COVERAGE_WEIGHT,
    REFINE_ITERATIONS,
    REFINE_PRIOR_MAPS,
    REFINE_PRIOR_WEIGHT,
    REFINE_SEAM_CANDIDATES,
    REFINE_SEAM_WEIGHT,
    map_factors,
)
from .fit.inputs import DEFAULT_MODEL

PROG = "mgan-fit"


def build_parser() -> ArgParser:
    p = ArgParser(prog=PROG, description="Fit SVBRDF maps to flash photos through the MaterialGAN "
                "generator (or per pixel), write latent, maps, renders and a report.")
    p.add_argument("captures", nargs="*", metavar="CAPTURE",
                   help="capture folders (or their JSON), or parent folders of captures")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per capture)")
    p.add_argument("--model", help=f"checkpoint file or folder (default {DEFAULT_MODEL}/)")
    g = p.add_argument_group("views")
    g.add_argument("--views", help="views to fit, e.g. 0-6 (default: all not held out)")
    g.add_argument("--holdout", help="views only evaluated, e.g. 7,8")
    g.add_argument("--resolution", type=int, help="working resolution (default: the model's; "
                   "256 with --prior none)")
    g = p.add_argument_group("optimization")
    g.add_argument("--prior", choices=("gan", "none"), default="gan",
                   help="gan: optimize the latent (default); none: the maps per pixel")
    g.add_argument("--iters", type=int, help=f"iterations (default {LATENT_ITERATIONS} of the "
                   f"latent fit; {PIXEL_ITERATIONS} with --prior none; the paper's latent fit: "
                   f"2000)")
    g.add_argument("--strategy", type=int, choices=(1, 2, 3), default=3,
                   help="1: W+ only; 2: W+ and noise jointly; 3: alternate 10/10 (default)")
    g.add_argument("--optimizer", choices=("adam", "sign"), default="adam",
                   help="adam: persistent Adam (default); sign: the authors' re-created Adam")
    g.add_argument("--lr", type=float, help="learning rate (default 0.02; 0.01 per pixel)")
    g.add_argument("--init", choices=("auto", "mean", "low_roughness"), default="auto",
                   help="start: both and keep the better (default), or one of them")
    g.add_argument("--select-iters", type=int, default=80,
                   help="warm-up iterations of the two starts (default 80)")
    g.add_argument("--init-maps", metavar="MAPS", help="start from these maps (any load_maps "
                   "input; '{capture}' is replaced by the capture name): embedded first")
    g.add_argument("--embed", metavar="MAPS", help="only embed MAPS into W, W+ and W+N and "
                   "report the map RMSE of each")
    g.add_argument("--embed-iters", type=int, default=300,
                   help="iterations per latent space of the embedding (default 300)")
    _add_refinement_args(g)
    g.add_argument("--coverage", type=float, default=0.0, metavar="W",
                   help="latent fit: weight of the same highlight-coverage prior on the "
                   "generator's maps (default 0: off)")
    g.add_argument("--noise-reg", type=float, default=0.0, metavar="W",
                   help="latent fit: weight of the noise inputs' regularization (StyleGAN2's "
                   "projector: their correlation between neighbouring pixels at every scale), "
                   "which keeps the noise from drawing shapes that only the fitted views "
                   "explain (default 0: off; 1e-4 left the held-out error of three real "
                   "captures unchanged at 300 iterations, docs/benchmarks.md)")
    g.add_argument("--out-res", type=int, choices=(512, 1024),
                   help="continue per-pixel refinement at 512 (and 1024) from upsampled maps")
    g.add_argument("--out-res-iters", type=int, default=20,
                   help="refinement iterations per doubling of --out-res (default 20)")
    g.add_argument("--tileable", action="store_true",
                   help="maps that tile: the latent fit through the generator with circular "
                   "padding (its latent.npz decodes through a bundle's tileable synthesis "
                   "graph), and the wrap the refinement moved closed with the least change; "
                   "report.json's seams says how well they tile (held-out error against the "
                   "plain fit with the default model: 1.00x-1.02x on 9 real captures and on "
                   "the bundled example, docs/benchmarks.md)")
    g = p.add_argument_group("loss")
    g.add_argument("--vgg", help="VGG-19 weights (vgg19-dcbb9e9d.pth or vgg_conv.pt; default "
                   "$MGAN_VGG, then torch hub's cache; without: a weight-free fallback). 'none' "
                   "(or MGAN_VGG=none): the weight-free loss even where a file is found, many "
                   "times faster on a CPU without native bf16")
    g.add_argument("--feature-views", type=int, default=0, metavar="K",
                   help="opt-in cheaper schedule of the latent fit: the feature loss on K views "
                   "per iteration, in turn (the pixel loss stays on every view); default 0: "
                   "every view, the exact loss. 2 or 3 kept the held-out error within 1 %% of "
                   "the exact loss's on 4 held-out materials (docs/benchmarks.md)")
    g.add_argument("--vgg-pool", choices=("max", "avg"), default="max", help="VGG pooling")
    g.add_argument("--pixel-weight", type=float, default=1.0, help="lambda1 (default 1)")
    g.add_argument("--feature-weight", type=float,
                   help="lambda2 (default per feature source; 0 turns the feature loss off)")
    g.add_argument("--clamps", choices=sorted(CLAMP_PRESETS), default="paper",
                   help="value ranges (paper: roughness [-0.3, 1]; new: [-0.5, 0.5])")
    g.add_argument("--roughness-clamp", metavar="LO,HI", help="roughness range, overrides --clamps")
    g = p.add_argument_group("run")
    g.add_argument("--device", default="auto", help="auto (default), cpu or cuda[:N]")
    g.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="bf16 copies of generator and VGG (auto: bf16 only on hardware with "
                   "native bf16 and where a short measurement in this process finds it faster; "
                   "the choice and its reason are logged and go into report.json)")
    g.add_argument("--no-channels-last", dest="channels_last", action="store_false",
                   help="NCHW networks instead of channels_last copies (slower on CPU)")
    g.add_argument("--threads", default="auto",
                   help="CPU threads of torch; auto (default): the cores not busy now, measured "
                   "over 0.3 s (on a shared CPU, threads waiting on each other were measured "
                   "3-5x slower than one thread)")
    g.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    g.add_argument("--save-every", type=int, default=100,
                   help="save the best latent every N iterations (default 100)")
    g.add_argument("--resume", action="store_true", help="continue the fits found in OUT (refused "
                   "when they were made with another model, views or loss settings)")
    g.add_argument("--force", action="store_true", help="replace earlier mgan-fit results found "
                   "in OUT (never a capture or a folder mgan-fit did not write)")
    g.add_argument("-q", "--quiet", action="store_true", help="only errors")
    g.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    return p


def _add_refinement_args(g) -> None:
    """The per-pixel refinement after a latent fit: its length, its priors and their weights."""
    g.add_argument("--refine", type=int, metavar="N",
                   help=f"per-pixel post-refinement iterations after the fit (default "
                   f"{REFINE_ITERATIONS} after a latent fit; 0: none; with --prior none, default 0)")
    g.add_argument("--refine-prior", type=float, default=REFINE_PRIOR_WEIGHT, metavar="W",
                   help=f"refinement: weight of the pull toward the latent's maps (default "
                   f"{REFINE_PRIOR_WEIGHT:g}; 0 with --refine-coverage 0: the plain refinement, "
                   f"which on real photos overfits the fitted views)")
    g.add_argument("--refine-prior-maps", default=",".join(f"{v:g}" for v in REFINE_PRIOR_MAPS),
                   metavar="A,N,R,S",
                   help="refinement: that pull's factor per map, albedo, normal, roughness, "
                   "specular (default 1,1,1,1; 100,0,100,100 with --refine-coverage 0 refines "
                   "the normal map alone)")
    g.add_argument("--refine-coverage", type=float, default=REFINE_COVERAGE_WEIGHT, metavar="W",
                   help=f"refinement: weight of the pull of roughness and specular albedo, where "
                   f"no fitted photo had a highlight, toward those of the pixels that had one "
                   f"(default {REFINE_COVERAGE_WEIGHT:g})")
    g.add_argument("--no-refine-select", dest="refine_select", action="store_false",
                   help="refinement: always use the weights above (default: hold back the last "
                   "fitted view, refine on the others with these weights and with none, and keep "
                   "the weights that render the held-back view better; needs 3 fitted views)")
    g.add_argument("--refine-sigma", type=float, default=REFINE_COVERAGE_SIGMA, metavar="RAD",
                   help=f"refinement and --coverage: half-vector angle in radians within which a "
                   f"view sees a pixel's highlight (default {REFINE_COVERAGE_SIGMA:g})")
    g.add_argument("--refine-groups", type=int, default=REFINE_COVERAGE_GROUPS, metavar="K",
                   help="refinement: take the coverage prior's target per group of pixels of "
                   "like albedo (K groups by k-means of the latent's albedo; default "
                   f"{REFINE_COVERAGE_GROUPS}: one target for the whole sample)")
    g.add_argument("--refine-seam", type=float, metavar="W",
                   help=f"refinement: weight of the steps across the wrap (last column to first, "
                   f"last row to first), which keeps the refined maps tiling (default "
                   f"{REFINE_SEAM_WEIGHT:g}; --tileable without it refines with each of "
                   f"{', '.join(f'{w:g}' for w in REFINE_SEAM_CANDIDATES)}, closes the wrap and "
                   f"keeps the result that tiles and renders the fitted views best)")


def clamps_of(args) -> Clamps:
    c = CLAMP_PRESETS[args.clamps]
    if args.roughness_clamp:
        try:
            lo, hi = (float(v) for v in args.roughness_clamp.split(","))
        except ValueError:
            raise MganError(f"--roughness-clamp: expected LO,HI such as -0.3,1, found "
                            f"{args.roughness_clamp!r}") from None
        if not (-1 <= lo < hi <= 1):
            raise MganError(f"--roughness-clamp: need -1 <= LO < HI <= 1, found {lo}, {hi}")
        c = Clamps(c.albedo, c.normal, (lo, hi), c.specular)
    return c


def parse_prior_maps(text) -> tuple[float, float, float, float]:
    """``--refine-prior-maps A,N,R,S``: four finite factors >= 0."""
    try:
        w = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        w = text
    return map_factors("--refine-prior-maps", w)


def check_args(args) -> None:
    if args.iters is None:
        args.iters = LATENT_ITERATIONS if args.prior == "gan" else PIXEL_ITERATIONS
    if args.iters < 1:
        raise MganError(f"--iters must be >= 1, found {args.iters}")
    if args.refine is None:
        args.refine = REFINE_ITERATIONS if args.prior == "gan" else 0
    for name in ("refine", "out_res_iters", "embed_iters", "refine_groups"):
        if getattr(args, name) < 0:
            raise MganError(f"--{name.replace('_', '-')} must be >= 0")
    if args.refine_seam is not None and not (math.isfinite(args.refine_seam)
                                             and args.refine_seam >= 0):
        raise MganError(f"--refine-seam must be a finite number >= 0, found {args.refine_seam}")
    args.refine_prior_maps = parse_prior_maps(args.refine_prior_maps)
    for name in ("refine_prior", "refine_coverage", "refine_sigma", "coverage",
                 "noise_reg"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0) or (name == "refine_sigma" and v == 0):
            raise MganError(f"--{name.replace('_', '-')} must be a finite number "
                            f"{'> 0' if name == 'refine_sigma' else '>= 0'}, found {v}")
    if args.save_every < 1:
        raise MganError("--save-every must be >= 1")
    if args.feature_views < 0:
        raise MganError(f"--feature-views must be >= 0, found {args.feature_views}")
    if args.select_iters < 1:
        raise MganError("--select-iters must be >= 1")
    if args.lr is not None and not args.lr > 0:
        raise MganError(f"--lr must be > 0, found {args.lr}")
    if args.resume and args.force:
        raise MganError("give --resume or --force, not both")
    for name in ("pixel_weight", "feature_weight"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise MganError(f"--{name.replace('_', '-')} must be a finite number >= 0, found {v}")
    if args.pixel_weight == 0 and args.feature_weight == 0:
        raise MganError("--pixel-weight 0 and --feature-weight 0 leave nothing to optimize")
    if args.embed and args.captures:
        raise MganError("--embed takes maps, not captures: leave the captures out")
    if not args.embed and not args.captures:
        raise MganError("give one or more capture folders (or --embed MAPS)")
    if args.resolution is not None and (args.resolution < 16 or args.resolution % 16):
        raise MganError(f"--resolution must be a multiple of 16, found {args.resolution}")
