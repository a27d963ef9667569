"""The printed marker frame: layout of its 16 AprilTags and a print-ready page.

The layout is the authors' (reference section 5.3), so frames printed from their
``tag36h11_print.png`` keep working: 16 AprilTag ``tag36h11`` tags with ids 0-15 on the border
of a square of side ``size`` cm. The square is cut into an 18 x 18 grid of units of
``size / 18`` cm; each tag's black square is 2 x 2 units and the tags sit every 4 units, so the
outer edges of the tags span exactly ``size`` (measure it from the left edge of tag 0 to the
right edge of tag 4). Tag ids run clockwise from the top-left:

======== ==============================================
ids      where
======== ==============================================
0 - 4    top row, left to right
5 - 7    right column, top to bottom
8 - 12   bottom row, right to left
13 - 15  left column, bottom to top
======== ==============================================

Frame coordinates (cm): origin at the centre of the square, +x right, +y up (towards tag 0-4),
+z out of the paper towards the camera; the paper is z = 0. Corners of each tag are listed in
the order OpenCV's ArUco detector returns them for an upright tag: top-left, top-right,
bottom-right, bottom-left.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import MarkerError
from .fileio import atomic_write_bytes

log = logging.getLogger(__name__)

NUM_TAGS = 16              # tags 0-15 of the family
GRID_UNITS = 18            # the frame side in grid units
TAG_UNITS = 2              # a tag's black square, in grid units
TAG_PITCH_UNITS = 4        # centre-to-centre distance of neighbouring tags, in grid units
TAG_CELLS = 8              # a tag36h11 black square is 8 x 8 cells (6 x 6 data + 1 border)
ARUCO_DICTIONARY = "DICT_APRILTAG_36h11"
DEFAULT_CROP = 1024.0 / 1600.0   # the authors' working crop: 1024 px of a 1600 px warp, 0.64
INNER_EDGE = (GRID_UNITS - 2 * TAG_UNITS) / GRID_UNITS  # free inside of the tags, 14/18 of size
PAPER_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}
RULER_CM = 10              # length of the print-scale ruler


def aruco_dictionary():
    """The OpenCV ArUco dictionary of the frame (``DICT_APRILTAG_36h11``)."""
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))


def tag_grid_cells() -> np.ndarray:
    """Grid cell (column, row) of each tag on the 5 x 5 tag grid, row 0 at the top.

    Returns:
        int ``[16, 2]``: tags 0-4 on row 0, 5-7 on column 4, 8-12 on row 4 (right to left),
        13-15 on column 0 (bottom to top).
    """
    cells = [(k, 0) for k in range(5)]
    cells += [(4, k - 4) for k in range(5, 8)]
    cells += [(12 - k, 4) for k in range(8, 13)]
    cells += [(0, 16 - k) for k in range(13, 16)]
    return np.array(cells, np.int64)


def tag_centers(size: float) -> np.ndarray:
    """Centres of the 16 tags in frame coordinates.

    Args:
        size: side of the frame square (outer tag edges), cm.

    Returns:
        float64 ``[16, 2]`` (x, y) in cm.
    """
    unit = float(size) / GRID_UNITS
    cells = tag_grid_cells().astype(np.float64)
    half = (GRID_UNITS - TAG_UNITS) / 2.0            # 8 units from the centre to a tag centre
    x = (cells[:, 0] * TAG_PITCH_UNITS - half) * unit
    y = (half - cells[:, 1] * TAG_PITCH_UNITS) * unit
    return np.stack([x, y], 1)


def marker_corners_3d(size: float, z: float = 0.0) -> np.ndarray:
    """3D corners of the 16 tags, by tag id.

    Args:
        size: side of the frame square (outer tag edges), cm.
        z: height of the points, cm (0 = the marker paper; ``-depth`` = the material plane).

    Returns:
        float64 ``[16, 4, 3]`` in cm; corners ordered top-left, top-right, bottom-right,
        bottom-left (ArUco's order for an upright tag) in the y-up frame.
    """
    if not (math.isfinite(size) and size > 0):
        raise MarkerError(f"frame size must be a positive number of cm, found {size}")
    h = float(size) / GRID_UNITS * TAG_UNITS / 2.0
    offsets = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    xy = tag_centers(size)[:, None, :] + offsets[None]                   # [16, 4, 2]
    return np.concatenate([xy, np.full((NUM_TAGS, 4, 1), float(z))], axis=2)


# --------------------------------------------------------------------------------------------
# Drawing


def draw_frame(size: float, px_per_cm: float, margin_cm: float = 1.0,
               crop: float = DEFAULT_CROP) -> np.ndarray:
    """The frame (tags and crop corner marks) as a grey image centred on the frame origin.

    Pixel (row i, column j) of the ``[H, W]`` result is at
    ``x = (j + 0.5 - W/2) / px_per_cm``, ``y = -(i + 0.5 - H/2) / px_per_cm``. Tag edges are
    rounded to whole pixels, exactly placed when ``px_per_cm * size / 18`` is an integer.

    Args:
        size: side of the frame square (outer tag edges), cm.
        px_per_cm: resolution.
        margin_cm: white border around the square, cm.
        crop: side of the working crop as a fraction of ``size``; its corners are marked just
            outside the crop with thin grey L marks (``0`` draws none).

    Returns:
        uint8 ``[H, W]`` with H = W = round((size + 2 margin) * px_per_cm), white paper = 255.
    """
    n = int(round((size + 2 * margin_cm) * px_per_cm))
    img = np.full((n, n), 255, np.uint8)
    dictionary = aruco_dictionary()
    corners = marker_corners_3d(size)
    c = n / 2.0
    for k in range(NUM_TAGS):
        x0, y1 = corners[k, 0, :2]      # top-left
        x1, y0 = corners[k, 2, :2]      # bottom-right
        j0, j1 = int(round(c + x0 * px_per_cm)), int(round(c + x1 * px_per_cm))
        i0, i1 = int(round(c - y1 * px_per_cm)), int(round(c - y0 * px_per_cm))
        tag = cv2.aruco.generateImageMarker(dictionary, k, TAG_CELLS, borderBits=1)
        img[i0:i1, j0:j1] = cv2.resize(tag, (j1 - j0, i1 - i0), interpolation=cv2.INTER_NEAREST)
    if crop > 0:
        half = crop * size / 2.0
        arm = 0.05 * size * px_per_cm
        gap = max(2.0, 0.03 * px_per_cm)
        thick = max(1, int(round(0.03 * px_per_cm)))        # 0.3 mm lines
        for sx in (-1, 1):
            for sy in (-1, 1):
                u = c + sx * (half * px_per_cm + gap)
                v = c - sy * (half * px_per_cm + gap)
                p = (int(round(u)), int(round(v)))
                cv2.line(img, p, (int(round(u - sx * arm)), p[1]), 128, thick)
                cv2.line(img, p, (p[0], int(round(v + sy * arm))), 128, thick)
    return img


@dataclass(frozen=True)
class FrameConfig:
    """A print-ready page with the marker frame and a ruler."""

    size: float = 10.0          # side of the frame square (outer tag edges), cm
    paper: str = "a4"           # "a4", "letter" or "a3", portrait
    dpi: int = 300              # print resolution
    crop: float = DEFAULT_CROP  # working crop as a fraction of size (marked on the page)


_FRAME_MARGIN_CM = 1.0   # white around the frame square on the page
_TOP_CM = 1.0            # page margin above the frame
_BELOW_CM = 5.5          # ruler and text below the frame


def _page_layout(config: FrameConfig):
    """Validate ``config``; return (px_per_cm, page W, page H, frame row, frame column)."""
    if config.paper not in PAPER_MM:
        raise MarkerError(f"unknown paper {config.paper!r}; expected one of "
                          f"{', '.join(PAPER_MM)}")
    if not (isinstance(config.dpi, int) and 72 <= config.dpi <= 1200):
        raise MarkerError(f"dpi must be an integer in 72-1200, found {config.dpi}")
    if not (0.0 <= config.crop <= 1.0):
        raise MarkerError(f"crop must be in [0, 1], found {config.crop}")
    ppc = config.dpi / 2.54
    w_cm, h_cm = (v / 10.0 for v in PAPER_MM[config.paper])
    max_size = min(w_cm - 2 * (_FRAME_MARGIN_CM + 0.5),
                   h_cm - _TOP_CM - 2 * _FRAME_MARGIN_CM - _BELOW_CM)
    if not (math.isfinite(config.size) and 0 < config.size <= max_size):
        raise MarkerError(f"a {config.size:g} cm frame does not fit on {config.paper.upper()} "
                          f"paper (0 < size <= {max_size:.1f} cm); use A3 paper or a smaller "
                          f"frame")
    W, H = int(round(w_cm * ppc)), int(round(h_cm * ppc))
    n = int(round((config.size + 2 * _FRAME_MARGIN_CM) * ppc))
    return ppc, W, H, int(round(_TOP_CM * ppc)), (W - n) // 2


def _ruler_origin(ppc: float, page_width: int, frame_bottom: int) -> tuple[int, int]:
    return (page_width - int(round(RULER_CM * ppc))) // 2, frame_bottom + int(round(0.8 * ppc))


def frame_page(config: FrameConfig) -> np.ndarray:
    """Render the printable page.

    The frame is centred horizontally near the top; below it a ``RULER_CM`` cm ruler with mm
    ticks checks the print scale, and text lines give the family, ids and size.

    Returns:
        uint8 ``[H, W]`` grey page at ``config.dpi`` (A4: 3508 x 2480).

    Raises:
        MarkerError: unknown paper, a bad dpi, or a frame that does not fit on the paper.
    """
    ppc, W, H, i0, j0 = _page_layout(config)
    page = np.full((H, W), 255, np.uint8)
    frame = draw_frame(config.size, ppc, _FRAME_MARGIN_CM, config.crop)
    n = frame.shape[0]
    page[i0:i0 + n, j0:j0 + n] = frame

    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = 0.28 * ppc / 22.0                      # ~2.8 mm capital height
    thick = max(1, int(round(0.025 * ppc)))
    # ruler: RULER_CM cm long, mm ticks
    x_start, y = _ruler_origin(ppc, W, i0 + n)
    line_w = max(1, int(round(0.02 * ppc)))
    cv2.line(page, (x_start, y), (x_start + int(round(RULER_CM * ppc)), y), 0, line_w)
    for mm in range(RULER_CM * 10 + 1):
        x = x_start + int(round(mm / 10.0 * ppc))
        length = 0.5 if mm % 10 == 0 else (0.3 if mm % 5 == 0 else 0.18)
        cv2.line(page, (x, y), (x, y + int(round(length * ppc))), 0, line_w)
        if mm % 10 == 0:
            label = str(mm // 10)
            (tw, th), _ = cv2.getTextSize(label, font, scale * 0.8, thick)
            cv2.putText(page, label, (x - tw // 2, y + int(round(0.55 * ppc)) + th), font,
                        scale * 0.8, 0, thick, cv2.LINE_AA)
    lines = [
        f"Check the print: the ruler above must measure exactly {RULER_CM} cm "
        f"(print at 100 %, no fit-to-page).",
        f"AprilTag 36h11, ids 0-15 clockwise from the top-left. Frame size "
        f"{config.size:g} cm = left edge of tag 0",
        "to right edge of tag 4: measure it and pass it as mgan-capture --size.",
        f"Place the sample inside the grey corner marks (working crop "
        f"{config.crop * config.size:.2f} cm).",
    ]
    y += int(round(1.6 * ppc))
    for text in lines:
        (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
        if tw > W - 2 * ppc:                        # shrink to fit narrow paper
            s = scale * (W - 2 * ppc) / tw
        else:
            s = scale
        cv2.putText(page, text, (int(round(ppc)), y), font, s, 0, thick, cv2.LINE_AA)
        y += int(round(0.5 * ppc))
    return page


def frame_page_geometry(config: FrameConfig) -> dict:
    """Where :func:`frame_page` puts the frame, in page pixels (for tests and checks).

    Returns:
        dict with ``px_per_cm``, ``origin`` (page pixel coordinates ``(u, v)`` of the frame
        centre; a frame point (x, y) cm lies at ``(u + x * px_per_cm, v - y * px_per_cm)``)
        and ``ruler`` (column and row of the ruler's 0 mark, on its base line).
    """
    ppc, W, _, i0, j0 = _page_layout(config)
    n = int(round((config.size + 2 * _FRAME_MARGIN_CM) * ppc))
    return {"px_per_cm": ppc, "origin": (j0 + n / 2.0, i0 + n / 2.0),
            "ruler": _ruler_origin(ppc, W, i0 + n)}


def _png_with_dpi(png: bytes, dpi: int) -> bytes:
    """Insert a pHYs chunk (pixels per metre) after IHDR so viewers print at the right size."""
    ppm = int(round(dpi / 0.0254))
    data = struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", len(data)) + b"pHYs" + data
    chunk += struct.pack(">I", zlib.crc32(b"pHYs" + data) & 0xFFFFFFFF)
    ihdr_end = 8 + 8 + 13 + 4            # signature, IHDR length+type, IHDR data, CRC
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def _pdf_with_image(gray: np.ndarray, width_mm: float, height_mm: float) -> bytes:
    """A one-page PDF showing a grey uint8 image over the whole page (no scaling on print)."""
    h, w = gray.shape
    wpt, hpt = width_mm / 25.4 * 72.0, height_mm / 25.4 * 72.0
    image = zlib.compress(np.ascontiguousarray(gray).tobytes(), 9)
    content = f"q {wpt:.4f} 0 0 {hpt:.4f} 0 0 cm /Im0 Do Q".encode()
    objects = [
        b"<< /Type /Catalog /Pages 2 0 R /ViewerPreferences << /PrintScaling /None >> >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {wpt:.4f} {hpt:.4f}] "
         f"/Resources << /XObject << /Im0 4 0 R >> >> /Contents 5 0 R >>").encode(),
        (f"<< /Type /XObject /Subtype /Image /Width {w} /Height {h} /ColorSpace /DeviceGray "
         f"/BitsPerComponent 8 /Filter /FlateDecode /Length {len(image)} >>\nstream\n").encode()
        + image + b"\nendstream",
        f"<< /Length {len(content)} >>\nstream\n".encode() + content + b"\nendstream",
    ]
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for k, body in enumerate(objects, 1):
        offsets.append(len(out))
        out += f"{k} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode()
    for off in offsets:
        out += f"{off:010d} 00000 n \n".encode()
    out += (f"trailer\n<< /Size {len(objects) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n"
            ).encode()
    return bytes(out)


def write_frame(path: str | os.PathLike, config: FrameConfig) -> Path:
    """Write the printable page as PNG (with its dpi recorded) or PDF, atomically.

    Args:
        path: output file, ``.png`` or ``.pdf``.
        config: the page.

    Returns:
        the path written.

    Raises:
        MarkerError: another extension, or a frame that does not fit (:func:`frame_page`).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".png", ".pdf"):
        raise MarkerError(f"{path}: the frame is written as .png or .pdf, found {ext or 'none'}")
    page = frame_page(config)
    if ext == ".png":
        ok, buf = cv2.imencode(".png", page)
        if not ok:
            raise MarkerError(f"{path}: OpenCV could not encode the page")
        data = _png_with_dpi(buf.tobytes(), config.dpi)
    else:
        data = _pdf_with_image(page, *PAPER_MM[config.paper])
    atomic_write_bytes(path, data)
    log.debug("wrote %s (%s, %d dpi, frame %g cm)", path, config.paper, config.dpi, config.size)
    return path
