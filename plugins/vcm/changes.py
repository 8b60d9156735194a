"""The demo's changes: a second, small head beside the TimeSformer that reads how the
scene changed over the whole demo, not the eight frames the network sees.

Eight frames 1.2 s apart show the hand at a few moments; they do not show how many
objects were moved, which is what tells a rearrangement (every object to a new spot,
two regions of the table changed per object) from a follow-motion demo (one object, two
regions), or a same-shape demo (2-3 objects into one container) from a simple one (one
object). The TimeSformer trained on 40 demos a type confuses exactly those pairs. The
key-frame finder's shrunk samples (:func:`mlmd.keyframes.demo_motion`, about 10 a
second, shared with DETECT; durations in seconds at the demo's true sample rate, so a
15 fps demo's 7.5 samples a second read as a 30 fps demo's 10) answer it directly; with
START and END read again at a higher resolution, for about 7 ms a demo (read at 256 and
320 px both, 21: session 17, a slow hour):

- the motion of every sample over the noise floor, the share of the table changed since
  START and still to change before END, each averaged over ``BINS`` uniform segments of the
  demo (so any length and frame rate gives the same vector);
- how many separate regions differ between START and END (one-hot, 0 to ``MAX_REGIONS``),
  the share of the table that differs, and how many PAUSE moments the finder found;
- the demo's still moments (:func:`still_features`): how many last half a second and
  0.8 s and how long the longest does (the operator holds still at each shown position,
  tasks 4 and 6; a grasp is shorter), in how many an object stands apart from the hand
  where it is neither at START nor at END (an intermediate position), and how many
  separate times the changed regions settled into their END state (one per carry);
- where the moved objects went, on the table or into a container, read from START and
  END at a higher resolution (:mod:`.places`), at each of the sizes the head was fitted
  with (its ``place_scales``, recorded in the weights).

The head is a one-hidden-layer MLP on those numbers, standardised by the training set's
statistics. Its log-probabilities and the TimeSformer's calibrated ones are added, each
with its own weight fitted on the validation videos (a weighted product of the two
experts, :func:`.calibration.fit_pool_weights`; the 40-a-type file weighs the head 1.4
times the network), or averaged where there are too few of them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mlmd.keyframes import DemoMotion, change_level, changed, demo_motion, still_runs
from mlmd.video import DecodedDemo

from .places import ANALYSIS_PX, PLACE_FEATURES, place_features, places_at, scale

BINS = 16
MAX_REGIONS = 8
#: a changed region smaller than this (pixels of the 96 px shrunk frame) is noise
MIN_REGION_PX = 6
MAX_PAUSES = 8
#: a still moment this long (s) or longer may be a position held for the camera
HELD_S = (0.5, 0.8)
#: a region has left its START state for good once under this share of it differs from END
SETTLED_SHARE = 0.3
#: settle times further apart than this (s) are separate carries
CARRY_GAP_S = 0.4
STILL_FEATURES = len(HELD_S) + 3
MOTION_FEATURES = 3 * BINS + (MAX_REGIONS + 1) + 2
#: the sizes (px) START and END are read at (:mod:`.places`) unless a head says otherwise:
#: the weights files from before session 17 read them at ANALYSIS_PX alone
PLACE_SCALES = (ANALYSIS_PX,)
HIDDEN = 64
#: how many MLPs a head is, each fitted from its own seed, their probabilities averaged. At
#: 10 a type, five: 97.8 / 97.2 / 96.2% on three 200-300 demo sets, one: 97.2 / 97.1 / 95.8%
#: over 10 seeds (session 18): mostly the seed's luck averaged out
MEMBERS = 5
#: the head's label smoothing where a fitted pool weighs it (see :func:`.train.fit_head`)
LABEL_SMOOTHING = 0.1


def feature_count(place_scales: Sequence[int] = PLACE_SCALES) -> int:
    """How many numbers :func:`demo_changes` gives with START and END read at ``place_scales``."""
    return MOTION_FEATURES + STILL_FEATURES + PLACE_FEATURES * len(place_scales)


def checked_scales(place_scales: Sequence[int]) -> tuple[int, ...]:
    """``place_scales`` as a tuple, each size checked (ValueError: none, or one out of range)."""
    scales = tuple(place_scales)
    if not scales:
        raise ValueError("the changes head needs at least one size to read START and END at")
    for px in scales:
        scale(px)
    return scales


def demo_changes(demo: DecodedDemo, place_scales: Sequence[int] = PLACE_SCALES) -> np.ndarray:
    """The feature vector (:func:`feature_count` numbers, float32) of one decoded demo, START
    and END read at each of ``place_scales``."""
    found = demo_motion(demo)
    places = [place_features(p) for p in places_at(demo.bgr(0), demo.bgr(-1), place_scales)]
    return np.concatenate([motion_features(found), still_features(found), *places])


def motion_features(found: DemoMotion) -> np.ndarray:
    """The ``MOTION_FEATURES`` numbers of a demo's motion: the binned curves, the START to
    END regions (one-hot), the share changed and the PAUSE count."""
    small = found.small
    first, last = small[0], small[-1]
    curves = np.stack(
        [np.log1p(found.motion / found.threshold), changed_share(small, first), changed_share(small, last)]
    )
    regions = np.zeros(MAX_REGIONS + 1)
    regions[min(changed_regions(first, last), MAX_REGIONS)] = 1.0
    scalars = [100.0 * changed(last, first), min(len(found.pauses), MAX_PAUSES) / 4.0]
    return np.concatenate([binned(curves, BINS).ravel(), regions, scalars]).astype(np.float32)


def still_features(found: DemoMotion) -> np.ndarray:
    """The ``STILL_FEATURES`` numbers of a demo's still moments (between its first and last
    stills): how many last each of ``HELD_S`` or longer, the longest (s), in how many an
    object stands apart from the hand in a place that is neither START's nor END's, and how
    many separate times the START to END regions settled (see the module docstring)."""
    small = found.small
    first, last = small[0], small[-1]
    level_first, level_last = change_level(first), change_level(last)
    runs = [(a, b) for a, b in still_runs(found.motion, found.threshold, 2) if a > 0 and b < len(small)]
    lengths = np.array([(b - a) / found.sample_fps for a, b in runs])
    held = [int(np.sum(lengths >= s)) for s in HELD_S]
    # regions of a still frame that differ from both START and END: the hand and arm are
    # one, an object at an intermediate place another
    middles = [small[(a + b - 1) // 2] for a, b in runs]
    apart = sum(
        len(_regions((np.abs(f - first) > level_first) & (np.abs(f - last) > level_last))[1]) >= 2
        for f in middles
    )
    settled = min(settle_events(small, found.sample_fps), 8)
    return np.array([*(n / 4 for n in held), lengths.max(initial=0.0), apart / 4, settled / 4], np.float32)


def _regions(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 8-connected regions of a boolean mask: their label image and the labels of
    those of at least ``MIN_REGION_PX`` (smaller ones are noise)."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return labels, 1 + np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= MIN_REGION_PX)


def settle_events(small: Sequence[np.ndarray], sample_fps: float) -> int:
    """How many separate times (``CARRY_GAP_S`` apart, at ``sample_fps`` samples a second)
    the regions that differ between the first and last frames took their final state for
    good: about one a carry."""
    first, last = small[0], small[-1]
    labels, kept = _regions(np.abs(first - last) > change_level(first))
    frames = np.stack(small)
    level = change_level(last)
    settled = []
    for k in kept:
        region = labels == k
        differs = np.mean(np.abs(frames[:, region] - last[region]) > level, axis=1)
        unsettled = np.flatnonzero(differs > SETTLED_SHARE)
        settled.append(unsettled[-1] + 1 if len(unsettled) else 0)
    if not settled:
        return 0
    gaps = np.diff(np.sort(settled)) / sample_fps
    return 1 + int(np.sum(gaps > CARRY_GAP_S))


def changed_share(frames: Sequence[np.ndarray], reference: np.ndarray) -> np.ndarray:
    """For each shrunk frame, the share of its pixels that differ from ``reference`` by
    more than the reference's own contrast-relative level (the key-frame finder's
    measure, its level taken once, from the reference). Frame by frame in OpenCV: numpy's
    whole-stack arithmetic took six times as long, most of it in fresh temporary memory."""
    level = change_level(reference)
    return np.array([np.count_nonzero(cv2.absdiff(f, reference) > level) for f in frames]) / reference.size


def binned(curves: np.ndarray, bins: int) -> np.ndarray:
    """(C, N) curves averaged over ``bins`` uniform segments of N: (C, bins)."""
    n = curves.shape[1]
    edges = np.linspace(0, n, bins + 1)
    out = np.empty((curves.shape[0], bins))
    for b in range(bins):
        a = min(int(edges[b]), n - 1)
        z = max(a + 1, int(edges[b + 1]))
        out[:, b] = curves[:, a:z].mean(axis=1)
    return out


def changed_regions(a: np.ndarray, b: np.ndarray) -> int:
    """How many separate regions differ between two shrunk frames (by the key-frame
    finder's contrast-relative measure): an object moved leaves two, where it was and where
    it is."""
    return len(_regions(np.abs(a - b) > change_level(a))[1])


class MemberAverage(nn.Module):
    """A head on a fixed number of features: standardised by the training set's statistics,
    then the average of ``members`` small MLPs' probabilities, each fitted from its own seed
    (:func:`fit_members`). Its output is log-probabilities when it has several members, the
    one MLP's logits when it has one (the same after a softmax)."""

    def __init__(
        self,
        features: int,
        classes: int,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        members: int = 1,
    ) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"a head needs at least one member, not {members}")
        self.register_buffer("mean", torch.zeros(features) if mean is None else torch.as_tensor(mean).float())
        self.register_buffer("std", torch.ones(features) if std is None else torch.as_tensor(std).float())
        self.nets = nn.ModuleList(member_net(features, classes) for _ in range(members))

    @property
    def members(self) -> int:
        return len(self.nets)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = (features - self.mean) / self.std
        if self.members == 1:
            return self.nets[0](x)
        log_p = torch.stack([F.log_softmax(net(x), dim=-1) for net in self.nets])
        return torch.logsumexp(log_p, dim=0) - math.log(self.members)


class ChangesHead(MemberAverage):
    """Video-type log-probabilities from a demo's change features, START and END read at
    ``place_scales`` (what :meth:`read` computes)."""

    def __init__(
        self,
        classes: int,
        place_scales: Sequence[int] = PLACE_SCALES,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        members: int = 1,
    ) -> None:
        scales = checked_scales(place_scales)
        super().__init__(feature_count(scales), classes, mean, std, members)
        self.place_scales = scales

    @property
    def features(self) -> int:
        """How many numbers the head reads."""
        return feature_count(self.place_scales)

    def read(self, demo: DecodedDemo) -> np.ndarray:
        """The head's input from a decoded demo."""
        return demo_changes(demo, self.place_scales)


def member_net(features: int, classes: int) -> nn.Module:
    """One member of a head: a one-hidden-layer MLP."""
    return nn.Sequential(nn.Linear(features, HIDDEN), nn.GELU(), nn.Dropout(0.2), nn.Linear(HIDDEN, classes))


def fit_changes_head(
    features: np.ndarray,
    labels: Sequence[int],
    classes: int,
    seed: int,
    steps: int = 600,
    label_smoothing: float = LABEL_SMOOTHING,
    place_scales: Sequence[int] = PLACE_SCALES,
    members: int = MEMBERS,
) -> ChangesHead:
    """Train a head of ``members`` MLPs on (N, :func:`feature_count`) features read at
    ``place_scales``, full batch (a few seconds each for 200 demos); member ``i`` from seed
    ``seed + i`` (so a one-member head is the head fitted from ``seed``).

    ``label_smoothing`` caps how sure the head can be; see :func:`.train.fit_head` for
    when it is 0."""
    x = np.asarray(features, np.float32)
    if x.ndim != 2 or x.shape[1] != feature_count(place_scales):
        raise ValueError(
            f"features of shape {tuple(x.shape)}: expected (N, {feature_count(place_scales)}) "
            f"for START and END read at {tuple(place_scales)} px"
        )
    head = ChangesHead(classes, place_scales, members=members)
    return fit_members(head, x, labels, seed, steps, label_smoothing)


def fit_members(
    head: MemberAverage,
    features: np.ndarray,
    labels: Sequence[int],
    seed: int,
    steps: int = 600,
    label_smoothing: float = LABEL_SMOOTHING,
) -> MemberAverage:
    """``head`` (its member count and classes set) fitted on (N, F) features: its
    standardisation from them, then each member, full batch, member ``i`` from seed
    ``seed + i``. Returned in eval mode."""
    x = torch.as_tensor(np.asarray(features, np.float32))
    y = torch.as_tensor(np.asarray(labels, np.int64))
    std = x.std(0)
    # a feature the training demos never varied (a region count none of them had) is
    # not scaled up: standardised by its ~0 spread, a demo that has it read as certain
    std = torch.where(std > 1e-6, std + 1e-3, torch.ones_like(std))
    head.mean.copy_(x.mean(0))
    head.std.copy_(std)
    z = (x - head.mean) / head.std
    classes = head.nets[0][-1].out_features
    for i in range(head.members):
        torch.manual_seed(seed + i)
        net = member_net(z.shape[1], classes)
        # weight decay 0.1: a head fitted on 40 demos (10 a type) generalised better than at 0.01
        opt = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=0.1)
        net.train()
        for _ in range(steps):
            opt.zero_grad()
            F.cross_entropy(net(z), y, label_smoothing=label_smoothing).backward()
            opt.step()
        head.nets[i] = net
    return head.eval()


def fused_logits(
    network_log_p: torch.Tensor,
    head_logits: torch.Tensor,
    weights: tuple[float, float] = (1.0, 1.0),
    objects_logits: torch.Tensor | None = None,
) -> torch.Tensor:
    """The two experts' weighted product as logits: the network's calibrated
    log-probabilities and the demo's reading (:func:`demo_reading`), times ``weights``
    (network, reading)."""
    return weights[0] * network_log_p + weights[1] * demo_reading(head_logits, objects_logits)


def demo_reading(head_logits: torch.Tensor, objects_logits: torch.Tensor | None = None) -> torch.Tensor:
    """The second expert's log-probabilities: the changes head's, or with the demo's
    objects read (:mod:`.objects`) the average of its and the objects head's. Averaged, the
    two heads are one expert, so the pool stays one of two whose weights 40 validation
    videos can fit."""
    reading = F.log_softmax(head_logits, dim=-1)
    if objects_logits is None:
        return reading
    return (reading + F.log_softmax(objects_logits, dim=-1)) / 2


def count_head_flops(head: MemberAverage) -> int:
    """The head's FLOPs, a multiply-add counted as two as :func:`.model.count_flops` does
    (standardising; each member's hidden layer, its GELU and output layer; the average)."""
    n, classes = head.mean.numel(), head.nets[0][-1].out_features
    member = 2 * n * HIDDEN + 8 * HIDDEN + 2 * HIDDEN * classes
    average = 0 if head.members == 1 else 4 * head.members * classes
    return 2 * n + head.members * member + average


def video_changes(video: Path, place_scales: Sequence[int] = PLACE_SCALES) -> np.ndarray:
    """The feature vector of a demo video, decoded as a job decodes it."""
    from mlmd.video import decode

    return demo_changes(decode(video), place_scales)
