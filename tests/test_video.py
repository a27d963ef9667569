"""Frame sequences: MP4 through OpenCV, GIF, PNG-frame fallback; no temp files left."""

import cv2
import numpy as np

from mgan_runtime.video import write_video


def test_mp4_gif_and_fallback(tmp_path, rng):
    frames = rng.uniform(0, 1, (7, 3, 32, 48)).astype(np.float32)
    mp4 = write_video(tmp_path / "a.mp4", frames)
    assert mp4 == tmp_path / "a.mp4"
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 7
    gif = write_video(tmp_path / "a.gif", frames)
    assert gif.exists()
    folder = write_video(tmp_path / "a.unknown", frames)
    assert folder == tmp_path / "a_frames" and len(list(folder.glob("*.png"))) == 7
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
