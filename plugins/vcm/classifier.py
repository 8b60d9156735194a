"""The ``vcm`` demo classifier: a trained TimeSformer file -> calibrated task labels.

Settings (cell config ``stages.classifier.settings``):

* ``weights``: path of a ``vcm.pt`` written by ``mlmd train vcm`` (default: the shipped file)
* ``views``: test-time views averaged (1, 2, 4 or 8: the clip, then turned by half and
  quarter turns, then mirrored; training saw all eight); default 1. Each view is one more
  clip through the network, batched together
* ``precision``: ``auto`` (default), ``float32`` or ``bfloat16``: the convolutional stem,
  two thirds of the network's time, in bfloat16 (see ``model.Bfloat16Stem``; a clip here,
  normalisation included: 41 -> 34 ms on two threads, 53 -> 42 on one, 7-15 ms less as the
  machine varies). ``auto`` takes bfloat16 where the CPU computes it natively (AMX or
  AVX512-BF16 in ``/proc/cpuinfo``), float32 elsewhere: emulated, it is slower. The
  probabilities move by bfloat16's rounding, so ``mlmd bench vcm --precision`` measures both
* ``read_objects_below``: for weights with an objects head (below), the demo's objects
  are waited for only when the network and the changes head together give the top video
  type less than this probability (default 1: always). In a job they are detected beside
  CLASSIFY for DETECT anyway: what a lower value saves is CLASSIFY's wait where the others
  are already sure (a 5 s demo here: 75 ms against 92; the detection still shares the
  CPU), not the job's time. At 0.99 ``vcm.pt`` waits for 19-31% of demos and classified
  900 test demos as reading them always; ``vcm_s.pt``, whose two are averaged, is sure and
  wrong more often: of 600 cell jobs one more was held for the operator
* ``threads``: torch intra-op threads (default 1). The runner detects the scene and the
  demo's START and END beside the classifier (``jobs.detect_beside_classify``), so the
  other core is busy: two threads stall when anything holds it (28 ms to over 1 s a clip
  with a training run beside it), and on 40 paired bench jobs one thread made the whole
  job 32 ms faster (median). Alone on an idle machine two threads are 7-8 ms faster a clip

Weights with an objects head (:mod:`.objects`, ``mlmd train vcm --cell``) also read the
demo's START and END as the cell's detector saw them: the runner hands them over
(``reads_demo_objects``; :class:`mlmd.components.DemoClassifier`) from DETECT's work
beside CLASSIFY, and the classifier waits for them after its network and changes head
(or only where those leave it unsure: ``read_objects_below``).
Without them (not detected beside it, or their detection failed) the file classifies by
the network and the changes head alone, with their own pool weights.

Tasks 1 and 3 share the ``simple_manipulation`` video type; the job decides: novel
nouns given -> task 3, else task 1. Whether a label is confident enough is the runner's
call (``jobs.min_task_confidence``); this returns the honest, temperature-scaled
probabilities of all five video types.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mlmd.components import Component, ComponentContext, StageError
from mlmd.config import ConfigError
from mlmd.model import VIDEO_TYPES, Demo, JobRequest, ObservedDemo, TaskLabel, task_of_video_type

if TYPE_CHECKING:  # torch is imported only when a classifier is configured
    from mlmd.video import DecodedDemo

    from .changes import ChangesHead
    from .objects import ObjectsHead

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "vcm.pt"
#: what a network can be run or trained in; the classifier also takes ``auto``
NUMERIC_PRECISIONS = ("float32", "bfloat16")
PRECISIONS = ("auto", *NUMERIC_PRECISIONS)
#: /proc/cpuinfo flags of CPUs that compute bfloat16 natively
NATIVE_BFLOAT16_FLAGS = ("amx_bf16", "avx512_bf16")
#: the demo's objects are waited for when the network and the changes head together are
#: less sure than this (1: always; see ``read_objects_below`` above)
DEFAULT_READ_OBJECTS_BELOW = 1.0
SETTINGS = ("weights", "threads", "views", "precision", "read_objects_below")
#: passes on a blank clip at activation: after two, a pass takes its steady time
WARM_UP_PASSES = 2
#: test-time views by count: (quarter turns, mirrored) of each; the camera looks straight
#: down, so every one of them is a demo the training augmentation could have made
VIEWS = {
    1: ((0, False),),
    2: ((0, False), (2, False)),
    4: ((0, False), (1, False), (2, False), (3, False)),
    8: tuple((t, m) for m in (False, True) for t in range(4)),
}


def view(x, turns: int, mirror: bool):
    """Clips (B, T, C, H, W) turned by ``turns`` quarter turns, then mirrored left-right."""
    import torch

    x = torch.rot90(x, turns, dims=(3, 4)) if turns else x
    return x.flip(4) if mirror else x


@dataclass
class LoadedModel:
    """A classifier file in memory."""

    model: object
    config: object
    classes: tuple[str, ...]
    temperature: float
    normalisation: str
    #: the demo's changes head (:mod:`.changes`) and the weights (network, head) of the
    #: fused output; None: the TimeSformer alone
    changes: ChangesHead | None = None
    pool_weights: tuple[float, float] = (1.0, 1.0)
    #: the demo's objects head (:mod:`.objects`) and the weights (network, the two heads'
    #: average) of the output fused with it; None: the demo's objects are not read
    objects: ObjectsHead | None = None
    objects_pool_weights: tuple[float, float] = (1.0, 1.0)


def load_weights(path: Path, head: bool = True) -> LoadedModel:
    """Read a ``vcm.pt``; ConfigError (naming the file) when it is not one. With ``head``
    False its changes head, if any, is left unread (the network alone)."""
    import torch

    from .model import TimeSformer, VcmConfig

    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "stages.classifier.settings.weights", "weights file not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        cfg = VcmConfig.from_dict(data["config"])
        model = TimeSformer(cfg)
        model.load_state_dict(data["state_dict"])
        changes, pool_weights = None, (1.0, 1.0)
        objects, objects_weights = None, (1.0, 1.0)
        if head and data.get("changes") is not None:
            changes, pool_weights = _changes_head(path, data["changes"], cfg.num_classes)
            if data.get("objects") is not None:
                objects, objects_weights = _objects_head(path, data["objects"], cfg.num_classes)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(
            path,
            "stages.classifier.settings.weights",
            f"not a VCM weights file written by 'mlmd train vcm' ({exc})",
        ) from exc
    classes = tuple(data["classes"])
    unknown = [c for c in classes if c not in VIDEO_TYPES]
    if unknown or len(classes) != cfg.num_classes:
        raise ConfigError(
            path, "stages.classifier.settings.weights", f"classes {classes} are not video types"
        )
    model.eval()
    return LoadedModel(
        model,
        cfg,
        classes,
        float(data.get("temperature", 1.0)),
        str(data.get("normalisation", "clip")),
        changes,
        pool_weights,
        objects,
        objects_weights,
    )


def _objects_head(path: Path, saved: dict, classes: int) -> tuple[ObjectsHead, tuple[float, float]]:
    """The objects head of a weights file and the pool weights of the output fused with it;
    ConfigError when it reads other features than this mlmd computes."""
    from .objects import OBJECT_FEATURES, ObjectsHead

    if saved.get("features") != OBJECT_FEATURES:
        raise ConfigError(
            path,
            "stages.classifier.settings.weights",
            f"its objects head reads {saved.get('features')} numbers of a demo's objects, this mlmd "
            f"computes {OBJECT_FEATURES}: fit a new one with "
            f"'mlmd train vcm DATA --base {path} --cell CELL ...'",
        )
    return _with_weights(ObjectsHead(classes, members=int(saved["members"])), saved["state_dict"], saved)


def _changes_head(path: Path, saved: dict, classes: int) -> tuple[ChangesHead, tuple[float, float]]:
    """The changes head of a weights file and its pool weights; ConfigError when the head
    reads other features than this mlmd computes (a file from before session 15). A file
    from before session 17 names no ``place_scales``: it read START and END at the one
    size there was then."""
    from .changes import PLACE_SCALES, ChangesHead, checked_scales, feature_count

    where = "stages.classifier.settings.weights"
    try:
        scales = checked_scales(int(px) for px in saved.get("place_scales", PLACE_SCALES))
    except (TypeError, ValueError) as exc:
        raise ConfigError(path, where, f"its changes head's place_scales: {exc}") from None
    if saved.get("features") != feature_count(scales):
        raise ConfigError(
            path,
            where,
            f"its changes head reads {saved.get('features', 59)} features of a demo, this mlmd "
            f"computes {feature_count(scales)} at {scales} px: fit a new head beside its network "
            f"with 'mlmd train vcm DATA --base {path} ...' (its manifest names the data and the split)",
        )
    members = int(saved.get("members", 1))
    state = saved["state_dict"]
    if "members" not in saved:  # a one-MLP head from before session 18: its keys name no member
        state = {k.replace("net.", "nets.0.", 1) if k.startswith("net.") else k: v for k, v in state.items()}
    return _with_weights(ChangesHead(classes, scales, members=members), state, saved)


def _with_weights(head, state: dict, saved: dict):
    """A head of a weights file with its state loaded, in eval mode, and the pool weights
    (network, head) the file fused it with."""
    head.load_state_dict(state)
    head.eval()
    a, b = saved["pool_weights"]
    return head, (float(a), float(b))


def native_bfloat16(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether this machine's CPU computes bfloat16 natively (no cpuinfo: it does not)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    lines = [line for line in text.splitlines() if line.startswith("flags")]
    flags = lines[0].split(":", 1)[1].split() if lines else []
    return any(flag in flags for flag in NATIVE_BFLOAT16_FLAGS)


def resolved_precision(precision: str) -> str:
    """``auto`` made ``bfloat16`` or ``float32`` for this machine; the others as given."""
    if precision != "auto":
        return precision
    return "bfloat16" if native_bfloat16() else "float32"


class VcmClassifier(Component):
    """TimeSformer demo classifier (the paper's VCM)."""

    def __init__(self, settings: Mapping[str, object]) -> None:
        self.weights = Path(str(settings.get("weights") or DEFAULT_WEIGHTS)).expanduser()
        threads = settings.get("threads", 1)
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise ConfigError(
                None, "stages.classifier.settings.threads", f"expected a positive integer, got {threads!r}"
            )
        views = settings.get("views", 1)
        if views not in VIEWS or isinstance(views, bool):
            raise ConfigError(
                None, "stages.classifier.settings.views", f"expected one of {sorted(VIEWS)}, got {views!r}"
            )
        precision = settings.get("precision", "auto")
        if precision not in PRECISIONS:
            raise ConfigError(
                None,
                "stages.classifier.settings.precision",
                f"expected one of {', '.join(PRECISIONS)}, got {precision!r}",
            )
        below = settings.get("read_objects_below", DEFAULT_READ_OBJECTS_BELOW)
        if not isinstance(below, (int, float)) or isinstance(below, bool) or not 0.0 < below <= 1.0:
            raise ConfigError(
                None,
                "stages.classifier.settings.read_objects_below",
                f"expected a probability in (0, 1] (1: always read them), got {below!r}",
            )
        unknown = set(settings) - set(SETTINGS)
        if unknown:
            raise ConfigError(
                None,
                "stages.classifier.settings",
                f"unknown settings {sorted(unknown)}; expected {', '.join(SETTINGS)}",
            )
        self.read_objects_below = float(below)
        self.threads = threads
        self.views = views
        self.precision = resolved_precision(str(precision))
        self.loaded: LoadedModel | None = None

    def configure(self) -> None:
        import torch

        from .model import Bfloat16Stem

        torch.set_num_threads(self.threads)
        loaded = load_weights(self.weights)
        if self.precision == "bfloat16":
            loaded.model.patch_embed = Bfloat16Stem(loaded.model.patch_embed).eval()
        self.loaded = loaded

    def activate(self) -> None:
        """Run the network twice on a blank clip: torch's first passes at a new input size
        take 0.8 and 0.3 s here (the CPU kernels are chosen and their memory laid out)
        against 30-80 ms after, a cost the first job after a start would pay."""
        if self.loaded is None:
            self.configure()
        assert self.loaded is not None
        cfg = self.loaded.config
        blank = np.zeros((cfg.frames, cfg.image_size, cfg.image_size, 3), np.uint8)
        still = objects = None
        if self.loaded.changes is not None:
            still = np.zeros(self.loaded.changes.features, np.float32)
        if self.loaded.objects is not None:
            from .objects import OBJECT_FEATURES

            objects = np.zeros(OBJECT_FEATURES, np.float32)
        for _ in range(WARM_UP_PASSES):
            self.probabilities_of(blank, still, objects)

    def _clip_of(self, decoded: DecodedDemo) -> np.ndarray:
        """The clip from the demo as the core decodes it once for all stages
        (:mod:`mlmd.video`: the samples nearest each segment's middle)."""
        import cv2

        from .video import letterbox, sample_indices

        cfg = self._loaded().config
        wanted = sample_indices(decoded.frame_count, cfg.frames, ends=cfg.keeps_ends)
        # letterboxed, then turned to RGB: the same pixels as the other way round (the
        # resize is per channel), with the channel swap on a 224 px frame, not a 640 px one
        frames = (letterbox(decoded.bgr(decoded.nearest_sample(int(i))), cfg.image_size) for i in wanted)
        return np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in frames])

    def _changes_of(self, decoded: DecodedDemo) -> np.ndarray | None:
        head = self._loaded().changes
        return None if head is None else head.read(decoded)

    def inputs(self, video: Path, frame_count: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """What the network reads of a video file: the clip, and the change features when
        the weights have a changes head (then the whole demo is decoded, as in a job)."""
        from .video import probe, read_frames, sample_indices

        loaded = self._loaded()
        if loaded.changes is not None:
            from mlmd.video import decode

            decoded = decode(video)
            return self._clip_of(decoded), self._changes_of(decoded)
        cfg = loaded.config
        count = frame_count if frame_count and frame_count > 0 else probe(video)[0]
        if count <= 0:
            raise StageError(f"{video}: reports no frames")
        return read_frames(
            video, sample_indices(count, cfg.frames, ends=cfg.keeps_ends), cfg.image_size
        ), None

    def probabilities(
        self,
        video: Path,
        frame_count: int | None = None,
        observed: Callable[[], ObservedDemo | None] | None = None,
    ) -> dict[str, float]:
        """Calibrated probability of each of the five video types for one video; with
        ``observed``, as :meth:`classify` takes it, its objects are read too."""
        if self._loaded().changes is None:
            return self.probabilities_of(*self.inputs(video, frame_count))
        from mlmd.video import decode

        return self._read(decode(video), observed)

    def _read(
        self, decoded: DecodedDemo, observed: Callable[[], ObservedDemo | None] | None
    ) -> dict[str, float]:
        """The probabilities of a decoded demo: the network first, the demo's changes
        after (in a job the key-frame finder, beside CLASSIFY, shrinks the samples they are
        read from meanwhile), its objects last, as they are detected beside it too."""
        p = self._network(self._clip_of(decoded))
        changes = self._changes_of(decoded)
        probs = self._fused(p, changes)
        # 1 reads them always, a fused output that rounds to certainty included
        sure = self.read_objects_below < 1.0 and max(probs.values()) >= self.read_objects_below
        if observed is None or self._loaded().objects is None or sure:
            return probs
        from .objects import demo_objects

        seen = observed()
        return probs if seen is None else self._fused(p, changes, demo_objects(seen))

    @property
    def reads_demo_objects(self) -> bool:
        """Whether these weights read the demo's START and END as detected: the runner then
        hands them to :meth:`classify` (see :class:`mlmd.components.DemoClassifier`)."""
        return self._loaded().objects is not None

    def _loaded(self) -> LoadedModel:
        if self.loaded is None:
            self.configure()
        assert self.loaded is not None
        return self.loaded

    def probabilities_of(
        self, clip: np.ndarray, changes: np.ndarray | None = None, objects: np.ndarray | None = None
    ) -> dict[str, float]:
        """Calibrated probabilities for a clip already sampled: uint8 (frames, size, size, 3),
        the demo's change features for weights with a changes head, and its objects'
        features where they were read (None: the output without them)."""
        return self._fused(self._network(clip), changes, objects)

    def _network(self, clip: np.ndarray):
        """The network's calibrated probabilities (a tensor), every test-time view averaged."""
        import torch

        from .video import normalise

        loaded = self._loaded()
        if torch.get_num_threads() != self.threads:  # torch's count is the process's: another
            torch.set_num_threads(self.threads)  # component (a learned detector) may have set its own
        x = torch.from_numpy(normalise(clip, loaded.normalisation)).unsqueeze(0)
        x = torch.cat([view(x, turns, mirror) for turns, mirror in VIEWS[self.views]])
        with torch.inference_mode():
            return torch.softmax(loaded.model(x) / loaded.temperature, dim=1).mean(dim=0)

    def _fused(self, p, changes: np.ndarray | None, objects: np.ndarray | None = None) -> dict[str, float]:
        """The network's probabilities ``p`` fused with the changes head's (when the weights
        have one) and the objects head's (when they have one and ``objects`` were read),
        as a dict over the video types."""
        import torch

        loaded = self._loaded()
        if loaded.changes is not None:
            if changes is None:
                raise StageError("vcm: these weights read the demo's changes, and none were given")
            from .changes import fused_logits

            def row(values: np.ndarray) -> torch.Tensor:
                return torch.from_numpy(np.asarray(values, np.float32)).unsqueeze(0)

            with torch.inference_mode():
                head = loaded.changes(row(changes))[0]
                weights, objects_logits = loaded.pool_weights, None
                if loaded.objects is not None and objects is not None:
                    weights, objects_logits = loaded.objects_pool_weights, loaded.objects(row(objects))[0]
                fused = fused_logits(torch.log(p.clamp_min(1e-12)), head, weights, objects_logits)
                p = torch.softmax(fused, dim=0)
        probs = {vt: 0.0 for vt in VIDEO_TYPES}
        for name, value in zip(loaded.classes, p.double().numpy(), strict=True):
            probs[name] = float(value)
        return probs

    def classify(
        self, demo: Demo, job: JobRequest, observed: Callable[[], ObservedDemo | None] | None = None
    ) -> TaskLabel:
        from mlmd.video import decode

        probs = self._read(decode(demo.video), observed)
        video_type = max(probs, key=probs.__getitem__)
        try:
            task = task_of_video_type(video_type, job)
        except ValueError as exc:  # weights trained on classes of their own
            raise StageError(f"vcm: {exc}") from None
        return TaskLabel(task=task, video_type=video_type, probabilities=probs)


def make_classifier(context: ComponentContext) -> VcmClassifier:
    return VcmClassifier(context.settings)
