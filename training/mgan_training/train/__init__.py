"""StyleGAN2 training of the SVBRDF generator, as the MaterialGAN paper used it.

Losses (Karras et al. 2020, "Analyzing and improving the image quality of StyleGAN"):

* G: non-saturating logistic loss ``softplus(-D(G(z)))``;
* D: logistic loss ``softplus(D(G(z))) + softplus(-D(x))``;
* lazy R1 on reals every ``r1_interval`` steps: ``gamma/2 · |∇ₓD(x)|²``, scaled by the interval;
* lazy path-length regularization every ``pl_interval`` steps on ``batch / pl_batch_shrink``
  samples: ``pl_weight · (|Jᵀy| - a)²`` with ``y ~ N(0, 1/(H·W))``, ``|Jᵀy|`` the per-sample
  norm of the gradient of ``sum(G(w)·y)`` with respect to W+ (squared sum over w_dim, mean over
  rows, square root) and ``a`` its running mean (decay ``pl_decay``), scaled by the interval;
* style mixing: each sample takes, with probability ``style_mixing_prob``, the W+ rows from a
  random crossover row on from a second latent;
* Adam(0, 0.99) with the lazy-regularization correction of the paper (lr and betas raised to
  ``interval / (interval + 1)``); an EMA copy ``G_ema`` with a half-life of ``ema_kimg``
  thousand images (optionally ramped up over the first images as in StyleGAN2-ADA).

Every random draw of a step comes from a generator seeded with ``(seed, rank, step, phase)``
and every training image from ``(seed, global image index)``: the state needed for an exact
resume is the step counter, the optimizer states, the networks and the path-length mean, all
of which are in the checkpoint (its ``training_state`` entry). A resumed run with the same
batch and world size continues bit for bit on the CPU.

Distributed training (``torchrun``): every rank holds a full copy of the networks, computes
its share of the batch and all-reduces the gradients (one flat buffer per phase) before each
optimizer step, as StyleGAN2-ADA does; the path-length mean and ``w_avg`` are updated from
all-reduced batch means so that the ranks stay identical. Only rank 0 writes files.

Outputs in the run folder: ``training_options.json``, ``stats.jsonl`` (one JSON line per
tick), ``reals.png`` and ``samples-{kimg:06d}.png`` (maps and flash renders of fixed latents),
``network-snapshot-{kimg:06d}.pt`` (``{kimg:06d}.{rest:03d}`` between whole kimg: see
:func:`kimg_tag`) and ``latest.pt`` (written atomically). At the end the
checkpoint also holds the two initial latents of the paper (:func:`compute_initial_latents`).
"""

from __future__ import annotations

from ..device import PRECISIONS  # noqa: F401
from ..latents import compute_initial_latents, embed_latent, low_roughness_maps, mean_latent  # noqa: F401
from .config import (  # noqa: F401
    CONFIGS,
    TRAINING_STATE_VERSION,
    TrainConfig,
)
from .dataset import (  # noqa: F401
    batch_iterator,
    dataset_name,
    open_dataset,
)
from .distributed import (  # noqa: F401
    DistInfo,
    check_consistency,
    init_distributed,
    module_fingerprint,
)
from .loop import (  # noqa: F401
    Trainer,
    TrainResult,
)
from .losses import (  # noqa: F401
    d_loss_logistic,
    ema_beta,
    ema_update,
    g_loss_nonsat,
    lazy_adam_params,
    mixing_cutoffs,
    path_length_penalty,
    path_lengths,
    r1_penalty,
    style_mix,
    torch_rng,
)
from .outputs import (  # noqa: F401
    SAMPLE_IMAGE_SIZE,
    SAMPLE_LIGHT_POWER,
    SAMPLE_VIEWS,
    kimg_tag,
    make_noise_cpu,
    map_sheet,
    snapshot_kimg,
)
