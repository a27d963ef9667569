"""Labelled pictures of a fit: axis ticks, a loss plot with axes, tiles with captions.

Images are float32 ``[3, H, W]`` in [0, 1] (RGB), as everywhere in the runtime; text is drawn
with OpenCV's Hershey font (``cv2.putText``). The tick helpers are shared with the HTML
viewer's SVG loss curve (:mod:`mgan_runtime.viewer`), so that both show the same axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from .fileio import resize
from .maps import MAP_NAMES

FONT_SCALE_PER_PX = 1 / 30.0   # Hershey simplex is about 30 px tall at scale 1
INK = (0.0, 0.0, 0.0)
HELD_OUT_COLOR = (0.85, 0.1, 0.1)


def finite_positive(values: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """``(index, value)`` of the entries that are finite numbers > 0 (log-plottable)."""
    idx, out = [], []
    for i, v in enumerate(values):
        if v is not None and isinstance(v, (int, float, np.floating, np.integer)) \
                and math.isfinite(float(v)) and float(v) > 0:
            idx.append(i)
            out.append(float(v))
    return np.asarray(idx, np.float64), np.asarray(out, np.float64)


def linear_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """About ``target`` round ticks (1, 2, 5 x 10^k steps) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / max(target, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks, t = [], first
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 12))
        t += step
    return ticks


def log_ticks(lo: float, hi: float) -> list[float]:
    """Ticks of a log axis over [lo, hi] (> 0): decades, or 1-2-5 steps (or finer) when the
    range spans less than about two decades, so that there are always at least two."""
    if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi < lo:
        lo, hi = hi, lo
    a, b = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    for mantissas in ((1,), (1, 2, 5), (1, 1.5, 2, 3, 5, 7), tuple(range(1, 10))):
        ticks = [m * 10.0 ** e for e in range(a, b + 1) for m in mantissas]
        ticks = [t for t in ticks if lo * (1 - 1e-9) <= t <= hi * (1 + 1e-9)]
        if len(ticks) >= 2:
            return ticks[:: max(1, len(ticks) // 8)]
    return [t for t in linear_ticks(lo, hi, 4) if t > 0]    # a narrow range: linear steps


def tick_label(v: float) -> str:
    """Short tick text: 0.001, 0.02, 1e-05, 250, 2k."""
    if v == 0:
        return "0"
    if abs(v) >= 1000 and float(v).is_integer():
        return f"{v / 1000:g}k"
    if abs(v) < 1e-3:
        return f"{v:.0e}".replace("e-0", "e-")
    return f"{v:g}"


def _put(img, text, org, px, color=INK, thickness=1):
    cv2.putText(img, text, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX,
                px * FONT_SCALE_PER_PX, tuple(int(255 * c) for c in color[::-1]), thickness,
                cv2.LINE_AA)


def _text_width(text, px, thickness=1) -> int:
    (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, px * FONT_SCALE_PER_PX,
                                thickness)
    return w


def _to_chw(bgr: np.ndarray) -> np.ndarray:
    return np.transpose(bgr[:, :, ::-1], (2, 0, 1)).astype(np.float32) / 255.0


def _to_bgr(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(
        np.round(np.clip(np.transpose(img, (1, 2, 0)), 0, 1) * 255).astype(np.uint8)[:, :, ::-1])


def loss_plot(values: Sequence, size: tuple[int, int], title: str = "pixel loss",
              xlabel: str = "iteration") -> np.ndarray:
    """A log-scale loss curve with axes, tick labels and a title: float32 ``[3, H, W]``.

    Args:
        values: loss per iteration (``None``, NaN and values <= 0 are left out).
        size: ``(H, W)`` of the picture in pixels.
    """
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    px = max(9.0, min(h, w) / 17.0)                       # text height in pixels
    it, v = finite_positive(values)
    yticks, lo, hi = [], 0.0, 1.0
    if len(v) >= 2:
        lv = np.log10(v)
        lo, hi = float(lv.min()), float(lv.max())
        if hi - lo < 1e-6:
            lo, hi = lo - 0.05, hi + 0.05
        pad = 0.04 * (hi - lo)
        lo, hi = lo - pad, hi + pad
        yticks = log_ticks(10 ** lo, 10 ** hi)
    widest = max([_text_width(tick_label(t), px * 0.8) for t in yticks] + [px])
    left, right = int(widest + px * 0.9), int(px * 0.8)
    top, bottom = int(px * 2.0), int(px * 3.2)
    x0, x1, y0, y1 = left, w - right, top, h - bottom      # plot box (y0 top)
    _put(img, title, (x0, px * 1.3), px)
    if len(v) >= 2 and x1 - x0 > 10 and y1 - y0 > 10:
        n_it = max(float(it[-1]), 1.0)

        def X(i):
            return x0 + (x1 - x0) * i / n_it

        def Y(lval):
            return y1 - (y1 - y0) * (lval - lo) / (hi - lo)

        grid = (225, 225, 225)
        for t in yticks:
            y = int(round(Y(math.log10(t))))
            cv2.line(img, (x0, y), (x1, y), grid, 1)
            cv2.line(img, (x0 - 4, y), (x0, y), (0, 0, 0), 1)
            label = tick_label(t)
            _put(img, label, (x0 - 6 - _text_width(label, px * 0.8), y + px * 0.3), px * 0.8)
        for t in linear_ticks(0, n_it, 4):
            x = int(round(X(t)))
            cv2.line(img, (x, y1), (x, y1 + 4), (0, 0, 0), 1)
            label = tick_label(t)
            _put(img, label, (x - _text_width(label, px * 0.8) / 2, y1 + px * 1.3), px * 0.8)
        pts = np.stack([X(it), Y(lv)], 1)
        cv2.polylines(img, [np.round(pts).astype(np.int32)[:, None]], False, (200, 60, 40),
                      max(1, int(px / 8)), cv2.LINE_AA)
        _put(img, f"last {v[-1]:.3g}", (x1 - _text_width(f"last {v[-1]:.3g}", px * 0.8),
                                        y0 + px), px * 0.8)
    else:
        _put(img, "no loss recorded", (x0, (y0 + y1) / 2), px)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    _put(img, xlabel, ((x0 + x1) / 2 - _text_width(xlabel, px * 0.8) / 2, h - px * 0.5),
         px * 0.8)
    return _to_chw(img)


def caption_strip(texts: Sequence[str], widths: Sequence[int], height: int, pad: int,
                  colors: Sequence | None = None) -> np.ndarray:
    """One line of captions, one per tile of the given widths, on white: ``[3, h, W]``."""
    total = sum(widths) + pad * (len(widths) - 1)
    img = np.full((height, total, 3), 255, np.uint8)
    px = height * 0.62
    x = 0
    for k, (text, w) in enumerate(zip(texts, widths)):
        color = colors[k] if colors is not None else INK
        size = px
        while size > 6 and _text_width(text, size) > w - 4:
            size *= 0.9
        _put(img, text, (x + 2, height * 0.75), size, color)
        x += w + pad
    return _to_chw(img)


def tag(img: np.ndarray, text: str, color=HELD_OUT_COLOR) -> np.ndarray:
    """``img`` with ``text`` in a filled box in its top-left corner and a frame (the label is
    in the picture, the colour only repeats it)."""
    bgr = _to_bgr(img)
    h, w = bgr.shape[:2]
    px = max(9.0, h / 14.0)
    tw = _text_width(text, px, 2)
    c = tuple(int(255 * v) for v in color[::-1])
    bw = max(2, h // 96)
    cv2.rectangle(bgr, (0, 0), (w - 1, h - 1), c, bw)
    cv2.rectangle(bgr, (0, 0), (int(tw + px * 0.6), int(px * 1.5)), c, -1)
    _put(bgr, text, (px * 0.3, px * 1.15), px, (1.0, 1.0, 1.0), 2)
    return _to_chw(bgr)


def labelled_grid(rows: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str],
                  captions: Sequence[Sequence[str] | None], pad: int = 4,
                  caption_colors: Sequence[Sequence | None] | None = None) -> np.ndarray:
    """Rows of equal-size tiles with a row name on the left and an optional caption line
    above each row: float32 ``[3, H, W]`` on white."""
    h, w = rows[0][0].shape[1:]
    ncol = max(len(r) for r in rows)
    cap_h = max(12, h // 9)
    px = cap_h * 0.62
    label_w = int(max(_text_width(t, px) for t in row_labels) + px) if row_labels else 0
    width = label_w + ncol * (w + pad) - pad
    blocks = []
    for k, row in enumerate(rows):
        cap = captions[k] if k < len(captions) else None
        if cap:
            strip = caption_strip(list(cap), [w] * len(cap), cap_h, pad,
                                  caption_colors[k] if caption_colors else None)
            line = np.ones((3, cap_h, width), np.float32)
            line[:, :, label_w:label_w + strip.shape[2]] = strip
            blocks.append(line)
        body = np.ones((3, h, width), np.float32)
        for j, tile in enumerate(row):
            if tile.shape[1:] != (h, w):
                tile = resize(tile, (h, w))
            x = label_w + j * (w + pad)
            body[:, :, x:x + w] = tile
        if row_labels:
            bgr = _to_bgr(body[:, :, :label_w]) if label_w else None
            if bgr is not None:
                _put(bgr, row_labels[k], (px * 0.3, h / 2 + px * 0.35), px)
                body[:, :, :label_w] = _to_chw(bgr)
        blocks.append(body)
        blocks.append(np.ones((3, pad, width), np.float32))
    return np.concatenate(blocks[:-1], axis=1)


MAP_CAPTIONS = {
    "albedo": "diffuse albedo (gamma 2.2)",
    "normal": "normal ((n+1)/2, +Y up)",
    "roughness": "roughness (gamma 2.2)",
    "specular": "specular F0 (gamma 2.2)",
}


def fit_summary(map_images: dict, photos: np.ndarray, renders: np.ndarray,
                held: Sequence[bool], loss: Sequence, names: Sequence[str] | None = None,
                per_row: int = 9, extra: tuple[np.ndarray, str] | None = None) -> np.ndarray:
    """The labelled ``summary.png`` of a fit: named maps and the loss plot with axes, then rows
    ``photos`` / ``renders`` of every view, view names above, held-out views tagged
    "held out" (text in the picture) and framed.

    Args:
        map_images: the four display images of :func:`mgan_runtime.mapio.maps_to_images`.
        photos, renders: ``[N, 3, R, R]`` in [0, 1].
        held: per view, whether it was held out.
        loss: loss per iteration.
        names: per view name (default 00, 01, ...).
        extra: one more tile after the loss plot in the maps row, with its caption (a fit
            shows its material repeated 2x2 there, :func:`mgan_runtime.seams.tiled_thumbnail`).
    """
    r = photos.shape[-1]
    names = list(names) if names is not None else [f"{i:02d}" for i in range(len(photos))]
    keys = MAP_NAMES
    rows = [[map_images[k] for k in keys] + [loss_plot(loss, (r, r))]]
    labels = ["maps"]
    captions: list = [[MAP_CAPTIONS[k] for k in keys] + ["loss (log scale)"]]
    if extra is not None:
        rows[0].append(extra[0])
        captions[0].append(extra[1])
    colors: list = [None]
    for i in range(0, len(photos), per_row):
        sl = slice(i, i + per_row)
        tags = [f"view {n}" + (" (held out)" if h else "") for n, h in zip(names[sl], held[sl])]
        rows.append(list(photos[sl]))
        labels.append("photos")
        captions.append(tags)
        colors.append([HELD_OUT_COLOR if h else INK for h in held[sl]])
        rows.append([tag(x, "held out") if h else x for x, h in zip(renders[sl], held[sl])])
        labels.append("renders")
        captions.append(None)
        colors.append(None)
    return labelled_grid(rows, labels, captions, caption_colors=colors)
