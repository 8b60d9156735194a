"""The demo's changes head: its features, its training, and a file that carries it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.changes import (
    MAX_REGIONS,
    MOTION_FEATURES,
    STILL_FEATURES,
    ChangesHead,
    binned,
    changed_regions,
    count_head_flops,
    demo_changes,
    feature_count,
    fit_changes_head,
    settle_events,
    still_features,
    video_changes,
)
from mlmd_plugins.vcm.classifier import VcmClassifier, load_weights
from mlmd_plugins.vcm.model import VcmConfig
from mlmd_plugins.vcm.places import KINDS, PLACE_FEATURES, changed_places, place_features, scale
from mlmd_plugins.vcm.ship import ship
from mlmd_plugins.vcm.train import (
    MIN_CALIBRATION_VIDEOS,
    UNCALIBRATED_POOL_WEIGHTS,
    Bar,
    TrainSettings,
    add_changes_head,
    fit_heads,
    train,
)
from mlmd_plugins.vcm.video import letterbox, probe, sample_indices

from mlmd.components import StageError
from mlmd.config import ConfigError
from mlmd.keyframes import DemoMotion, demo_motion
from mlmd.model import VIDEO_TYPES, Demo, JobRequest
from mlmd.video import decode

TINY = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)


def _table_with(squares: list[tuple[int, int]]) -> np.ndarray:
    frame = np.full((96, 96), 60.0, np.float32)
    for x, y in squares:
        frame[y : y + 8, x : x + 8] = 200.0
    return frame


def test_each_object_moved_leaves_two_changed_regions():
    start = _table_with([(10, 10), (40, 40), (70, 10)])
    one_moved = _table_with([(10, 60), (40, 40), (70, 10)])
    two_moved = _table_with([(10, 60), (40, 40), (70, 60)])
    assert changed_regions(start, start) == 0
    assert changed_regions(start, one_moved) == 2
    assert changed_regions(start, two_moved) == 4


def test_curves_are_binned_to_the_same_length_whatever_the_demo_length():
    for n in (5, 16, 37, 300):
        curves = np.tile(np.linspace(0.0, 1.0, n), (3, 1))
        out = binned(curves, 16)
        assert out.shape == (3, 16)
        assert np.all(np.diff(out[0]) >= 0)  # a rising curve stays rising


def test_a_demo_gives_one_vector_of_every_feature(toy):
    video = next((toy / "rearrange").glob("*.mp4"))
    features = video_changes(video)
    assert features.shape == (feature_count(),) and features.dtype == np.float32
    assert np.isfinite(features).all()
    regions = features[48 : 48 + MAX_REGIONS + 1]
    assert regions.sum() == 1.0  # one-hot: the count of changed regions
    # the same as reading the job's decoded demo, which the key-frame finder shares
    assert np.array_equal(features, demo_changes(decode(video)))


def test_the_decoded_demos_motion_is_read_once_for_both_stages(toy):
    video = next((toy / "follow_motion").glob("*.mp4"))
    decoded = decode(video)
    assert demo_motion(decoded) is demo_motion(decoded)
    other = decode(next((toy / "same_shape").glob("*.mp4")))
    assert demo_motion(other) is not demo_motion(decoded)


def test_the_head_learns_features_that_tell_types_apart():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(5), 20)
    features = rng.normal(0.0, 1.0, (100, feature_count())).astype(np.float32)
    features[np.arange(100), labels] += 3.0  # one informative feature a type
    head = fit_changes_head(features, labels, 5, seed=0, steps=200)
    with torch.inference_mode():
        predicted = head(torch.from_numpy(features)).argmax(1).numpy()
    assert (predicted == labels).mean() > 0.9


def test_a_feature_no_training_demo_had_does_not_make_the_head_certain():
    # e.g. seven changed regions, where the training demos had 1-6: its one-hot column was
    # always 0, and standardised by that ~0 spread it turned a demo into a certainty
    rng = np.random.default_rng(1)
    labels = np.repeat(np.arange(5), 8)
    features = rng.normal(0.0, 1.0, (40, feature_count())).astype(np.float32)
    unseen = 48 + 7
    features[:, unseen] = 0.0
    head = fit_changes_head(features, labels, 5, seed=0, steps=200)
    demo = features[:1].copy()
    odd = demo.copy()
    odd[0, unseen] = 1.0
    with torch.inference_mode():
        shift = (head(torch.from_numpy(odd)) - head(torch.from_numpy(demo))).abs().max()
    assert float(shift) < 2.0


def test_a_trained_file_carries_the_head_and_the_classifier_fuses_it(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=2, batch_size=8, lr=2e-3)
    metrics = train(tr, val, settings, tmp_path / "run", progress=False, log=lambda s: None)
    assert "validation_timesformer" in metrics and metrics["changes_head"]["parameters"] > 0
    data = torch.load(tmp_path / "run" / "vcm.pt", weights_only=True)
    assert data["changes"] is not None
    # 6 validation videos are too few to calibrate the product on: the experts are pooled
    assert len(val) < MIN_CALIBRATION_VIDEOS
    assert data["changes"]["pool_weights"] == list(UNCALIBRATED_POOL_WEIGHTS) == [0.5, 0.5]
    assert data["changes"]["features"] == feature_count()
    assert data["changes"]["place_scales"] == [192]
    clf = VcmClassifier({"weights": str(tmp_path / "run" / "vcm.pt")})
    clf.activate()  # the warm-up passes read blank changes too
    video = val[0].path
    clip, changes = clf.inputs(video)
    assert changes is not None and changes.shape == (feature_count(),)
    # the clip: the decoded demo's frames nearest each segment's middle, letterboxed, RGB
    decoded = decode(video)
    wanted = sample_indices(decoded.frame_count, TINY.frames, ends=TINY.keeps_ends)
    rgb = [letterbox(decoded.nearest(int(i)), TINY.image_size) for i in wanted]
    assert np.array_equal(clip, np.stack(rgb))
    fused = clf.probabilities_of(clip, changes)
    assert set(fused) == set(VIDEO_TYPES) and abs(sum(fused.values()) - 1.0) < 1e-6
    assert clf.probabilities(video) == pytest.approx(fused)
    count, fps = probe(video)
    demo = Demo(video=video, fps=fps, frame_count=count, width=48, height=48)
    label = clf.classify(demo, JobRequest(job_id="j1", folder=tmp_path))
    assert label.probabilities == pytest.approx(fused)  # a job's label is the fused one
    # the same network without its head gives other probabilities
    clf.loaded.changes = None
    alone = clf.probabilities_of(clip)
    assert alone != pytest.approx(fused)


def test_weights_with_a_head_refuse_a_clip_without_the_demos_changes(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    train(tr, val, TrainSettings(model=TINY, epochs=1), tmp_path / "run", progress=False, log=lambda s: None)
    clf = VcmClassifier({"weights": str(tmp_path / "run" / "vcm.pt")})
    clip, _ = clf.inputs(val[0].path)
    with pytest.raises(StageError, match="changes"):
        clf.probabilities_of(clip)


def test_a_head_is_added_to_an_earlier_file_whose_network_stays_as_it_was(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=1, changes=False)
    train(
        tr, val, settings, tmp_path / "base", progress=False, command="mlmd train vcm toy", log=lambda s: None
    )
    base = tmp_path / "base" / "vcm.pt"
    assert torch.load(base, weights_only=True)["changes"] is None
    shipped = ship(tmp_path / "base", tmp_path / "weights")
    metrics = add_changes_head(
        tmp_path / "weights" / "vcm.pt", tr, val, tmp_path / "added", command="added", progress=False
    )
    before = torch.load(base, weights_only=True)
    after = torch.load(tmp_path / "added" / "vcm.pt", weights_only=True)
    assert after["changes"] is not None
    assert all(torch.equal(before["state_dict"][k], v) for k, v in after["state_dict"].items())
    assert after["temperature"] == before["temperature"]
    assert metrics["base"]["sha256"] == shipped["sha256"]
    assert metrics["base"]["manifest"]["command"] == "mlmd train vcm toy"
    manifest = ship(tmp_path / "added", tmp_path / "weights", name="vcm_c.pt")
    assert manifest["base"]["sha256"] == shipped["sha256"] and manifest["command"] == "added"
    head_record = json.loads((tmp_path / "weights" / "vcm_c.manifest.json").read_text())["changes_head"]
    assert head_record["fitted_on"] == "training and validation videos"
    assert head_record["label_smoothing"] == 0.0
    # a file with a head is a base too: its head is replaced, its network kept
    add_changes_head(tmp_path / "added" / "vcm.pt", tr, val, tmp_path / "again", progress=False)
    again = torch.load(tmp_path / "again" / "vcm.pt", weights_only=True)
    assert all(torch.equal(before["state_dict"][k], v) for k, v in again["state_dict"].items())


def test_with_too_few_validation_videos_to_fit_the_pool_the_head_learns_from_them_too(toy):
    tr, val = training_items(toy, None, 0.2, 0)
    items = [*tr, *val]
    # a video type only the validation videos show: a head fitted on them can read it
    shown_only = VIDEO_TYPES.index("follow_motion")
    train_items = [it for it in items if it.label != shown_only]
    val_items = [it for it in items if it.label == shown_only]
    assert len(val_items) < MIN_CALIBRATION_VIDEOS
    head = fit_heads(train_items, val_items, TrainSettings(), Bar(False)).changes
    with torch.inference_mode():
        features = np.stack([video_changes(it.path) for it in val_items])
        probs = torch.softmax(head(torch.from_numpy(features)), 1)
    assert (probs.argmax(1) == shown_only).all()
    # and unsmoothed: as sure as its fit, not capped at smoothing's 0.92
    assert float(probs[:, shown_only].mean()) > 0.95
    # with enough of them to fit the pool on, they are the pool's alone: the head never saw the type
    enough = val_items * (MIN_CALIBRATION_VIDEOS // len(val_items) + 1)
    head = fit_heads(train_items, enough, TrainSettings(), Bar(False)).changes
    with torch.inference_mode():
        assert (head(torch.from_numpy(features)).argmax(1) != shown_only).all()


def test_a_head_that_reads_other_features_is_refused_with_the_way_to_refit_it(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    train(tr, val, TrainSettings(model=TINY, epochs=1), tmp_path / "run", progress=False, log=lambda s: None)
    data = torch.load(tmp_path / "run" / "vcm.pt", weights_only=True)
    del data["changes"]["features"]  # as session 14 wrote them: 59 features
    torch.save(data, tmp_path / "old.pt")
    with pytest.raises(ConfigError, match=r"59 features.*--base") as err:
        VcmClassifier({"weights": str(tmp_path / "old.pt")}).configure()
    assert "old.pt" in str(err.value)
    # the network alone still loads, for --base to fit a new head beside it
    assert load_weights(tmp_path / "old.pt", head=False).changes is None


def _scene(parts: list[tuple[int, int]], container: tuple[int, int] = (200, 200)) -> np.ndarray:
    """A 320 px BGR frame: a table with a light gradient, a container (a 64 px square of
    its own colour) and 12 px parts."""
    frame = np.empty((320, 320, 3), np.uint8)
    frame[:] = (np.array([90, 110, 130]) + np.linspace(0, 20, 320)[:, None, None]).astype(np.uint8)
    cx, cy = container
    frame[cy : cy + 64, cx : cx + 64] = (40, 50, 170)
    for x, y in parts:
        frame[y : y + 12, x : x + 12] = (230, 230, 230)
    return frame


def test_a_part_moved_on_the_table_left_one_place_and_arrived_at_another_both_table():
    start = _scene([(40, 40), (120, 60)])
    places = changed_places(start, _scene([(40, 160), (120, 60)]))
    assert sorted(p.kind for p in places) == ["arrived", "left"]
    assert not any(p.in_container for p in places)


def test_a_part_put_into_the_container_arrived_in_it():
    start = _scene([(40, 40), (120, 60)])
    places = changed_places(start, _scene([(226, 226), (120, 60)]))
    by_kind = {p.kind: p for p in places}
    assert set(by_kind) == {"left", "arrived"}
    assert by_kind["arrived"].in_container and not by_kind["left"].in_container
    counts = place_features(places)[: 2 * len(KINDS)].reshape(len(KINDS), 2) * 3
    assert counts[KINDS.index("left")].tolist() == [1, 0]
    assert counts[KINDS.index("arrived")].tolist() == [0, 1]
    assert place_features([]).shape == (PLACE_FEATURES,)


def _samples(moves: list[tuple[int, int]], length: int = 60) -> tuple[np.ndarray, ...]:
    """Shrunk 96 px samples of a table where each (sample, part) moves one part away."""
    frames = []
    for t in range(length):
        squares = [(10 + 25 * k, 60 if any(s <= t and p == k for s, p in moves) else 10) for k in range(3)]
        frames.append(_table_with(squares))
    return tuple(frames)


def test_each_carry_is_one_time_the_changed_regions_settled():
    assert settle_events(_samples([(20, 0)]), 10.0) == 1
    assert settle_events(_samples([(15, 0), (40, 2)]), 10.0) == 2
    assert settle_events(_samples([]), 10.0) == 0
    # 25 samples apart: 2.5 s at 10 a second, 0.25 s (one carry's parts) at 100
    assert settle_events(_samples([(15, 0), (40, 2)]), 100.0) == 1


def test_a_long_still_moment_counts_as_a_held_position():
    small = _samples([(20, 0)])
    motion = np.full(len(small), 5.0)
    motion[0] = 0.0
    motion[30:40] = 0.1  # one second still: a position held
    motion[10:12] = 0.1  # a fifth of a second: a grasp
    found = DemoMotion(small, motion, 1.0, (), 10.0)
    held_half, held_long, longest = still_features(found)[:3]
    assert held_half * 4 == 1 and held_long * 4 == 1 and longest == pytest.approx(1.0)
    # the same samples at 15 a second: two thirds of a second, held but not long
    held_half, held_long, longest = still_features(DemoMotion(small, motion, 1.0, (), 15.0))[:3]
    assert held_half * 4 == 1 and held_long * 4 == 0 and longest == pytest.approx(10 / 15)


def test_a_reading_at_another_size_scales_its_pixel_sizes():
    ref = scale(192)
    assert (ref.min_region, ref.ring, ref.table_window) == (24, 13, 84)  # the constants themselves
    big = scale(384)
    assert (big.min_region, big.ring, big.table_window) == (96, 27, 168)
    assert big.ring % 2 == 1  # a structuring element has a centre
    for bad in (16, 5000, 200.5):
        with pytest.raises(ValueError, match="whole number of pixels"):
            scale(bad)


def test_the_same_scene_reads_alike_at_each_size():
    start = _scene([(40, 40), (120, 60)])
    end = _scene([(226, 226), (120, 60)])
    for px in (160, 256, 320):
        places = changed_places(start, end, px)
        kinds = {p.kind: p.in_container for p in places}
        assert kinds == {"left": False, "arrived": True}, px
        assert max(p.area for p in places) > px * px / 2000  # areas are in the size's pixels


def test_a_head_reads_start_and_end_at_each_of_its_sizes(toy):
    video = next((toy / "same_shape").glob("*.mp4"))
    decoded = decode(video)
    one, two = demo_changes(decoded, (192,)), demo_changes(decoded, (192, 320))
    assert one.shape == (feature_count((192,)),) and two.shape == (feature_count((192, 320)),)
    assert feature_count((192, 320)) == MOTION_FEATURES + STILL_FEATURES + 2 * PLACE_FEATURES
    assert np.array_equal(two[: one.size], one)  # the first size's numbers, then the second's
    at_320 = place_features(changed_places(decoded.bgr(0), decoded.bgr(-1), 320))
    assert np.array_equal(two[one.size :], at_320)
    head = ChangesHead(5, (192, 320))
    assert head.features == two.size and np.array_equal(head.read(decoded), two)
    with pytest.raises(ValueError, match=r"expected \(N, "):
        fit_changes_head(np.zeros((10, one.size), np.float32), [0] * 10, 5, 0, place_scales=(192, 320))


def test_a_file_records_the_sizes_its_head_reads_at_and_the_classifier_reads_so(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=1, place_scales=(256, 320))
    metrics = train(tr, val, settings, tmp_path / "run", progress=False, log=lambda s: None)
    weights = tmp_path / "run" / "vcm.pt"
    data = torch.load(weights, weights_only=True)
    assert data["changes"]["place_scales"] == [256, 320] == metrics["changes_head"]["place_scales"]
    assert data["changes"]["features"] == feature_count((256, 320))
    clf = VcmClassifier({"weights": str(weights)})
    clf.activate()
    _, changes = clf.inputs(val[0].path)
    assert np.array_equal(changes, video_changes(val[0].path, (256, 320)))
    # a file from before session 17 names no sizes: its head read at 192 alone
    train(tr, val, TrainSettings(model=TINY, epochs=1), tmp_path / "old", progress=False, log=lambda s: None)
    old = torch.load(tmp_path / "old" / "vcm.pt", weights_only=True)
    del old["changes"]["place_scales"]
    torch.save(old, tmp_path / "old.pt")
    assert load_weights(tmp_path / "old.pt").changes.place_scales == (192,)
    # sizes that do not match the head's input are refused, naming the file
    data["changes"]["place_scales"] = [192]
    torch.save(data, tmp_path / "wrong.pt")
    with pytest.raises(ConfigError, match=r"wrong\.pt.*reads 88 features.*computes 76 at \(192,\) px"):
        load_weights(tmp_path / "wrong.pt")
    data["changes"]["place_scales"] = [8]
    torch.save(data, tmp_path / "tiny.pt")
    with pytest.raises(ConfigError, match="place_scales: a place reading's size"):
        load_weights(tmp_path / "tiny.pt")


def test_a_head_of_several_members_averages_their_probabilities_and_its_first_is_the_lone_head():
    rng = np.random.default_rng(2)
    labels = np.repeat(np.arange(5), 8)
    features = rng.normal(0.0, 1.0, (40, feature_count())).astype(np.float32)
    features[np.arange(40), labels] += 2.0
    lone = fit_changes_head(features, labels, 5, seed=3, steps=50, members=1)
    three = fit_changes_head(features, labels, 5, seed=3, steps=50, members=3)
    assert lone.members == 1 and three.members == 3
    for a, b in zip(lone.nets[0].parameters(), three.nets[0].parameters(), strict=True):
        assert torch.equal(a, b)  # member i is the head fitted from seed + i
    assert not torch.equal(three.nets[0][0].weight, three.nets[1][0].weight)
    x = torch.from_numpy(features[:4])
    with torch.inference_mode():
        z = (x - three.mean) / three.std
        mean_p = torch.stack([torch.softmax(net(z), 1) for net in three.nets]).mean(0)
        assert torch.allclose(torch.exp(three(x)), mean_p, atol=1e-6)
    assert count_head_flops(three) > 2 * count_head_flops(lone)
    with pytest.raises(ValueError, match="at least one member"):
        ChangesHead(5, members=0)


def test_a_file_records_its_head_members_and_a_one_mlp_file_from_before_loads(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=1, head_members=2)
    metrics = train(tr, val, settings, tmp_path / "run", progress=False, log=lambda s: None)
    data = torch.load(tmp_path / "run" / "vcm.pt", weights_only=True)
    assert data["changes"]["members"] == 2 == metrics["changes_head"]["members"]
    assert load_weights(tmp_path / "run" / "vcm.pt").changes.members == 2
    # a file from before session 18: one MLP, saved under the name "net", no member count
    train(
        tr,
        val,
        TrainSettings(model=TINY, epochs=1, head_members=1),
        tmp_path / "one",
        progress=False,
        log=lambda s: None,
    )
    one = torch.load(tmp_path / "one" / "vcm.pt", weights_only=True)
    head = load_weights(tmp_path / "one" / "vcm.pt").changes
    del one["changes"]["members"]
    one["changes"]["state_dict"] = {
        k.replace("nets.0.", "net.", 1): v for k, v in one["changes"]["state_dict"].items()
    }
    torch.save(one, tmp_path / "old.pt")
    old = load_weights(tmp_path / "old.pt").changes
    assert old.members == 1
    x = torch.from_numpy(video_changes(val[0].path))[None]
    with torch.inference_mode():
        assert torch.equal(old(x), head(x))
