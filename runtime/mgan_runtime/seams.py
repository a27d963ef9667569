"""Seams: how visibly a map set steps where it repeats, and a blend that makes it tile.

**The measure** (:func:`seam_scores`). Repeating a map set puts its last column next to its
first and its last row above its first. For one direction, the *line steps* are the mean
absolute differences between neighbouring columns (or rows), over the rows and the map's
channels: ``W - 1`` interior steps and one *wrap* step (last column to first). The seam score
of that direction is the wrap step divided by a high quantile (:data:`SEAM_QUANTILE`) of the
interior steps: about 1 or less where the wrap is as smooth as the inside, several times that
for a crop of a photo. A high quantile rather than the mean keeps structured materials fair:
a grout line or a plank edge that happens to lie on the wrap makes a step as large as the
largest interior ones, not an outlier. The steps are taken at three scales along the lines
(:data:`SEAM_SCALES`: the image as it is and box-averaged over 4 and 16 pixels along them)
and the largest ratio counts: averaging along a line keeps the mismatch of two unrelated lines
(a crop's wrap) but shrinks the fine grain that makes neighbouring lines differ too, so a cut
through stone or rust shows where single-pixel steps would drown it (measured on the CC0
materials, docs/benchmarks.md). The score of a map is the larger of its two directions;
steps are compared with no less than :data:`CONSTANT_STEP` (half an 8-bit level), and a map
whose interior and wrap steps are all below it (a constant map, or nearly) has no score
(None).

It is computed per map (albedo, normal x and y, roughness, specular; encoded values) and on
the render under a head-on flash (:func:`head_on_render`), the picture a user sees.

**The blend** (:func:`make_tileable`) is a gradient-domain one: the periodic map set whose
finite differences are closest (least squares) to those of the input, with the wrap's
differences replaced by the mean of the interior differences beside it. It is solved exactly
by FFT (the periodic Laplacian is diagonal there), on all nine channels at once, so the maps
move together; the normal's z follows from its x and y as everywhere else. The change is a
smooth field that is largest at the borders and falls off inward: it is the periodic
component of Moisan's periodic-plus-smooth decomposition, with the wrap given the inside's
slope instead of none. A smooth field cannot match fine detail that runs across the wrap (the
grain of brushed metal, planks), so what is left of the wrap's step is then spread over a band
of ``side / 16`` lines beside it, a ramp per line (:func:`close_wrap`). High-frequency detail
is never blurred (no pixel is averaged with another), which a cross-fade or a cut between
shifted copies would do or need care to avoid. A frame (edge rows and columns unlike the
inside, as a zero-padded generator makes them) is not removed: its steps count as the inside's
slope, so it stays, spread; it has to be fixed where it is made
(:func:`mgan_training.networks.set_wrap`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.ndimage import uniform_filter1d

from .errors import MapsError
from .maps import (
    ALBEDO,
    FULL_RANGE,
    GAMMA,
    MAP_NAMES,
    NORMAL,
    ROUGHNESS,
    SPECULAR,
    check_maps,
    clamp,
)
from .render import render_flash

SEAM_QUANTILE = 0.99    # the interior steps' quantile that the wrap step is compared with
SEAM_SCALES = (1, 4, 16)  # px: box averages along the lines before the steps are taken
CONSTANT_STEP = 1 / 255  # encoded units: half an 8-bit level; steps below it do not show
TILEABLE_SCORE = 1.2    # at most this on every map: the set tiles without a visible seam
WRAP_ZONE = 2           # lines on each side of the wrap that a closed seam must leave smooth too
MAP_SLICES = {"albedo": ALBEDO, "normal": NORMAL, "roughness": ROUGHNESS, "specular": SPECULAR}
HEAD_ON_DISTANCE = 1000.0  # cm: a distant flash, so that every pixel is lit and seen alike
HEAD_ON_SIZE = 6.848       # cm: material width of the head-on render (the default capture's)
HEAD_ON_POWER = 1500.0 * (HEAD_ON_DISTANCE / 16.0) ** 2   # a phone flash's light at 16 cm


def line_steps(image: np.ndarray, axis: int, along: int = 1) -> tuple[np.ndarray, float]:
    """The interior line steps and the wrap step of ``image`` ``[C, H, W]`` along ``axis``
    (-1: between columns, -2: between rows): mean absolute differences over the other two
    axes, after a box average of ``along`` pixels along the lines (periodic)."""
    x = np.asarray(image, np.float64)
    if along > 1:
        x = uniform_filter1d(x, along, axis=-2 if axis % 3 == 2 else -1, mode="wrap")
    d = np.abs(np.diff(x, axis=axis))
    other = tuple(a for a in (0, 1, 2) if a != axis % 3)
    interior = d.mean(axis=other)
    first = np.take(x, 0, axis=axis)
    last = np.take(x, -1, axis=axis)
    return interior, float(np.abs(first - last).mean())


def zone_score(image: np.ndarray, lines: int = WRAP_ZONE) -> float | None:
    """The largest step of ``image`` ``[C, H, W]`` among the wrap and the ``lines`` lines on
    each side of it, over the :data:`SEAM_QUANTILE` quantile of the other lines' steps, at
    the scales and in both directions of :func:`seam_score`; None where all are below
    :data:`CONSTANT_STEP`. A wrap made smooth by moving its step a line or two inward (pixels
    at the border pulled toward each other, away from their neighbours) scores as the seam it
    still is; the seam score, which looks at the wrap alone, does not see it."""
    image = np.asarray(image)
    image = image[None] if image.ndim == 2 else image
    if image.ndim != 3 or min(image.shape[1:]) < 2 * lines + 3:
        raise ValueError(f"zone_score needs an image [C, H, W] of at least "
                         f"{2 * lines + 3}x{2 * lines + 3}, found {image.shape}")
    ratios = []
    for axis in (-1, -2):
        for along in SEAM_SCALES:
            interior, wrap = line_steps(image, axis, along)
            near = np.concatenate([interior[:lines], interior[len(interior) - lines:], [wrap]])
            q = float(np.quantile(interior[lines:len(interior) - lines], SEAM_QUANTILE))
            if q >= CONSTANT_STEP or near.max() >= CONSTANT_STEP:
                ratios.append(float(near.max()) / max(q, CONSTANT_STEP))
    return max(ratios) if ratios else None


def seam_score(image: np.ndarray) -> dict:
    """``{"x", "y", "score"}`` of one image ``[C, H, W]`` (module docstring): the wrap step
    over the :data:`SEAM_QUANTILE` quantile of the interior steps, per direction ("x": last
    column to first), and the larger of the two; None where the image is (nearly) constant
    along that direction."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[None]
    if image.ndim != 3 or min(image.shape[1:]) < 3:
        raise ValueError(f"seam_score needs an image [C, H, W] of at least 3x3, found "
                         f"{image.shape}")
    out: dict = {}
    for name, axis in (("x", -1), ("y", -2)):
        ratios = []
        for along in SEAM_SCALES:
            interior, wrap = line_steps(image, axis, along)
            q = float(np.quantile(interior, SEAM_QUANTILE))
            if q >= CONSTANT_STEP or wrap >= CONSTANT_STEP:
                ratios.append(wrap / max(q, CONSTANT_STEP))
        out[name] = max(ratios) if ratios else None
    scored = [v for v in (out["x"], out["y"]) if v is not None]
    out["score"] = max(scored) if scored else None
    return out


def head_on_render(maps: np.ndarray, image_size: float = HEAD_ON_SIZE) -> np.ndarray:
    """The maps ``[9, H, W]`` rendered under a distant head-on flash (camera and light on the
    axis, :data:`HEAD_ON_DISTANCE` away, as bright as a phone flash at 16 cm): ``[3, H, W]`` in
    gamma space, not clipped at 1 (a glossy metal's highlight covers every pixel here). A near
    flash would light the left and right edges from opposite sides, so their shading would
    differ for any tilted normal and the wrap would look like a seam."""
    pos = np.array([[0.0, 0.0, HEAD_ON_DISTANCE]])
    linear = render_flash(maps, pos, pos, HEAD_ON_POWER, image_size, linear=True)[0]
    return np.maximum(linear, 1e-6) ** (1.0 / GAMMA)


def _one_material(maps: np.ndarray, what: str) -> np.ndarray:
    """``maps`` ``[9, H, W]`` or ``[1, 9, H, W]`` as ``[9, H, W]`` (checked)."""
    maps = check_maps(maps)
    if maps.ndim == 4:
        if maps.shape[0] != 1:
            raise MapsError(f"{what}: one material at a time, found {maps.shape[0]}")
        maps = maps[0]
    return maps


def seam_scores(maps: np.ndarray, *, render: bool = True) -> dict:
    """The seam measure of a map set ``[9, H, W]`` (or ``[1, 9, H, W]``): ``{"albedo", "normal", "roughness",
    "specular", "render"}`` each ``{"x", "y", "score"}`` (:func:`seam_score`; "render": the
    head-on flash render, left out with ``render=False``), plus ``"max"``, the largest score of
    the four maps (None if all are constant), and ``"tileable"``: whether it is at most
    :data:`TILEABLE_SCORE` (None where there is no score)."""
    maps = _one_material(maps, "seam_scores")
    out = {name: seam_score(maps[MAP_SLICES[name]]) for name in MAP_NAMES}
    if render:
        out["render"] = seam_score(head_on_render(maps))
    scores = [out[n]["score"] for n in MAP_NAMES if out[n]["score"] is not None]
    out["max"] = max(scores) if scores else None
    out["tileable"] = None if out["max"] is None else bool(out["max"] <= TILEABLE_SCORE)
    out["quantile"] = SEAM_QUANTILE
    return out


def tiled(image: np.ndarray, repeats: int = 2) -> np.ndarray:
    """``image`` ``[C, H, W]`` repeated ``repeats`` x ``repeats``."""
    return np.tile(image, (1, repeats, repeats))


def tiled_thumbnail(maps: np.ndarray) -> tuple[np.ndarray, str]:
    """The head-on render of ``maps`` ``[9, H, W]`` repeated 2x2 at the maps' own size
    (``[3, H, W]`` in [0, 1]) and its caption with the maps' seam score."""
    image = tiled(np.clip(head_on_render(maps), 0.0, 1.0))[:, ::2, ::2]
    score = seam_scores(maps, render=False)["max"]
    return image, "2x2 repeat" + ("" if score is None else f", seam {score:.2f}")


def _periodic_solve(gx: np.ndarray, gy: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """The periodic image ``[C, H, W]`` whose forward differences (with wrap) best match
    ``gx`` (along columns) and ``gy`` (along rows) in least squares, with the given channel
    means."""
    c, h, w = gx.shape
    div = (gx - np.roll(gx, 1, axis=-1)) + (gy - np.roll(gy, 1, axis=-2))
    ky = 2.0 - 2.0 * np.cos(2.0 * np.pi * np.fft.fftfreq(h))
    kx = 2.0 - 2.0 * np.cos(2.0 * np.pi * np.fft.rfftfreq(w))
    lam = ky[:, None] + kx[None, :]
    lam[0, 0] = 1.0
    spec = np.fft.rfft2(div) / -lam
    spec[:, 0, 0] = mean * (h * w)
    return np.fft.irfft2(spec, s=(h, w))


def gradient_blend(maps: np.ndarray) -> np.ndarray:
    """The periodic map set ``[9, H, W]`` (float64, not clamped) whose forward differences
    are closest in least squares to those of ``maps``, with each wrap's difference replaced by
    the mean of the two beside it, and with the same channel means (module docstring)."""
    x = np.asarray(maps, np.float64)
    gx = np.roll(x, -1, axis=-1) - x
    gy = np.roll(x, -1, axis=-2) - x
    gx[..., -1] = 0.5 * (gx[..., 0] + gx[..., -2])         # the wrap: the inside's slope
    gy[..., -1, :] = 0.5 * (gy[..., 0, :] + gy[..., -2, :])
    return _periodic_solve(gx, gy, x.mean(axis=(1, 2)))


def close_wrap(image: np.ndarray, axis: int, band: int) -> None:
    """Spread what is left of the wrap's step along ``axis`` (-1: columns, -2: rows) over the
    ``band`` lines on each side of it, in place: a ramp per line that falls from half the
    residual at the wrap to nothing ``band`` lines in, so the wrap steps by the mean slope
    beside it."""
    x = np.moveaxis(image, axis, -1)
    target = 0.5 * ((x[..., 1] - x[..., 0]) + (x[..., -1] - x[..., -2]))
    residual = (x[..., 0] - x[..., -1]) - target
    ramp = 0.5 * (1.0 - (np.arange(band) + 0.5) / band)
    x[..., :band] -= residual[..., None] * ramp
    x[..., -band:] += residual[..., None] * ramp[::-1]


def _unit_disc_and_range(out: np.ndarray) -> np.ndarray:
    """float32 maps in [-1, 1] with the normal's x and y inside the unit disc."""
    xy = out[NORMAL]
    r = np.sqrt((xy ** 2).sum(axis=0))
    over = r > 0.999
    xy[:, over] *= 0.999 / r[over]
    return clamp(out.astype(np.float32), FULL_RANGE)


class ClosedSeams(NamedTuple):
    """What :func:`close_seams` did."""

    maps: np.ndarray             # [9, H, W]
    band: int                    # lines ramped on each side of each wrap (0: none)
    score_before: float | None   # seam_scores(...)["max"] of the input (None: constant)
    score_after: float | None    # the same of ``maps``
    zone_after: float | None = None  # the largest zone_score of ``maps``' four maps


def max_seam_score(maps: np.ndarray) -> float | None:
    """The largest seam score of the four maps of ``maps`` ``[9, H, W]`` (no render)."""
    return seam_scores(maps, render=False)["max"]


def max_zone_score(maps: np.ndarray) -> float | None:
    """The largest :func:`zone_score` of the four maps of ``maps`` ``[9, H, W]`` (None for
    maps too small to have lines beside the wrap and others)."""
    if min(np.shape(maps)[-2:]) < 2 * WRAP_ZONE + 3:
        return None
    scores = [zone_score(maps[sl]) for sl in MAP_SLICES.values()]
    scores = [v for v in scores if v is not None]
    return max(scores) if scores else None


def tile_score(maps: np.ndarray) -> float:
    """The larger of :func:`max_seam_score` and :func:`max_zone_score` of ``maps`` (0 where
    neither has one): at most :data:`TILEABLE_SCORE`, the set tiles."""
    return max(max_seam_score(maps) or 0.0, max_zone_score(maps) or 0.0)


def _only_the_band(maps: np.ndarray, closed: np.ndarray, band: int) -> np.ndarray:
    """float32 ``maps`` with the ``band`` lines along each edge taken from ``closed``: the
    lines inside are the input's as they are, even where they lie outside the unit disc or
    [-1, 1] (a generator's raw output), which only the band is brought into."""
    out = np.array(maps, np.float32)
    for edge in (slice(0, band), slice(-band, None)):
        out[:, edge, :] = closed[:, edge, :]
        out[:, :, edge] = closed[:, :, edge]
    return out


def close_seams(maps: np.ndarray) -> ClosedSeams:
    """The least change that makes nearly tileable maps tile. Maps that tile already (every
    seam and zone score at most :data:`TILEABLE_SCORE`) come back as they are (band 0); else
    :func:`close_wrap` on both axes with the smallest band, 2 lines and doubling up to
    ``side / 16``, that brings every map to the limit both at the wrap and in the lines
    beside it (:func:`zone_score`: a narrow ramp over a large step leaves steps in the band
    that show); where no band does, the one with the lowest of the larger of the two. Only
    the band's lines change (the normal's x and y brought inside the unit disc and every
    channel into [-1, 1] there); the lines inside are returned as they came. For
    maps made through a generator with circular padding and then refined per pixel, whose
    wrap the refinement moved: a wide blend would move the edges' pixels away from what the
    photos showed there."""
    maps = _one_material(maps, "close_seams")
    before, zone = max_seam_score(maps), max_zone_score(maps)
    if max(before or 0.0, zone or 0.0) <= TILEABLE_SCORE:
        return ClosedSeams(maps, 0, before, before, zone)
    band, top, best = 2, max(2, min(maps.shape[1:]) // 16), None
    while band <= top:
        out = maps.astype(np.float64)
        for axis in (-1, -2):
            close_wrap(out, axis, band)
        out = _only_the_band(maps, _unit_disc_and_range(out), band)
        cand = ClosedSeams(out, band, before, max_seam_score(out), max_zone_score(out))
        worst = max(cand.score_after or 0.0, cand.zone_after or 0.0)
        if worst <= TILEABLE_SCORE:
            return cand
        if best is None or worst < best[0]:
            best = (worst, cand)
        band *= 2
    return best[1]


def make_tileable(maps: np.ndarray) -> np.ndarray:
    """The tileable map set nearest to ``maps`` ``[9, H, W]`` (module docstring): the
    gradient-domain blend (:func:`gradient_blend`), then what the blend leaves of the fine
    detail's step at each wrap spread over a band of ``side / 16`` lines (at least 2) beside it
    (:func:`close_wrap`); float32 ``[9, H, W]`` in [-1, 1], the normal's x and y kept inside
    the unit disc; ``[1, 9, H, W]`` gives ``[9, H, W]`` too."""
    maps = _one_material(maps, "make_tileable")
    if min(maps.shape[1:]) < 8:
        raise ValueError(f"make_tileable needs maps of at least 8x8, found {maps.shape[1:]}")
    out = gradient_blend(maps)
    for axis in (-1, -2):
        close_wrap(out, axis, max(2, out.shape[axis] // 16))
    return _unit_disc_and_range(out)
