"""mgan-capture on synthetic raw photos: frame, detection, calibration, pose, rectification.

The raw photos are synthesized: a procedural material rendered with the numpy renderer for
each camera (= flash) position, seen through a window of the printed frame (tags at z = 0,
material DEPTH cm below) by a pinhole camera with radial distortion, then blurred, noised
and quantized (``rectify.simulate_photo``). The ground truth is the renderer's orthographic
image of the crop for the true flash position.
"""

import json
import struct
import zlib

import cv2
import numpy as np
import pytest

from mgan_runtime import markers, rectify
from mgan_runtime.capture import load_capture
from mgan_runtime.capture_cli import main
from mgan_runtime.errors import MarkerError
from mgan_runtime.metrics import rmse
from mgan_runtime.render import render_flash

SIZE, DEPTH = 10.0, 0.2          # frame side and material depth below the paper, cm
W, H, F = 1000, 750, 1050.0      # photo size and focal length, px
DIST = (-0.10, 0.05, 0.0, 0.0, 0.0)
RES = 128                        # rectified resolution in the tests
EXTENT, MRES = 9.6, 384          # material rendered over 9.6 cm at 0.025 cm per px
NUM_VIEWS = 9


# --------------------------------------------------------------------------------------------
# synthetic scene


def material_maps(n: int, extent: float, seed: int = 3) -> np.ndarray:
    """A smooth procedural material (a function of position, so any grid samples the same
    material): ``[1, 9, n, n]``."""
    rng = np.random.default_rng(seed)
    t = ((np.arange(n) + 0.5) / n - 0.5) * extent
    X, Y = np.meshgrid(t, -t)

    def field(k=6, fmax=1.2):
        f = np.zeros_like(X)
        for _ in range(k):
            w = rng.uniform(0.2, fmax, 2) * rng.choice([-1, 1], 2) * 2 * np.pi
            f += np.cos(w[0] * X + w[1] * Y + rng.uniform(0, 2 * np.pi))
        return f / np.sqrt(k / 2)

    base = field()
    maps = np.empty((1, 9, n, n), np.float32)
    for c, (mean, tint) in enumerate([(0.15, 0.05), (-0.05, 0.05), (-0.3, 0.05)]):
        maps[0, c] = mean + 0.3 * base + tint * field(3)
    maps[0, 3] = 0.15 * field(4, 0.8)
    maps[0, 4] = 0.15 * field(4, 0.8)
    maps[0, 5] = 0.3 + 0.15 * field()
    maps[0, 6:9] = -0.5 + 0.1 * field()
    return np.clip(maps, -1, 1)


def true_intrinsics() -> rectify.Intrinsics:
    K = ((F, 0.0, (W - 1) / 2), (0.0, F, (H - 1) / 2), (0.0, 0.0, 1.0))
    return rectify.Intrinsics(K, DIST, W, H)


@pytest.fixture(scope="module")
def scene():
    """Nine views on a 3 x 3 raster (about 20-24 cm up, looking near the centre, rolled up
    to 10 degrees), their photos (float, blurred and noisy) and ground-truth crops."""
    rng = np.random.default_rng(0)
    intr = true_intrinsics()
    poses, cams = [], []
    for k in range(NUM_VIEWS):
        gx, gy = k % 3 - 1, 1 - k // 3
        c = np.array([4.0 * gx + rng.uniform(-1, 1), 4.0 * gy + rng.uniform(-1, 1),
                      22.0 + rng.uniform(-2, 2)])
        target = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.0)
        poses.append(rectify.look_at(c, target, roll_deg=rng.uniform(-10, 10)))
        cams.append(c + [0.0, 0.0, DEPTH])                 # capture frame: material z = 0
    cams = np.array(cams)
    material = render_flash(material_maps(MRES, EXTENT), cams, cams, 1500.0, EXTENT)
    photos = []
    for k, pose in enumerate(poses):
        ph = rectify.simulate_photo(intr, pose, SIZE, DEPTH, material[k], EXTENT)
        hwc = cv2.GaussianBlur(np.ascontiguousarray(ph.transpose(1, 2, 0)), (0, 0), 0.7)
        hwc = hwc + rng.normal(0.0, 0.01, hwc.shape).astype(np.float32)
        photos.append(np.clip(hwc.transpose(2, 0, 1), 0, 1))
    crop = markers.DEFAULT_CROP * SIZE
    gt = render_flash(material_maps(RES, crop), cams, cams, 1500.0, crop)
    return {"intr": intr, "poses": poses, "cams": cams, "photos": photos, "gt": gt}


def encode(chw: np.ndarray, ext: str = ".png", bits: int = 8, quality: int = 95) -> bytes:
    hwc = np.ascontiguousarray(chw.transpose(1, 2, 0)[:, :, ::-1])
    scale, dtype = (255.0, np.uint8) if bits == 8 else (65535.0, np.uint16)
    data = np.clip(np.round(hwc * scale), 0, scale).astype(dtype)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, data, params)
    assert ok
    return buf.tobytes()


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """Insert a minimal EXIF APP1 segment (one IFD0 entry: Orientation) after SOI."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff = b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def occlude(chw: np.ndarray, pose: rectify.Pose, ids, value: float = 0.45) -> np.ndarray:
    """Cover tags ``ids`` (a finger, a shadow) with a flat grey patch a bit larger than them."""
    out = np.ascontiguousarray(chw.copy())
    intr = true_intrinsics()
    corners = markers.marker_corners_3d(SIZE)
    for k in ids:
        c = corners[k]
        grown = c.mean(0) + 1.3 * (c - c.mean(0))
        uv = cv2.projectPoints(grown, np.array(pose.rvec), np.array(pose.tvec), intr.K,
                               intr.dist)[0].reshape(-1, 2)
        for ch in range(3):
            cv2.fillConvexPoly(out[ch], np.round(uv).astype(np.int32), value)
    return out


def write_views(folder, scene, ext=".png", bits=8, names=None):
    folder.mkdir(parents=True, exist_ok=True)
    for k, ph in enumerate(scene["photos"]):
        name = names[k] if names else f"IMG_{k:02d}"
        (folder / f"{name}{ext}").write_bytes(encode(ph, ext, bits))
    return folder


@pytest.fixture(scope="module")
def png_dir(scene, tmp_path_factory):
    return write_views(tmp_path_factory.mktemp("raw_png"), scene)


def position_errors(capture_pos: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|estimated - true| / |true| per view."""
    return np.linalg.norm(capture_pos - truth, axis=1) / np.linalg.norm(truth, axis=1)


def run_cli(args, capsys):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------------
# frame


def test_layout_is_the_authors():
    c = markers.marker_corners_3d(SIZE)                          # [16, 4, 3]
    assert c.shape == (16, 4, 3)
    side = np.linalg.norm(c[:, 1] - c[:, 0], axis=1)
    np.testing.assert_allclose(side, SIZE / 9)                   # tags are size / 9 wide
    assert c[..., 0].min() == pytest.approx(-SIZE / 2)           # outer edges span size
    assert c[..., 1].max() == pytest.approx(SIZE / 2)
    centres = markers.tag_centers(SIZE)
    # clockwise from the top-left: 0-4 top (left to right), 5-7 right (downwards),
    # 8-12 bottom (right to left), 13-15 left (upwards)
    assert np.all(np.diff(centres[0:5, 0]) > 0) and np.allclose(centres[0:5, 1], 4 * SIZE / 9)
    assert np.all(np.diff(centres[4:9, 1]) < 0) and np.allclose(centres[4:9, 0], 4 * SIZE / 9)
    assert np.all(np.diff(centres[8:13, 0]) < 0)
    assert np.all(np.diff(np.r_[centres[12:16, 1], centres[0, 1]]) > 0)


def test_frame_page_has_16_tags_at_the_printed_scale(tmp_path):
    cfg = markers.FrameConfig(size=SIZE, paper="a4", dpi=300)
    page = markers.frame_page(cfg)
    assert page.shape == (3508, 2480)                            # A4 at 300 dpi
    geo = markers.frame_page_geometry(cfg)
    ppc = geo["px_per_cm"]
    det = rectify.detect_markers(page)
    assert det.ids.tolist() == list(range(16)) and det.corner_shift == 0
    frame_cm = markers.marker_corners_3d(SIZE)[det.ids][..., :2].reshape(-1, 2)
    u0, v0 = geo["origin"]
    expected = np.stack([u0 + frame_cm[:, 0] * ppc, v0 - frame_cm[:, 1] * ppc], 1) - 0.5
    assert np.abs(det.corners.reshape(-1, 2) - expected).max() < 1.0       # px at 300 dpi
    # physical scale from the detected corners alone: px per cm by least squares
    d_img = det.corners.reshape(-1, 2) - det.corners.reshape(-1, 2).mean(0)
    d_cm = frame_cm - frame_cm.mean(0)
    scale = np.sum(d_img * d_cm * [1, -1]) / np.sum(d_cm ** 2)
    assert scale == pytest.approx(300 / 2.54, rel=2e-3)
    # the ruler: 11 cm ticks, 0 to 10 cm apart by exactly 10 cm at 300 dpi
    x0, y0 = geo["ruler"]
    row = page[y0 + int(0.4 * ppc), :] < 128
    edges = np.flatnonzero(np.diff(row.astype(np.int8)))
    runs = (edges[0::2] + edges[1::2]) / 2.0
    assert len(runs) == 11
    assert runs[-1] - runs[0] == pytest.approx(10 * ppc, abs=1.5)
    assert abs(runs[0] - x0) < 3

    png = markers.write_frame(tmp_path / "frame.png", cfg).read_bytes()
    i = png.index(b"pHYs")
    ppm_x, ppm_y, unit = struct.unpack(">IIB", png[i + 4:i + 13])
    assert (ppm_x, ppm_y, unit) == (11811, 11811, 1)            # 300 dpi in pixels / metre
    assert struct.unpack(">I", png[i + 13:i + 17])[0] == zlib.crc32(png[i:i + 13])
    assert np.array_equal(cv2.imread(str(tmp_path / "frame.png"), cv2.IMREAD_GRAYSCALE), page)
    pdf = markers.write_frame(tmp_path / "frame.pdf", cfg).read_bytes()
    assert pdf.startswith(b"%PDF-1.4") and pdf.rstrip().endswith(b"%%EOF")
    assert b"/MediaBox [0 0 595.2756 841.8898]" in pdf           # A4 in points
    xref = int(pdf[pdf.rindex(b"startxref") + 9:].split()[0])
    offsets = [int(line[:10]) for line in pdf[xref:].split(b"\n")[3:8]]
    for k, off in enumerate(offsets, 1):
        assert pdf[off:].startswith(f"{k} 0 obj".encode())
    letter = markers.frame_page(markers.FrameConfig(size=SIZE, paper="letter"))
    assert letter.shape == (3300, 2550)
    with pytest.raises(MarkerError, match="does not fit"):
        markers.frame_page(markers.FrameConfig(size=25.0))


def test_corners_matched_by_id_even_for_turned_tags():
    """Tags printed turned by 90 degrees (another program's print) still match by id."""
    ppc = 18 * 16 / SIZE                                         # 32 px tags
    img = markers.draw_frame(SIZE, ppc, 1.0, crop=0)
    n = img.shape[0]
    corners = markers.marker_corners_3d(SIZE)
    for k in range(16):
        j0, i0 = (np.round(corners[k, 0, :2] * [ppc, -ppc] + n / 2)).astype(int)
        j1, i1 = (np.round(corners[k, 2, :2] * [ppc, -ppc] + n / 2)).astype(int)
        block = img[i0 - 2:i1 + 2, j0 - 2:j1 + 2]
        img[i0 - 2:i1 + 2, j0 - 2:j1 + 2] = np.rot90(block).copy()
    det = rectify.detect_markers(img)
    assert det.ids.tolist() == list(range(16)) and det.corner_shift in (1, 3)
    expected = np.stack([corners[..., 0] * ppc, -corners[..., 1] * ppc], -1) + n / 2 - 0.5
    assert np.abs(det.corners - expected).max() < 1.0


# --------------------------------------------------------------------------------------------
# the pipeline


def test_pipeline_recovers_cameras_and_rectified_images(scene, tmp_path, capsys):
    raw = tmp_path / "raw"
    raw.mkdir()
    photos, poses = scene["photos"], scene["poses"]
    for k, ph in enumerate(photos):
        if k == 2:
            ph = occlude(ph, poses[k], [0, 1, 2])                # a finger over three tags
        if k == 6:
            ph = occlude(ph, poses[k], [9, 10, 11, 12, 13])      # a shadow over five
        if k == 4:                               # a clipped flash highlight: kept, warned
            h, w = ph.shape[1:]
            yy, xx = np.mgrid[:h, :w]
            spot = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (0.1 * min(h, w)) ** 2
            ph = np.where(spot, np.clip(ph * 3, 0, 1), ph)
        (raw / f"IMG_{k:02d}.png").write_bytes(encode(ph))
    # no markers at all: a close-up of the material
    close_up = cv2.resize(scene["gt"][4].transpose(1, 2, 0), (W, H)).transpose(2, 0, 1)
    (raw / "IMG_50.png").write_bytes(encode(close_up))
    # heavily blurred (hand shake) and over-exposed photos
    blurred = cv2.GaussianBlur(photos[1].transpose(1, 2, 0), (0, 0), 2.2).transpose(2, 0, 1)
    (raw / "IMG_51.png").write_bytes(encode(blurred))
    (raw / "IMG_52.png").write_bytes(encode(np.clip(photos[3] * 2.2, 0, 1)))
    out = tmp_path / "cap"
    rc, stdout, stderr = run_cli([raw, "--size", SIZE, "--depth", DEPTH, "--out", out,
                                  "--resolution", RES], capsys)
    assert rc == 0, stderr
    report = json.loads((out / "capture_report.json").read_text())
    by_file = {p["file"]: p for p in report["photos"]}
    assert [p["file"] for p in report["photos"]] == sorted(by_file)       # by name
    assert by_file["IMG_50.png"]["status"] == "left_out"
    assert "no markers" in by_file["IMG_50.png"]["reason"]
    assert "blurred" in by_file["IMG_51.png"]["reason"]
    assert "over-exposed" in by_file["IMG_52.png"]["reason"]
    assert by_file["IMG_52.png"]["saturated"] > 0.5
    assert 0.05 < by_file["IMG_04.png"]["saturated"] < 0.5
    assert by_file["IMG_04.png"]["status"] == "used"
    assert any(w.startswith("IMG_04.png:") and "clipped" in w for w in report["warnings"])
    for name in ("IMG_50", "IMG_51", "IMG_52"):
        assert f"{name}.png: left out" in stdout
    used = [p for p in report["photos"] if p["status"] == "used"]
    assert [p["index"] for p in used] == list(range(NUM_VIEWS))
    assert len(by_file["IMG_02.png"]["markers"]) == 13
    assert len(by_file["IMG_06.png"]["markers"]) == 11
    assert all(p["reprojection_px"] < 0.6 for p in used)
    assert "reprojection" in stdout and "IMG_00.png" in stdout
    assert sorted(f.name for f in (out / "overlays").iterdir()) == \
        [f"IMG_{k:02d}.jpg" for k in list(range(NUM_VIEWS)) + [50, 51, 52]]
    assert (out / "montage.png").is_file()
    assert report["camera"]["camera_matrix"][0][0] == pytest.approx(F, rel=0.01)

    cap = load_capture(out, resolution=None)
    assert cap.num_views == NUM_VIEWS and cap.resolution == RES
    assert cap.image_size == pytest.approx(0.64 * SIZE)
    np.testing.assert_allclose(cap.light_pos, cap.camera_pos)
    np.testing.assert_allclose(cap.light_power, 1500.0)
    err = position_errors(cap.camera_pos, scene["cams"])
    dist_err = np.abs(np.linalg.norm(cap.camera_pos, axis=1)
                      / np.linalg.norm(scene["cams"], axis=1) - 1)
    assert dist_err.max() < 0.02 and err.max() < 0.02            # the bound
    assert err.max() < 0.005                                     # measured: ~0.2 %
    # rectified photos against the renderer's ground truth for the true flash positions
    errors = [rmse(cap.images[k], scene["gt"][k]) for k in range(NUM_VIEWS) if k != 4]
    assert max(errors) < 0.02, errors                            # measured: ~0.009-0.011
    for k in (0, 4, 8):
        shift, _ = cv2.phaseCorrelate(scene["gt"][k].mean(0), cap.images[k].mean(0))
        assert np.hypot(*shift) < 0.25                           # registered, in output px


def test_16bit_png_input_gives_16bit_capture(scene, tmp_path):
    raw = write_views(tmp_path / "raw16", scene, bits=16)
    files = rectify.list_photos(raw)
    result = rectify.process_raw_photos(files, rectify.RectifyConfig(size=SIZE, depth=DEPTH,
                                                                     resolution=64))
    assert result.bits == 16 and all(p.bits == 16 for p in result.report.photos)
    assert position_errors(result.capture.camera_pos, scene["cams"]).max() < 0.01
    rectify.write_raw_capture(tmp_path / "cap", result)
    img = cv2.imread(str(tmp_path / "cap" / "00.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (64, 64, 3)


def test_exif_rotated_jpegs(scene, tmp_path):
    """Phone JPEGs stored sideways with an EXIF orientation tag are used upright."""
    raw = tmp_path / "raw_jpg"
    raw.mkdir()
    # orientation -> how the pixels are stored so that the viewer shows them upright
    stored = {6: lambda a: np.rot90(a, 1), 8: lambda a: np.rot90(a, -1),
              3: lambda a: np.rot90(a, 2)}
    tags = {1: 6, 2: 3, 7: 8}
    for k, ph in enumerate(scene["photos"]):
        if k in tags:
            hwc = np.ascontiguousarray(stored[tags[k]](ph.transpose(1, 2, 0)))
            data = with_exif_orientation(encode(hwc.transpose(2, 0, 1), ".jpg"), tags[k])
        else:
            data = encode(ph, ".jpg")
        (raw / f"IMG_{k:02d}.jpg").write_bytes(data)
    result = rectify.process_raw_photos(rectify.list_photos(raw),
                                        rectify.RectifyConfig(size=SIZE, depth=DEPTH,
                                                              resolution=64))
    assert len(result.report.used) == NUM_VIEWS
    assert all((p.width, p.height) == (W, H) and not p.rotated for p in result.report.photos)
    assert position_errors(result.capture.camera_pos, scene["cams"]).max() < 0.01


def test_photo_turned_sideways_is_turned_back(scene, tmp_path):
    """A portrait photo among landscape ones (no EXIF) is turned back with the simple lens
    model, and its flash offset follows the turn."""
    raw = write_views(tmp_path / "raw_turned", scene)
    turned = np.rot90(scene["photos"][5], 1, axes=(1, 2))       # stored 90 degrees CCW
    (raw / "IMG_05.png").write_bytes(encode(np.ascontiguousarray(turned)))
    result = rectify.process_raw_photos(rectify.list_photos(raw), rectify.RectifyConfig(
        size=SIZE, depth=DEPTH, resolution=32, flash_offset=(1.0, 0.0, 0.0)))
    rep = {p.file: p for p in result.report.photos}
    assert rep["IMG_05.png"].rotated and rep["IMG_05.png"].status == "used"
    assert position_errors(result.capture.camera_pos, scene["cams"]).max() < 0.01
    # "right" in the photo stored turned counter-clockwise is "down" in the upright one: the
    # camera's +y axis
    R = scene["poses"][5].R
    np.testing.assert_allclose(np.subtract(rep["IMG_05.png"].light_pos,
                                           rep["IMG_05.png"].camera_pos), R[1], atol=0.03)


def test_intrinsics_file_and_flash_offset(scene, png_dir, tmp_path, capsys):
    intr = scene["intr"]
    (tmp_path / "camera.json").write_text(json.dumps({"camera": intr.to_dict()}))
    raw = tmp_path / "two"
    raw.mkdir()
    for k in (0, 4):                     # two photos: too few to calibrate, fine with a file
        (raw / f"IMG_{k:02d}.png").write_bytes((png_dir / f"IMG_{k:02d}.png").read_bytes())
    out = tmp_path / "cap"
    rc, _, err = run_cli([raw, "--size", SIZE, "--depth", DEPTH, "--out", out, "--resolution",
                          32, "--intrinsics", tmp_path / "camera.json", "--flash-offset",
                          "1.5,0"], capsys)
    assert rc == 0, err
    cap = load_capture(out, resolution=None)
    truth = scene["cams"][[0, 4]]
    assert position_errors(cap.camera_pos, truth).max() < 0.005
    for row, k in enumerate((0, 4)):
        R = scene["poses"][k].R                  # rows: camera axes in the frame
        np.testing.assert_allclose(cap.light_pos[row] - cap.camera_pos[row], 1.5 * R[0],
                                   atol=0.02)
    report = json.loads((out / "capture_report.json").read_text())
    assert report["camera"]["source"].endswith("camera.json")
    assert report["calibration_rms_px"] is None


def test_wrong_size_scales_positions_consistently(scene, png_dir):
    """A wrong --size is not detectable (scale ambiguity): positions over the marker paper
    and image_size scale by the ratio, reprojection errors do not change; a size in mm
    instead of cm gives a warning."""
    files = rectify.list_photos(png_dir)
    runs = {s: rectify.process_raw_photos(files, rectify.RectifyConfig(size=s, depth=DEPTH,
                                                                       resolution=32))
            for s in (SIZE, 1.2 * SIZE, 10 * SIZE)}
    right, wrong, mm = runs[SIZE], runs[1.2 * SIZE], runs[10 * SIZE]
    above = np.array([0.0, 0.0, DEPTH])
    np.testing.assert_allclose(wrong.capture.camera_pos - above,
                               1.2 * (right.capture.camera_pos - above), rtol=2e-3, atol=2e-3)
    assert wrong.capture.image_size == pytest.approx(1.2 * right.capture.image_size)
    np.testing.assert_allclose([p.reprojection_px for p in wrong.report.photos],
                               [p.reprojection_px for p in right.report.photos], atol=1e-3)
    np.testing.assert_allclose(wrong.report.intrinsics.K, right.report.intrinsics.K,
                               rtol=1e-4)
    assert not right.report.warnings and not wrong.report.warnings
    assert any("--size" in w for w in mm.report.warnings)


def test_frame_of_another_layout_is_an_error(png_dir, monkeypatch):
    """Corners that no scale of the 16-tag layout explains (here: a print whose tags are 25 %
    larger than the layout says) leave every photo inconsistent: an error, not a capture."""
    ours = markers.marker_corners_3d

    def smaller_tags(size, z=0.0):
        c = ours(size, z)
        centre = c.mean(1, keepdims=True)
        return centre + 0.8 * (c - centre)
    monkeypatch.setattr(markers, "marker_corners_3d", smaller_tags)
    with pytest.raises(MarkerError, match="do not fit the 16-tag frame layout"):
        rectify.process_raw_photos(rectify.list_photos(png_dir),
                                   rectify.RectifyConfig(size=SIZE, depth=DEPTH, resolution=32))


# --------------------------------------------------------------------------------------------
# errors: one line, exit 2, nothing written


def test_cli_errors_write_nothing(png_dir, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    unreadable = tmp_path / "unreadable"
    unreadable.mkdir()
    (unreadable / "IMG_00.png").write_bytes(b"not an image at all")
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        (blank / f"{k}.png").write_bytes(encode(np.full((3, 60, 80), 0.5, np.float32)))
    bad_json = tmp_path / "bad.json"
    bad_json.write_text(json.dumps({"camera_matrix": [[1, 0], [0, 1]], "distortion": [0] * 5,
                                    "image_size": [W, H]}))
    cases = {
        "no photos": [empty, "--size", SIZE, "--depth", 0],
        "not found": [tmp_path / "missing", "--size", SIZE, "--depth", 0],
        "not a readable image": [unreadable, "--size", SIZE, "--depth", 0],
        "no usable photo": [blank, "--size", SIZE, "--depth", 0],
        "camera_matrix": [png_dir, "--size", SIZE, "--depth", 0, "--intrinsics", bad_json],
        "--size must be": [png_dir, "--size", -3, "--depth", 0],
        "--flash-offset": [png_dir, "--size", SIZE, "--depth", 0, "--flash-offset", "a,b"],
    }
    for k, (needle, args) in enumerate(cases.items()):
        out = tmp_path / f"out{k}"
        rc, stdout, stderr = run_cli(args + ["--out", out], capsys)
        assert rc == 2, (needle, stderr)
        # progress lines may come first; the error is one line, the last, no traceback
        errors = [ln for ln in stderr.splitlines() if ln.startswith("mgan-capture: error: ")]
        assert len(errors) == 1 and stderr.strip().splitlines()[-1] == errors[0], stderr
        assert needle in errors[0] and "Traceback" not in stderr
        assert not out.exists()
    # the raw photo folder is never written into
    rc, _, stderr = run_cli([png_dir, "--size", SIZE, "--depth", 0, "--out", png_dir], capsys)
    assert rc == 2 and "is the input" in stderr
    rc, _, stderr = run_cli(["frame", "--size", 30, "--out", tmp_path / "f.png"], capsys)
    assert rc == 2 and "does not fit" in stderr and not (tmp_path / "f.png").exists()


def test_a_photo_folder_named_like_the_frame_sub_command(tmp_path, monkeypatch, capsys):
    """'frame' is the sub-command; 'capture frame' (and './frame') is a photo folder."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "frame").mkdir()
    for argv in (["capture", "frame"], ["./frame"]):
        rc, _, err = run_cli([*argv, "--size", SIZE, "--depth", 0, "--out", "cap"], capsys)
        assert rc == 2 and "no photos" in err, err       # read as the (empty) photo folder
    rc, _, err = run_cli(["frame", "--size", 10, "--out", "f.png"], capsys)
    assert rc == 0 and (tmp_path / "f.png").is_file(), err
    rc, out, _ = run_cli(["--help"], capsys)
    assert rc == 0 and "mgan-capture capture frame" in " ".join(out.split())
