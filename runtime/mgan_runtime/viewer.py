"""A self-contained HTML viewer of a material: ``index.html`` with live relighting.

One file, no network and no libraries (it opens from ``file://``): the maps and every image
are inlined (PNG/JPEG data URIs, the maps also as 16-bit values for the shader). The page shows

* **Live relighting** (WebGL2): the maps under a point flash with the image model of
  :func:`mgan_runtime.render.render_flash`, term for term (``viewer_shader.glsl``), drawn one
  canvas pixel per map pixel. Drag over the sample to move flash and camera; sliders for the
  distance and the exposure; diffuse only / specular only / normals / normal map on-off; the
  capture's own views as buttons, with a photo/render comparison slider. Without WebGL2 a
  message says so and the rest of the page is unchanged (it needs no script).
* the four maps with their names and colour spaces;
* every photo beside its re-render, held-out views marked (a "held out" tag, not only a
  colour), per-view RMSE and SSIM (gamma space) and their means;
* the loss curve with axes (inline SVG), and the settings and model of ``report.json``.

Hook (documented in docs/viewer.md): ``index.html#view=3`` puts camera and flash at capture view 3;
``#cam=x,y,z`` (cm) puts the collocated flash there (``light=x,y,z`` moves the light alone);
``exposure=EV``, ``mode=full|diffuse|specular|normals``, ``normalmap=0``, ``compare=0..1``,
``zoom=N``; parameters combine with ``&`` and also work after ``?``. From script:
``await mgan.ready``, ``mgan.setView(i)``, ``mgan.setFlash(x, y, z)``, ``mgan.set({...})``,
``mgan.state()``, ``mgan.pixels()`` (the canvas as a PNG data URL).

The shader renders the maps as given (values in [-1, 1]); :func:`write_viewer` applies the
caller's clamps once before embedding, so the page shows what ``render_flash(maps,
clamps=clamps)`` computes.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .capture import DEFAULT_LIGHT_POWER, Capture
from .errors import MganError
from .figures import finite_positive, linear_ticks, log_ticks, tick_label
from .fileio import encode_image, resize, write_text
from .mapio import maps_to_images
from .maps import Clamps, check_maps, clamp
from .metrics import rmse, ssim
from .render import render_flash

ASSETS = Path(__file__).resolve().parent
VIEWER_FILE = "index.html"
PHOTO_FORMAT = ".jpg"             # photos and renders: JPEG (OpenCV quality 95)
MAP_FORMAT = ".png"               # the four display maps: PNG, 8-bit
MAP_SPACES = (
    ("albedo", "diffuse albedo", "channels 0-2; gamma 2.2: pixel = linear^(1/2.2)"),
    ("normal", "normal", "channels 3-4 (z from x, y); linear: pixel = (n + 1) / 2, +X right, "
               "+Y up (OpenGL)"),
    ("roughness", "roughness", "channel 5; gamma 2.2: pixel = rho^(1/2.2), GGX alpha = rho^2"),
    ("specular", "specular albedo (F0)", "channels 6-8; gamma 2.2: pixel = F0^(1/2.2)"),
)


@dataclass
class ViewerView:
    """One view of the page: its geometry and, when known, photo, render and errors."""

    name: str
    camera_pos: Sequence[float]          # [3] cm
    light_pos: Sequence[float]           # [3] cm
    photo: np.ndarray | None = None      # [3, H, W] gamma-encoded in [0, 1]
    render: np.ndarray | None = None     # [3, H, W] gamma-encoded in [0, 1]
    role: str = "view"                   # "fitted", "held out" or "view"
    rmse: float | None = None
    ssim: float | None = None


def views_from_capture(capture: Capture, renders: np.ndarray | None = None,
                       fit_idx: Sequence[int] | None = None,
                       hold_idx: Sequence[int] = (), photos: bool = True) -> list[ViewerView]:
    """The views of a capture, with its photos (``photos``) and ``renders`` ``[N, 3, H, W]``;
    roles from ``fit_idx`` / ``hold_idx`` (views in neither are left out when ``fit_idx`` is
    given)."""
    out = []
    hold = set(hold_idx)
    for i, name in enumerate(capture.names):
        if fit_idx is not None and i not in fit_idx and i not in hold:
            continue
        role = "held out" if i in hold else ("fitted" if fit_idx is not None else "view")
        out.append(ViewerView(name, capture.camera_pos[i], capture.light_pos[i],
                              capture.images[i] if photos else None,
                              None if renders is None else renders[i], role))
    return out


# --------------------------------------------------------------------------------------------
# Encoding


def _data_uri(img: np.ndarray, ext: str) -> str:
    mime = "image/png" if ext == ".png" else "image/jpeg"
    return f"data:{mime};base64," + base64.b64encode(encode_image(img, ext)).decode("ascii")


def encode_maps(maps: np.ndarray) -> tuple[str, dict]:
    """The maps for the shader: base64 of deflate(uint16 values, low bytes then high bytes).

    Values ``t`` in [-1, 1] become ``round((t + 1) / 2 * 65535)`` (steps of 3.1e-5), laid out
    as three ``[H, W, 3]`` planes (channels 0-2, 3-5, 6-8), one RGB16UI texture each.
    """
    t = np.clip(check_maps(maps), -1.0, 1.0)
    if t.ndim == 4:
        t = t[0]
    planes = np.transpose(t.reshape(3, 3, *t.shape[1:]), (0, 2, 3, 1))   # [3, H, W, 3]
    u16 = np.round((planes.astype(np.float64) + 1.0) * 0.5 * 65535).astype("<u2")
    b = u16.reshape(-1).view(np.uint8).reshape(-1, 2)
    shuffled = np.concatenate([b[:, 0], b[:, 1]]).tobytes()
    packed = zlib.compress(shuffled, 9)
    return base64.b64encode(packed).decode("ascii"), {
        "encoding": "uint16 (t + 1) / 2 * 65535, planes [3, H, W, 3], low bytes then high",
        "compression": "deflate", "bytes": len(packed)}


def maps_as_textures(maps: np.ndarray) -> np.ndarray:
    """What the shader reads: the maps after the 16-bit round trip ``[9, H, W]`` (tests)."""
    t = np.clip(check_maps(maps), -1.0, 1.0)
    t = t[0] if t.ndim == 4 else t
    u16 = np.round((t.astype(np.float64) + 1.0) * 0.5 * 65535)
    return (u16 * (2.0 / 65535.0) - 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Static parts


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "\u2013"
    if isinstance(v, float):
        return f"{v:.{digits}f}" if math.isfinite(v) else str(v)
    return str(v)


def loss_svg(series: dict, width: int = 720, height: int = 300) -> str:
    """Loss curves (log y axis, iterations on x) as inline SVG with axes and tick labels."""
    curves = {k: finite_positive(v) for k, v in series.items() if v}
    curves = {k: c for k, c in curves.items() if len(c[1]) >= 2}
    if not curves:
        return '<p class="note">No loss was recorded.</p>'
    left, right, top, bottom = 64, 16, 14, 44
    x0, x1, y0, y1 = left, width - right, top, height - bottom
    allv = np.concatenate([c[1] for c in curves.values()])
    lo, hi = math.log10(allv.min()), math.log10(allv.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 0.05, hi + 0.05
    pad = 0.04 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    n_it = max(max(float(c[0][-1]) for c in curves.values()), 1.0)

    def X(i):
        return x0 + (x1 - x0) * i / n_it

    def Y(lv):
        return y1 - (y1 - y0) * (lv - lo) / (hi - lo)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" role="img" aria-label="loss curve">',
           '<g font-size="11" font-family="sans-serif" fill="#1d1f23">']
    for t in log_ticks(10 ** lo, 10 ** hi):
        y = Y(math.log10(t))
        out.append(f'<line x1="{x0}" y1="{y:.1f}" x2="{x1}" y2="{y:.1f}" stroke="#e3e5e9"/>'
                   f'<line x1="{x0 - 4}" y1="{y:.1f}" x2="{x0}" y2="{y:.1f}" stroke="#000"/>'
                   f'<text x="{x0 - 7}" y="{y + 4:.1f}" text-anchor="end">{tick_label(t)}</text>')
    for t in linear_ticks(0, n_it, 6):
        x = X(t)
        out.append(f'<line x1="{x:.1f}" y1="{y1}" x2="{x:.1f}" y2="{y1 + 4}" stroke="#000"/>'
                   f'<text x="{x:.1f}" y="{y1 + 17}" text-anchor="middle">{tick_label(t)}</text>')
    colors = ["#c83c28", "#2a62c9", "#2e9b57", "#8a4fbf"]
    for k, (name, (it, v)) in enumerate(curves.items()):
        pts = " ".join(f"{X(i):.1f},{Y(math.log10(x)):.1f}" for i, x in zip(it, v))
        c = colors[k % len(colors)]
        out.append(f'<polyline fill="none" stroke="{c}" stroke-width="1.5" points="{pts}"/>')
        out.append(f'<line x1="{x1 - 150}" y1="{y0 + 12 + 16 * k}" x2="{x1 - 130}" '
                   f'y2="{y0 + 12 + 16 * k}" stroke="{c}" stroke-width="2"/>'
                   f'<text x="{x1 - 124}" y="{y0 + 16 + 16 * k}">{_esc(name)} (last '
                   f'{v[-1]:.3g})</text>')
    out.append(f'<rect x="{x0}" y="{y0}" width="{x1 - x0}" height="{y1 - y0}" fill="none" '
               f'stroke="#000"/>')
    out.append(f'<text x="{(x0 + x1) / 2:.0f}" y="{height - 8}" text-anchor="middle">'
               f'iteration</text>')
    out.append(f'<text transform="translate(14 {(y0 + y1) / 2:.0f}) rotate(-90)" '
               f'text-anchor="middle">loss (log scale)</text></g></svg>')
    return "\n".join(out)


def _kv_table(title: str, d: dict) -> str:
    rows = []
    for k, v in d.items():
        if isinstance(v, (dict, list)):
            text = json.dumps(v, indent=None, default=str)
            if len(text) > 400:
                text = text[:400] + " \u2026"
            cell = f"<pre>{_esc(text)}</pre>"
        elif v is None:
            cell = "\u2013"
        else:
            cell = _esc(f"{v:.6g}" if isinstance(v, float) else v)
        rows.append(f"<tr><th>{_esc(k)}</th><td>{cell}</td></tr>")
    return (f'<table><caption style="text-align:left;font-weight:600">{_esc(title)}</caption>'
            + "".join(rows) + "</table>")


def _report_tables(report: dict | None, extra: dict) -> str:
    parts = []
    for title, d in extra.items():
        if d:
            parts.append(_kv_table(title, d))
    if report:
        for key, title in (("settings", "settings"), ("model", "model"),
                           ("features", "feature loss"), ("fit_config", "fit configuration"),
                           ("start", "start latent"), ("best", "best iterate")):
            d = report.get(key)
            if isinstance(d, dict) and d:
                parts.append(_kv_table(title, d))
        run = {k: report[k] for k in ("status", "message", "prior", "resolution", "iterations",
                                      "wall_seconds", "seconds_per_iteration", "device",
                                      "precision", "torch", "threads", "capture")
               if k in report and report[k] not in (None, "")}
        if run:
            parts.append(_kv_table("run", run))
        stages = report.get("stages")
        if stages:
            parts.append(_kv_table("stages", {s.get("stage", str(i)): {
                k: v for k, v in s.items() if k != "stage"} for i, s in enumerate(stages)}))
    return '<div class="kv">' + "".join(parts) + "</div>" if parts else \
        '<p class="note">No settings recorded.</p>'


def _views_html(views: list[ViewerView], ids: dict) -> str:
    if not views:
        return '<p class="note">No views: the live view starts with the flash above the ' \
               'centre.</p>'
    cards = []
    for k, v in enumerate(views):
        held = v.role == "held out"
        tag = '<span class="tag-held">HELD OUT</span>' if held else \
            (f'<span class="tag-fit">{_esc(v.role)}</span>' if v.role != "view" else "")
        figs = []
        if v.photo is not None:
            figs.append(f'<figure><img id="{ids[k]["photo"]}" alt="photo {_esc(v.name)}" '
                        f'src="{ids[k]["photo_uri"]}"><figcaption>photo</figcaption></figure>')
        if v.render is not None:
            figs.append(f'<figure><img alt="render {_esc(v.name)}" src="{ids[k]["render_uri"]}">'
                        f'<figcaption>re-render{" (held out: not fitted)" if held else ""}'
                        f'</figcaption></figure>')
        metrics = "" if v.rmse is None else \
            f'RMSE {_fmt(v.rmse)} \u00b7 SSIM {_fmt(v.ssim)}'
        pos = ", ".join(f"{x:.2f}" for x in v.light_pos)
        cards.append(
            f'<div class="card view{" held" if held else ""}" id="view-{k}">'
            f'<div class="head"><strong>view {_esc(v.name)} {tag}</strong>'
            f'<span class="metrics">{metrics}</span></div>'
            f'<div class="pair">{"".join(figs)}</div>'
            f'<p class="note">flash at ({pos}) cm \u00b7 <a href="#view={k}" data-view="{k}">'
            f'relight at this view</a></p></div>')
    return '<div class="views">' + "".join(cards) + "</div>"


def _means_html(views: list[ViewerView]) -> str:
    rows = []
    for role in ("fitted", "held out", "view"):
        vs = [v for v in views if v.role == role and v.rmse is not None]
        if vs:
            rows.append(f"<tr><th>{_esc(role)} ({len(vs)} view{'s' if len(vs) != 1 else ''})"
                        f"</th><td class=num>{np.mean([v.rmse for v in vs]):.4f}</td>"
                        f"<td class=num>{np.mean([v.ssim for v in vs]):.4f}</td></tr>")
    if not rows:
        return ""
    return ("<table><tr><th>mean over</th><th>RMSE</th><th>SSIM</th></tr>" + "".join(rows)
            + "</table><p class=note>RMSE and SSIM in gamma space: photo / 255 against "
            "clamp(L, 1e-6, 1)^(1/2.2).</p>")


# --------------------------------------------------------------------------------------------
# The page


def write_viewer(path: str | os.PathLike, maps: np.ndarray, *, image_size: float,
                 light_power=DEFAULT_LIGHT_POWER, views: Sequence[ViewerView] = (),
                 clamps: Clamps | None = None, title: str = "material", source: str = "",
                 report: dict | None = None, loss: dict | None = None,
                 info: dict | None = None) -> Path:
    """Write the viewer page.

    Args:
        path: the HTML file, or a folder (``index.html`` inside it).
        maps: ``[9, H, W]`` or ``[1, 9, H, W]`` in [-1, 1].
        image_size: material width, cm.
        light_power: scalar or ``[3]`` intensity per RGB channel.
        views: capture or synthetic views (:class:`ViewerView`); a view with a photo but no
            render gets one from the numpy renderer; RMSE/SSIM are filled in when missing.
        clamps: ranges applied to the maps first (as ``render_flash(..., clamps=clamps)``);
            ``None``: the maps are shown as given.
        title, source: headline and where the material came from.
        report: a ``report.json`` of ``mgan-fit`` (settings, model, loss, run).
        loss: ``{name: [value per iteration]}`` curves (default: ``report["loss"]``).
        info: more ``{table title: {key: value}}`` to show (e.g. the model of mgan-render).

    Returns:
        The path written (atomically).
    """
    t = check_maps(maps)
    t = t[0] if t.ndim == 4 else t
    if clamps is not None:
        t = clamp(t, clamps)
    t = np.clip(t, -1.0, 1.0)
    _, H, W = t.shape
    if not (image_size and image_size > 0 and math.isfinite(image_size)):
        raise MganError(f"viewer: image size must be > 0 cm, found {image_size}")
    power = np.broadcast_to(np.asarray(light_power, np.float64), (3,))
    views = list(views)
    _complete_views(views, t, power, image_size)

    if loss is None and report and isinstance(report.get("loss"), dict):
        loss = {k: v for k, v in report["loss"].items() if k in ("total", "pixel", "feature")}
    sub = [f"{W}\u00d7{H} px, {image_size:g} cm wide, flash intensity "
           f"{', '.join(f'{x:g}' for x in power)}"]
    if source:
        sub.insert(0, f"from {source}")
    if clamps is not None:
        sub.append("clamps: " + ", ".join(f"{k} [{a:g}, {b:g}]" for k, (a, b) in
                                          clamps.to_dict().items()))
    page = _page(t, views, image_size, power, title, " \u00b7 ".join(sub), report, loss, info)
    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        path = path / VIEWER_FILE
    write_text(path, page)
    return path


def _complete_views(views: list[ViewerView], t: np.ndarray, power: np.ndarray,
                    image_size: float) -> None:
    """Give each view with a photo its render (of the maps ``t`` as they are) and its RMSE and
    SSIM where they are missing; a photo of another size is resized to the render's."""
    for v in views:
        if v.photo is not None and v.render is None:
            pos = np.asarray([v.camera_pos], np.float64)
            v.render = render_flash(t, pos, np.asarray([v.light_pos], np.float64), power,
                                    image_size, clamps=None)[0]
        if v.photo is not None and v.rmse is None:
            photo = v.photo
            if photo.shape != v.render.shape:
                photo = v.photo = resize(photo, v.render.shape[1:])
            v.rmse, v.ssim = rmse(photo, v.render), ssim(photo, v.render)


def _page(t: np.ndarray, views: list[ViewerView], image_size: float, power: np.ndarray,
          title: str, subtitle: str, report: dict | None, loss: dict | None,
          info: dict | None) -> str:
    """The whole HTML page: the data of the views and maps for the script, and the sections."""
    _, H, W = t.shape
    ids = []
    data_views = []
    for k, v in enumerate(views):
        d = {"photo": f"photo-{k}",
             "photo_uri": _data_uri(v.photo, PHOTO_FORMAT) if v.photo is not None else None,
             "render_uri": _data_uri(v.render, PHOTO_FORMAT) if v.render is not None else None}
        ids.append(d)
        data_views.append({"name": v.name, "role": v.role,
                           "camera": [float(x) for x in v.camera_pos],
                           "light": [float(x) for x in v.light_pos],
                           "photo": d["photo"] if v.photo is not None else None})
    dist = float(np.mean([v.light_pos[2] for v in views])) if views else 16.0
    map_b64, map_info = encode_maps(t)
    maps_section = _maps_section(t)
    data = {"format": "mgan-viewer", "format_version": 1, "width": W, "height": H,
            "image_size": float(image_size), "light_power": [float(x) for x in power],
            "default_distance": round(dist, 3), "views": data_views, "maps": map_info}
    shader = (ASSETS / "viewer_shader.glsl").read_text()
    script = (ASSETS / "viewer_page.js").read_text()
    css = (ASSETS / "viewer_page.css").read_text()
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="mgan_runtime.viewer">
<title>{_esc(title)} \u2014 MaterialGAN viewer</title>
<link rel="icon" href="data:,">
<style>{css}</style></head><body>
<header><h1>{_esc(title)}</h1><p>{_esc(subtitle)}</p></header>
{_live_section(W, H, dist, views)}
{maps_section}
<section id="views"><h2>Photos and re-renders</h2>{_means_html(views)}{_views_html(views, ids)}
</section>
<section id="loss" class="loss"><h2>Loss</h2>{loss_svg(loss or {})}</section>
<section id="settings"><h2>Settings and model</h2>{_report_tables(report, info or {})}</section>
<section><p class="note">URL parameters: <code>#view=N</code> (a capture view),
<code>#cam=x,y,z</code> (flash and camera, cm), <code>&amp;exposure=EV</code>,
<code>&amp;mode=diffuse|specular|normals</code>, <code>&amp;normalmap=0</code>,
<code>&amp;compare=0..1</code>, <code>&amp;zoom=N</code>. Written by
<code>mgan_runtime.viewer</code>.</p></section>
<script type="application/json" id="mgan-data">{_json_script(data)}</script>
<script type="x-shader/x-fragment" id="mgan-shader">{shader}</script>
<script type="application/octet-stream" id="mgan-maps">{map_b64}</script>
<script>{script}</script>
</body></html>
"""


def _live_section(W: int, H: int, dist: float, views: list[ViewerView]) -> str:
    """The live relighting section: the canvas, its controls and a button per view."""
    buttons = "".join(
        f'<button type="button" data-view="{k}" class="{"held" if v.role == "held out" else ""}"'
        f'>{_esc(v.name)}{" (held out)" if v.role == "held out" else ""}</button>'
        for k, v in enumerate(views))
    dmax = max(60.0, 2 * dist)
    live_buttons = "capture views: " + buttons if buttons else ""
    return f"""<section id="live"><h2>Live relighting</h2>
<noscript><p id="noscript" class="card">Live relighting needs JavaScript; the rest of the page
does not.</p></noscript>
<div class="live"><div id="live-message" hidden></div>
<div id="live-stage"><canvas id="live-canvas" width="{W}" height="{H}"
 aria-label="live render: drag to move the flash"></canvas>
<img id="live-photo" alt="" hidden><div id="live-split" hidden></div></div>
<div class="controls" id="live-controls">
<p class="note">Drag over the picture to move the flash (and the camera with it) over the
sample. Same image model as <code>mgan_runtime.render</code>: GGX, Schlick Fresnel, Smith G,
point light with 1/d\u00b2 falloff, gamma 1/2.2.</p>
<label for="ctl-distance">distance above the sample<output id="out-distance"></output></label>
<input type="range" id="ctl-distance" min="1" max="{dmax:.0f}" step="0.1" value="{dist:.2f}">
<label for="ctl-exposure">exposure<output id="out-exposure"></output></label>
<input type="range" id="ctl-exposure" min="-4" max="4" step="0.1" value="0">
<fieldset><legend>show</legend>
<label><input type="radio" name="ctl-mode" value="full" checked> full model</label>
<label><input type="radio" name="ctl-mode" value="diffuse"> diffuse only</label>
<label><input type="radio" name="ctl-mode" value="specular"> specular only</label>
<label><input type="radio" name="ctl-mode" value="normals"> normals</label><br>
<label><input type="checkbox" id="ctl-normalmap" checked> normal map (off: flat)</label>
<label><input type="checkbox" id="ctl-tile"> tile 3x3 (see the seams)</label>
</fieldset>
<div class="viewbuttons">{live_buttons}
<button type="button" id="ctl-reset">reset</button></div>
<div id="compare-box" hidden><label for="ctl-compare">photo \u2194 render</label>
<input type="range" id="ctl-compare" min="0" max="100" step="1" value="50">
<span class="note" id="compare-note"></span></div>
<div id="live-readout"></div>
</div></div></section>"""


def _maps_section(t: np.ndarray) -> str:
    """The four display maps of ``t`` ``[9, H, W]``, with their names and colour spaces."""
    imgs = maps_to_images(t, None)
    figures = "".join(
        f'<figure class="card"><img alt="{_esc(name)}" src="{_data_uri(imgs[key], MAP_FORMAT)}">'
        f'<figcaption><strong>{_esc(name)}</strong> <code>{key}.png</code>'
        f'<span class="space">{_esc(space)}</span></figcaption></figure>'
        for key, name, space in MAP_SPACES)
    return f"""<section id="maps"><h2>Maps</h2><div class="maps">{figures}</div>
<p class="note">Encoded values t in [-1, 1] decode as ((t + 1) / 2)^2.2 (albedo, roughness,
specular); the pictures show (t + 1) / 2. Gamma 2.2 is the plain power curve, not piecewise
sRGB.</p></section>"""


def _json_script(obj) -> str:
    """JSON safe inside a ``<script>`` element (no ``</`` sequence)."""
    return json.dumps(obj, allow_nan=False).replace("</", "<\\/")


def write_fit_viewer(out_dir: str | os.PathLike, maps: np.ndarray, capture: Capture,
                     renders: np.ndarray, fit_idx: Sequence[int], hold_idx: Sequence[int],
                     report: dict | None, clamps: Clamps | None, metrics: dict | None = None,
                     title: str | None = None) -> Path:
    """``OUT/<capture>/index.html`` of ``mgan-fit``: the fitted and held-out views with their
    photos, renders and metrics (``metrics`` as in report.json), and the report."""
    views = views_from_capture(capture, renders, list(fit_idx), list(hold_idx))
    by_name = {}
    for role in ("fitted", "holdout"):
        for m in ((metrics or {}).get(role) or {}).get("views", []):
            by_name[m["view"]] = m
    for v in views:
        m = by_name.get(v.name)
        if m is not None:
            v.rmse, v.ssim = m.get("rmse"), m.get("ssim")
    name = title or (report or {}).get("name") or Path(out_dir).name
    return write_viewer(out_dir, maps, image_size=capture.image_size,
                        light_power=capture.light_power, views=views, clamps=clamps,
                        title=str(name), source=str((report or {}).get("capture", "")),
                        report=report)
