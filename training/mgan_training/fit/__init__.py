"""Fitting a material to flash photos: GAN latent optimization (the paper) and its baselines.

**One capture, the whole way** (:func:`fit_capture`, what ``mgan-fit`` runs for each capture):
the embedding of given start maps, the latent fit (or the per-pixel one), the post-refinement
and its choice, the higher resolutions and the evaluation at the fitted and held-out views,
set by :class:`FitOptions` and returned as a :class:`FitReport`; nothing is written::

    from mgan_training.fit import FitOptions, fit_capture
    report = fit_capture("examples/metalplates006", "models/default",
                         FitOptions(views=range(7), holdout=(7, 8)))
    report.metrics["holdout"]["mean_rmse"], report.maps     # [9, 256, 256]

**Latent fit** (:func:`fit_latent`, reference section 4). The variables are W+ ``[S, num_ws,
w_dim]`` and the ``num_layers`` noise maps ``[S, 1, r, r]`` of a frozen generator; the maps
``G.synthesis(W+, noise)`` are clamped (:class:`mgan_runtime.maps.Clamps`, roughness clamp
configurable) and rendered by the torch flash renderer at the capture's views, and the loss is

    L = lambda1 · mean((R - T)²) + lambda2 · L_feat,
    L_feat = sum_l w_l² · sum((phi_l(R) - phi_l(T))²) / sum_l numel(phi_l(T)),

the pixel MSE in gamma space over views, channels and pixels plus the paper's feature loss
(mean over the concatenation of ``w_l · phi_l`` for the four layers relu1_1, relu1_2, relu3_2,
relu4_2 of :mod:`mgan_training.vgg`, or its weight-free fallback). The target features are
computed once. The layer weights depend on the phase: ``[1, 1, 4, 8] / 14`` while W+ is
optimized, ``[8, 8, 2, 1] / 19`` while the noise is, ``[1, 1, 1, 1] / 8`` when both are.

Strategies (which variables an iteration updates): 1 = W+ only (the noise stays at its start),
2 = W+ and noise together, 3 (default) = alternately ``latent_steps`` iterations of W+ and
``noise_steps`` of noise (iteration ``i`` updates W+ iff ``i mod (nL + nN) < nL``).

Optimizers: ``"adam"`` (default) is one persistent ``torch.optim.Adam`` with a W+ group and a
noise group; ``"sign"`` reproduces the authors' code, which builds a new Adam at every
iteration: every update is Adam's first step, ``-lr · g / (|g| + eps)``, an elementwise sign
step of size lr (:class:`SignAdam`, reference section 4.1). lr is 0.02 as in the paper.

Starts (reference sections 1.5 and 4.3): the mean latent (``w_avg`` in every row, zero noise)
and the low-roughness latent. With ``init="auto"`` both are optimized together as a batch of
two latents for ``select_iterations`` iterations (Adam and the sign step are elementwise, so
this is exactly two independent runs). On a CUDA device they are one batch of two latents (one
generator, render and VGG pass for both); on the CPU, and when a batch runs out of memory, they
are evaluated one after the other inside each iteration, with the same result and one
optimizer step (on a CPU that is faster than a batch of two). The start whose pixel loss,
averaged over the last ``select_window`` iterations, is lower is kept and continues with its
optimizer state: the authors compared one noisy last-iteration value and threw the warm-up away
(reference section 8, item 8). The warm-up counts towards ``iterations``.

The result is the best latent seen (lowest pixel MSE, which unlike the total loss does not
change its weights between phases). A callback sees every iteration and may stop the run; an
abort flag stops it too; a non-finite loss stops it with the best latent kept. A
:class:`FitState` snapshot (numpy only) lets a run continue where it stopped.

**Embedding** (:func:`embed_maps`): fits the latent to known maps (map-space MSE on the four
encoded map images), in W (one w for all rows), then W+ from the W solution, then W+ and noise
(W+N) from the W+ solution: the paper's Figure 6 comparison, and the start of a fit from given
maps ("Ours+" with a feed-forward prediction).

**Per-pixel** (:func:`fit_pixels`): the maps themselves are the variables (persistent Adam,
lr 0.01, projected back into the clamps after every step). From a random start it is the
classic per-pixel baseline (same loss as the latent fit, joint layer weights); from the latent
fit's maps with the pixel loss only it is the paper's post-refinement, and after
:func:`upsample_maps` the newer code's refinement at 512 and 1024.

Precision: ``precision="bf16"`` runs the generator and the feature network in bfloat16, on
bf16 copies of their weights (the caller's modules are not changed); W+, noise, the optimizer
state, the renderer and the pixel loss stay float32, and the feature differences are summed in
float32. bf16 weights are used rather than autocast, which re-casts every weight at every
call; ``channels_last=True`` (the default) runs both networks on channels_last copies
(``bench/fit_speed.py`` compares the layouts). The generator copy evaluates one start with
fewer passes over its activations (``layers.ModulatedConv._frozen_single``), and the VGG
feature terms are computed inside their layers (:func:`feature_distances`); both are the same
arithmetic as the general code up to rounding (``bench/fit_paths.py`` times them against it).
"""

from __future__ import annotations

from mgan_runtime.errors import MganError, ModelError  # noqa: F401
from mgan_runtime.maps import MAP_NAMES  # noqa: F401

from ..device import (  # noqa: F401
    BF16_MIN_RESOLUTION,
    BF16_MIN_SPEEDUP,
    PRECISIONS,
    choose_precision,
    cpu_has_fast_bf16,
    log_precision,
    model_copy,
    precision_dtype,
    resolve_device,
    resolve_precision,
)
from ..latents import LatentCode, low_roughness_maps, mean_latent, mean_w  # noqa: F401
from .config import (  # noqa: F401
    INITS,
    LATENT_ITERATIONS,
    LATENT_SPACES,
    OPTIMIZERS,
    PIXEL_ITERATIONS,
    REFINE_COVERAGE_GROUPS,
    REFINE_COVERAGE_SIGMA,
    REFINE_COVERAGE_WEIGHT,
    REFINE_ITERATIONS,
    REFINE_PRIOR_MAPS,
    REFINE_PRIOR_WEIGHT,
    REFINE_SEAM_CANDIDATES,
    REFINE_SEAM_WEIGHT,
    REFINE_SELECT_DIVISOR,
    STRATEGIES,
    Callback,
    EmbedConfig,
    EmbedResult,
    FitConfig,
    FitResult,
    FitState,
    PixelFitConfig,
    PixelFitResult,
    Views,
    refine_config,
)
from .embed import (  # noqa: F401
    embed_maps,
)
from .engine import (  # noqa: F401
    decode_latent,
)
from .latent_fit import (  # noqa: F401
    check_latent_fits,
    fit_latent,
    initial_latents,
    latent_from_numpy,
    precision_probe,
)
from .loss import (  # noqa: F401
    FitLoss,
    albedo_groups,
    coverage_prior,
    feature_distances,
    highlight_coverage,
    image_loss,
    map_images,
    map_rmse,
    noise_regularization,
    render_views,
    squared_distance,
    upsample_maps,
)
from .optim import (  # noqa: F401
    SignAdam,
    choose_start,
    layer_weights_of,
    make_optimizer,
    phase_of,
    smoothed,
)
from .pipeline import (  # noqa: F401
    FitOptions,
    FitReport,
    fit_capture,
    load_fit_model,
)
from .pixels import (  # noqa: F401
    choose_refinement,
    fit_pixels,
    pixel_start,
    plain_refinement,
    select_refinement,
)
