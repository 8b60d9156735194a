"""Frame sampling, decoding, letterboxing and normalisation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from mlmd_plugins.vcm.video import letterbox, load_clip, normalise, probe, read_frames, sample_indices

from mlmd.components import StageError


def _numbered_video(path, frames: int, size=(96, 64), fps: float = 10.0) -> None:
    """Frame i is a flat grey of level 8 * i, so a decoded frame tells its index."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 8 * i, np.uint8))
    writer.release()


def test_middle_frames_of_uniform_segments_cover_the_whole_video():
    idx = sample_indices(100, 4)
    assert idx.tolist() == [12, 37, 62, 87]
    # a long and a short recording of the same demo sample the same moments
    assert (sample_indices(300, 4) / 300).round(2).tolist() == (idx / 100).round(2).tolist()


def test_random_sampling_stays_within_each_segment():
    rng = np.random.default_rng(0)
    for _ in range(50):
        idx = sample_indices(80, 8, rng)
        assert ((idx >= np.arange(8) * 10) & (idx < np.arange(1, 9) * 10)).all()


def test_short_videos_repeat_frames_and_spans_crop_in_time():
    assert sample_indices(3, 8).tolist() == [0, 0, 0, 1, 1, 2, 2, 2]
    assert sample_indices(100, 2, span=(0.5, 1.0)).tolist() == [62, 87]
    with pytest.raises(ValueError, match="span"):
        sample_indices(10, 2, span=(0.6, 0.4))


def test_a_model_reading_the_ends_gets_the_very_first_and_last_frames():
    from mlmd_plugins.vcm.dataset import Augment, eval_indices, train_indices
    from mlmd_plugins.vcm.model import VcmConfig

    plain, pinned = sample_indices(100, 8), sample_indices(100, 8, ends=True)
    assert (plain[0], plain[-1]) == (6, 93)  # segment middles
    assert (pinned[0], pinned[-1]) == (0, 99) and (pinned[1:-1] == plain[1:-1]).all()
    rng = np.random.default_rng(0)
    for _ in range(20):  # the crop and time warp move only the frames between
        idx = train_indices(32, 8, rng, Augment(temporal_crop=0.2), ends=True)
        assert idx[0] == 0 and idx[-1] == 31 and (np.diff(idx) >= 0).all()
    assert eval_indices(32, 8, ends=True)[-1] == 31
    assert VcmConfig(motion="both").keeps_ends and not VcmConfig(motion="previous").keeps_ends


def test_letterbox_keeps_the_aspect_ratio_with_black_bars():
    img = np.full((48, 96, 3), 200, np.uint8)
    out = letterbox(img, 64)
    assert out.shape == (64, 64, 3)
    rows = np.nonzero(out[:, 32, 0] > 100)[0]
    assert rows.min() == 16 and rows.max() == 47  # 96x48 -> 64x32, centred
    assert out[0, 32, 0] == 0 and out[63, 32, 0] == 0


def test_a_large_frame_is_halved_first_and_looks_as_if_scaled_at_once():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (640, 640, 3)).astype(np.uint8), (9, 9), 3)
    img[200:260, 300:340] = (250, 40, 40)  # a part: it keeps its colour and place
    direct = cv2.resize(img, (224, 224), interpolation=cv2.INTER_AREA)
    out = letterbox(img, 224)
    assert out.shape == direct.shape
    assert np.abs(out.astype(int) - direct).mean() < 1.0
    assert tuple(out[80, 112]) == pytest.approx((250, 40, 40), abs=3)
    tall = letterbox(np.full((900, 450, 3), 200, np.uint8), 224)  # the aspect ratio kept
    columns = np.nonzero(tall[112, :, 0] > 100)[0]
    assert columns.min() == 56 and columns.max() == 167


def test_read_frames_returns_the_asked_frames_in_the_asked_order(tmp_path):
    path = tmp_path / "n.avi"
    _numbered_video(path, 20)
    frames = read_frames(path, np.array([15, 2, 2, 7]), 32)
    levels = frames.reshape(4, -1)[:, 32 * 16 : 32 * 16 + 32].mean(axis=1) / 8  # a row inside the picture
    assert np.allclose(levels, [15, 2, 2, 7], atol=0.5)


def test_frames_past_the_real_end_repeat_the_last_one(tmp_path):
    path = tmp_path / "n.avi"
    _numbered_video(path, 6)
    frames = read_frames(path, np.array([1, 5, 40]), 32)
    assert np.array_equal(frames[2], frames[1])
    count, fps = probe(path)
    assert count == 6 and fps == pytest.approx(10.0)
    assert load_clip(path, 3, 32).shape == (3, 32, 32, 3)


def test_unreadable_video_names_the_file(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(StageError, match=r"broken\.mp4"):
        read_frames(bad, np.array([0]), 32)


def test_clip_normalisation_makes_a_dim_clip_look_like_a_bright_one():
    rng = np.random.default_rng(0)
    bright = rng.integers(40, 230, (4, 16, 16, 3)).astype(np.uint8)
    dim = (bright * 0.3).astype(np.uint8)
    nb, nd = normalise(bright, "clip"), normalise(dim, "clip")
    assert nb.shape == (4, 3, 16, 16) and nb.dtype == np.float32
    assert np.abs(nb - nd).mean() < 0.05  # only quantisation separates them
    fb, fd = normalise(bright, "fixed"), normalise(dim, "fixed")
    assert np.abs(fb - fd).mean() > 1.0  # a fixed scale does not
    with pytest.raises(ValueError, match="normalisation"):
        normalise(bright, "none")


def test_clip_normalisation_is_the_per_channel_standard_score():
    rng = np.random.default_rng(1)
    clip = rng.integers(0, 256, (3, 20, 24, 3)).astype(np.uint8)
    clip[..., 2] //= 4  # a channel with its own statistics
    x = clip.astype(np.float64) / 255.0
    expected = (x - x.mean(axis=(0, 1, 2))) / x.std(axis=(0, 1, 2))
    got = normalise(clip, "clip")
    assert got.flags["C_CONTIGUOUS"]
    assert np.abs(got - expected.transpose(0, 3, 1, 2)).max() < 1e-4
    fixed = normalise(clip, "fixed")
    assert np.abs(fixed - ((x - 0.5) / 0.25).transpose(0, 3, 1, 2)).max() < 1e-5
