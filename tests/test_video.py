"""Decoding a demo once, in parts side by side: the same frames as one pass, or one pass;
colour samples exactly OpenCV's, grey from the decoded luma."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import mlmd.video as video
from mlmd.components import StageError


def _mp4(path: Path, frames: int, fps: float = 30.0) -> Path:
    """An mp4v video whose every frame differs (a bar that moves a pixel a frame on noise)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (96, 64))
    rng = np.random.default_rng(0)
    for i in range(frames):
        frame = rng.integers(60, 90, (64, 96, 3), dtype=np.uint8)
        frame[:, i % 96] = 255
        writer.write(frame)
    writer.release()
    return path


def _one_pass(path: Path) -> video._Part:
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return video._read(path, 0, None, max(1, round(fps / video.SAMPLE_FPS)))


def _same(decoded: video.DecodedDemo, reference: video._Part) -> bool:
    return (
        decoded.indices == tuple(reference.indices)
        and decoded.frame_count == reference.end
        and all(video._same_picture(a, b) for a, b in zip(decoded.pictures, reference.pictures, strict=True))
    )


@pytest.fixture
def reads(monkeypatch):
    """The (start, stop) of every part read."""
    calls: list[tuple[int, int | None]] = []
    real = video._read

    def spy(path, start, stop, *args):
        calls.append((start, stop))
        return real(path, start, stop, *args)

    monkeypatch.setattr(video, "_read", spy)
    video._decode.cache_clear()
    yield calls
    video._decode.cache_clear()


def test_a_demo_decoded_in_parts_is_the_demo_decoded_in_one(tmp_path: Path, reads) -> None:
    path = _mp4(tmp_path / "demo.mp4", 200)
    reference = _one_pass(path)
    reads.clear()
    decoded = video.decode(path)
    assert _same(decoded, reference)
    assert decoded.frame_count == 200 and decoded.indices[-1] == 199  # the last frame, always
    assert all(i % 3 == 0 for i in decoded.indices[:-1])  # 10 samples a second at 30 fps
    if (os.cpu_count() or 1) >= 2:
        assert reads == [(0, 99), (99, None)]  # two parts, joined at a sample


def test_a_seek_that_lands_off_is_caught_and_the_demo_decoded_in_one(
    tmp_path: Path, reads, monkeypatch
) -> None:
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: no parts")
    path = _mp4(tmp_path / "demo.mp4", 200)
    reference = _one_pass(path)
    real = video._seek
    # a second later: past the key frame after the part's first frame
    late = lambda container, stream, tick: real(container, stream, tick + round(1 / stream.time_base))  # noqa: E731
    monkeypatch.setattr(video, "_seek", late)
    reads.clear()
    assert _same(video.decode(path), reference)
    assert reads[-1] == (0, None)  # the parts did not join: one pass


def test_a_short_demo_is_decoded_in_one_pass(tmp_path: Path, reads) -> None:
    path = _mp4(tmp_path / "demo.mp4", 50)
    assert _same(video.decode(path), _one_pass(path))
    assert reads[-1] == (0, None) and len(reads) == 2  # the reference's and decode's own


def test_samples_are_read_in_rgb_where_a_stage_asks_for_colour(tmp_path: Path) -> None:
    path = tmp_path / "blue.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 64))
    for _ in range(40):
        writer.write(np.full((64, 64, 3), (200, 40, 30), np.uint8))  # BGR: blue
    writer.release()
    video._decode.cache_clear()
    decoded = video.decode(path)
    blue = decoded.rgb(0).reshape(-1, 3).mean(axis=0)
    assert blue[2] > 150 and blue[0] < 80  # RGB order: blue last
    assert np.array_equal(decoded.nearest(decoded.indices[-1] + 1), decoded.rgb(len(decoded.indices) - 1))
    assert np.array_equal(decoded.rgb(0), cv2.cvtColor(decoded.bgr(0), cv2.COLOR_BGR2RGB))
    video._decode.cache_clear()


def _opencv_frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr)
    cap.release()
    return frames


def test_colour_samples_are_the_frames_opencv_decodes_and_grey_is_their_luma(tmp_path: Path) -> None:
    path = _mp4(tmp_path / "demo.mp4", 120)
    video._decode.cache_clear()
    decoded = video.decode(path)
    reference = _opencv_frames(path)
    assert len(reference) == decoded.frame_count == 120
    for k, index in enumerate(decoded.indices):
        assert np.array_equal(decoded.bgr(k), reference[index])
    assert decoded.bgr(-1) is decoded.bgr(decoded.samples - 1)  # converted once, kept
    assert not decoded.bgr(0).flags.writeable
    # the luma plane, in video levels: the grey OpenCV computes from the colour, to rounding
    black, white = decoded.luma_range
    assert (black, white) == (16.0, 235.0)
    grey = (decoded.luma(5).astype(float) - black) * 255 / (white - black)
    opencv_grey = cv2.cvtColor(reference[decoded.indices[5]], cv2.COLOR_BGR2GRAY)
    assert decoded.luma(5).shape == opencv_grey.shape
    assert np.abs(grey - opencv_grey).mean() < 2.0  # unscaled: about 5 levels off
    assert decoded.sample_fps == 10.0 and decoded.step == 3
    video._decode.cache_clear()


def test_a_full_range_video_reads_its_luma_as_grey(tmp_path: Path) -> None:
    """Motion-JPEG (webcams record it) decodes to full-range YUV: no level scaling."""
    path = tmp_path / "demo.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (96, 64))
    for i in range(40):
        writer.write(np.full((64, 96, 3), (20 + 5 * i, 120, 200), np.uint8))
    writer.release()
    video._decode.cache_clear()
    decoded = video.decode(path)
    assert decoded.pictures[0].format.name.startswith("yuvj")
    assert decoded.luma_range == (0.0, 255.0)
    grey = cv2.cvtColor(decoded.bgr(3), cv2.COLOR_BGR2GRAY).astype(float)
    assert np.abs(decoded.luma(3).astype(float) - grey).mean() < 2.0
    assert decoded.step == 2 and decoded.sample_fps == 7.5  # 15 fps: every other frame
    video._decode.cache_clear()


def test_a_file_that_is_not_a_video_is_named_in_the_error(tmp_path: Path) -> None:
    path = tmp_path / "demo.mp4"
    path.write_bytes(b"not a video at all" * 100)
    video._decode.cache_clear()
    with pytest.raises(StageError, match=r"demo\.mp4: cannot be opened as a video"):
        video.decode(path)
