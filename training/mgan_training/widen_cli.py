"""``python -m mgan_training.widen_cli CKPT --config small-hires --out WIDE.pt``: a trained
checkpoint grown into a wider network that computes the same function.

Training a wider config from scratch throws away what a narrower model has learnt; this grows the
narrower model instead (the "function-preserving widening" of Net2Net, Chen et al. 2016), so
that training goes on from the same maps with more channels to spend. Every tensor keeps its
trained values in its leading slice; the new output channels of a layer get fresh random weights
(seeded) and the old outputs read nothing of the new input channels (those weights are zero), so
the new channels start with no effect on the generator's maps or the discriminator's score and
training gives them one. Equalized learning rate scales a weight by ``1/sqrt(fan_in)`` at run
time, so where a layer's inputs grow its trained weights are multiplied by
``sqrt(new fan_in / old fan_in)`` (a no-op for the demodulated convolutions, exact for ToRGB,
the discriminator and dense layers). Only the channel counts may differ (``fmaps_base``,
``fmaps_max``), and not the discriminator's at 4x4, whose minibatch-std feature averages over
all channels. G, G_ema, D and their Adam moments are grown alike (the new
entries' first moments zero, their second moments the mean of the tensor's old ones); counters,
the path-length mean, the padding and the initial latents are kept. The written checkpoint is
checked: its G_ema and D must reproduce the old ones' outputs.

Resume it with ``mgan-train --resume WIDE.pt`` (a checkpoint outside a run folder starts a new
run from its weights and counters). Bad input prints one line ``PROG: error: ...`` and exits 2;
nothing is written then.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli, setup_logging
from mgan_runtime.errors import MganError

from .checkpoint import generator_from_checkpoint, load_checkpoint, write_checkpoint
from .discriminator import Discriminator
from .networks import DiscriminatorConfig, Generator, GeneratorConfig
from .train.config import CONFIGS

PROG = "python -m mgan_training.widen_cli"
CHECK_TOL = 1e-4           # largest |difference| of the grown networks' outputs accepted


# tensors whose dim 1 is a channel axis of values, not the input channels of a layer
_VALUE_TENSORS = ("synthesis.const",)


def _grow(old: torch.Tensor, fresh: torch.Tensor, name: str) -> tuple[torch.Tensor, float]:
    """``old`` grown to the shape of ``fresh``: ``(tensor, rescale of the old weights)``."""
    if old.shape == fresh.shape:
        return old.clone(), 1.0
    if old.ndim != fresh.ndim or any(a > b for a, b in zip(old.shape, fresh.shape)):
        raise MganError(f"{name}: {list(old.shape)} cannot grow into {list(fresh.shape)}")
    out = fresh.clone()
    if old.ndim == 1 or name in _VALUE_TENSORS:   # biases, the constant input: new entries
        out[tuple(slice(0, n) for n in old.shape)] = old   # as initialized
        return out, 1.0
    o, i = old.shape[:2]
    c = math.sqrt(fresh.shape[1] / i)     # equalized lr: gain 1/sqrt(fan_in) at run time
    out[:o, i:] = 0                       # the old outputs do not read the new inputs
    out[:o, :i] = old * c
    return out, c


def grow_state(old: Mapping[str, torch.Tensor], fresh: Mapping[str, torch.Tensor]
               ) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """A state dict grown to ``fresh``'s shapes, and the rescale of each tensor's old part."""
    if set(old) != set(fresh):
        diff = sorted(set(old) ^ set(fresh))
        raise MganError(f"the networks differ in more than their widths ({', '.join(diff[:3])})")
    out, scale = {}, {}
    for k, f in fresh.items():
        out[k], scale[k] = _grow(old[k], f, k)
    return out, scale


def grow_adam(state: Mapping | None, names: Sequence[str], old_shapes: Mapping, fresh: Mapping,
              scale: Mapping[str, float]) -> dict | None:
    """An Adam state dict of the parameters ``names`` (in the optimizer's order) grown alike:
    the gradient of a weight stored ``c`` times larger is ``c`` times smaller."""
    if state is None:
        return None
    out = copy.deepcopy(dict(state))
    for idx, st in out["state"].items():
        name = names[int(idx)]
        if tuple(old_shapes[name]) == tuple(fresh[name].shape):
            continue
        c = scale[name]
        region = tuple(slice(0, n) for n in old_shapes[name])
        m = torch.zeros_like(fresh[name])
        m[region] = st["exp_avg"] / c
        v_old = st["exp_avg_sq"] / c ** 2
        v = torch.full_like(fresh[name], float(v_old.mean()))
        v[region] = v_old
        st["exp_avg"], st["exp_avg_sq"] = m, v
    return out


def _grow_network(state: Mapping[str, torch.Tensor], opt_state: Mapping | None,
                  fresh: torch.nn.Module) -> tuple[dict[str, torch.Tensor], dict | None]:
    """A network's state dict and its Adam state grown into the freshly built ``fresh``."""
    fresh_state = fresh.state_dict()
    grown, scale = grow_state(state, fresh_state)
    names = [n for n, _ in fresh.named_parameters()]   # the optimizer's order
    shapes = {k: v.shape for k, v in state.items()}
    return grown, grow_adam(opt_state, names, shapes, fresh_state, scale)


def _check(ck_old: Mapping, ck_new: Mapping, seed: int) -> float:
    """The largest |difference| between the old and grown G_ema maps and D scores."""
    gen = torch.Generator().manual_seed(seed)
    g_old = generator_from_checkpoint(ck_old, "G_ema").eval()
    g_new = generator_from_checkpoint(ck_new, "G_ema").eval()
    z = torch.randn(4, g_old.config.z_dim, generator=gen)
    noise = g_old.make_noise(4, "random", generator=gen)
    with torch.no_grad():
        a, b = g_old(z, noise), g_new(z, noise)
        diff = float((a - b).abs().max())
        if ck_old.get("D") is not None:
            d_old, d_new = Discriminator(ck_old["D_config"]), Discriminator(ck_new["D_config"])
            d_old.load_state_dict(ck_old["D"])
            d_new.load_state_dict(ck_new["D"])
            diff = max(diff, float((d_old(a) - d_new(a)).abs().max()))
    return diff


def widen(ck: Mapping, G_cfg: GeneratorConfig, D_cfg: DiscriminatorConfig | None,
          seed: int = 0, config_name: str | None = None) -> tuple[dict, float]:
    """A :func:`~mgan_training.checkpoint.load_checkpoint` dict grown into ``G_cfg`` / ``D_cfg``
    (the same networks but for the channel counts, each at least the old): ``(checkpoint for
    write_checkpoint, largest output difference)``."""
    old_G, old_D = ck["G_config"], ck["D_config"]
    G_cfg = dataclasses.replace(G_cfg, padding=old_G.padding)
    widths = ("fmaps_base", "fmaps_max")
    if dataclasses.replace(G_cfg, **{k: getattr(old_G, k) for k in widths}) != old_G:
        raise MganError(f"the generators differ in more than their widths ({old_G.summary()} "
                        f"against {G_cfg.summary()})")
    if old_D is not None and D_cfg is not None and ck.get("D") is not None:
        if dataclasses.replace(D_cfg, **{k: getattr(old_D, k) for k in widths}) != old_D:
            raise MganError("the discriminators differ in more than their widths")
        if D_cfg.channels(4) != old_D.channels(4):
            # the minibatch-std feature follows the 4x4 channels and averages over all of
            # them: no growing there keeps the discriminator's scores
            raise MganError(f"the discriminator's 4x4 channels would change ({old_D.channels(4)} "
                            f"-> {D_cfg.channels(4)}): its minibatch-std feature cannot keep "
                            f"its value; only the channels above 4x4 can grow")
    with torch.random.fork_rng(devices=[]):          # the caller's random state untouched
        torch.manual_seed(seed)
        G_fresh = Generator(G_cfg)
        D_fresh = Discriminator(D_cfg) if D_cfg is not None and ck.get("D") is not None else None
    out = dict(ck)
    if ck.get("G") is not None:
        out["G"], out["G_opt"] = _grow_network(ck["G"], ck.get("G_opt"), G_fresh)
    if ck.get("G_ema") is not None:
        out["G_ema"], _ = grow_state(ck["G_ema"], G_fresh.state_dict())
    if D_fresh is not None:
        out["D"], out["D_opt"] = _grow_network(ck["D"], ck.get("D_opt"), D_fresh)
    else:
        out["D"], out["D_opt"] = None, None
    out["G_config"] = G_cfg
    out["D_config"] = D_cfg if D_fresh is not None else None
    diff = _check(ck, out, seed)
    if not diff <= CHECK_TOL:
        raise MganError(f"the grown networks do not reproduce the old ones (max |difference| "
                        f"{diff:.3g} > {CHECK_TOL})")
    opts = dict(ck.get("training_options") or {})
    opts["widened_from"] = {"config": opts.get("config"), "generator": old_G.summary(),
                            "kimg": ck.get("kimg"), "seed": seed}
    if config_name is not None:
        opts["config"] = config_name
    out["training_options"] = opts
    return out, diff


def build_parser() -> ArgParser:
    p = ArgParser(prog=PROG, description="Grow a trained checkpoint into a wider config that "
                  "computes the same function, to train on from there.")
    p.add_argument("checkpoint", metavar="CKPT", help="a checkpoint of mgan-train")
    p.add_argument("--config", required=True, choices=sorted(CONFIGS),
                   help="the wider preset (its padding is the checkpoint's)")
    p.add_argument("--out", required=True, help="the checkpoint to write")
    p.add_argument("--seed", type=int, default=0, help="seed of the new channels' weights")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args

    def body() -> int:
        setup_logging(0, args.quiet)
        src, out = Path(args.checkpoint), Path(args.out)
        if out.exists() and not args.force:
            raise MganError(f"{out} exists (--force to replace it)")
        ck = load_checkpoint(src)
        G_cfg, D_cfg, _ = CONFIGS[args.config]
        wide, diff = widen(ck, G_cfg, D_cfg, args.seed, args.config)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_checkpoint(out, wide)
        if not args.quiet:
            print(f"{PROG}: {out}: {ck['G_config'].summary()} -> "
                  f"{wide['G_config'].summary()}, same outputs "
                  f"(max |difference| {diff:.2g})")
        return 0
    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
