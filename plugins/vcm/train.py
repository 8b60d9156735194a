"""Training the VCM on a folder-per-class dataset (paper Table II, on a 2-core CPU).

One run lives in an output folder::

    last.pt         model, optimiser, schedule, epoch, history, RNG: resumes a killed run
    best.pt         the best model on validation so far
    vcm.pt          the exported classifier (weights, config, temperature, classes)
    backbone.pt     instead of vcm.pt when pretraining (``targets="activity"``): the network
                    for a classifier to start from (``init``; see :mod:`.pretraining`)
    metrics.json    settings, data sizes, history, validation metrics, calibration
    confusion.png   the validation confusion matrix
    cache/          decoded, downsampled clips (uint8 .npy; ``cache_dir`` puts them elsewhere)

AdamW with linear warm-up and cosine decay per step, label smoothing, early stopping on
validation accuracy (ties broken by validation loss), temperature scaling fitted on the
validation logits after training. Then the demo's changes head (:mod:`.changes`) is fitted
on the training videos and the fused output calibrated on the validation ones; it can also
be fitted beside an earlier file's network alone (:func:`add_changes_head`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mlmd.model import VIDEO_TYPES

from .calibration import expected_calibration_error, fit_pool_weights, fit_temperature
from .changes import (
    LABEL_SMOOTHING,
    MEMBERS,
    PLACE_SCALES,
    ChangesHead,
    count_head_flops,
    demo_reading,
    feature_count,
    fit_changes_head,
    fused_logits,
    video_changes,
)
from .classifier import NUMERIC_PRECISIONS
from .dataset import (
    CACHE_FACTOR,
    Augment,
    VideoItem,
    augment_frames,
    cached_clip,
    eval_indices,
    train_indices,
)
from .model import TimeSformer, VcmConfig, count_flops, count_parameters
from .objects import OBJECT_FEATURES, ObjectReader, ObjectsHead, fit_objects_head
from .pretraining import backbone_record, head_accuracies, load_backbone, multi_head_loss, save_backbone
from .report import confusion_matrix, per_class_recall, write_confusion_png
from .video import normalise

WEIGHTS_FORMAT = 1

#: Temperature scaling is fitted only on at least this many validation videos (5 per
#: video type). On fewer it is noise: the 10-per-type regime's 10 validation videos, all
#: right, drove T to its lower bound (0.5), which on the 300-demo test set doubled the
#: demos whose true type got under 5 % (54 against 27 at T = 1) and raised the NLL from
#: 0.84 to 1.22.
MIN_CALIBRATION_VIDEOS = 25
#: The fused output's weights (network, head) where there are too few videos to fit them:
#: the two experts' log-probabilities averaged (a logarithmic pool whose weights sum to
#: one) rather than summed, since two experts sure of the same wrong type are certain of
#: it summed. With session 14's 10-a-type head, MLM(S) in the simulated cell held 27 of
#: 600 jobs for the operator summed, 22 averaged.
UNCALIBRATED_POOL_WEIGHTS = (0.5, 0.5)


def pool_is_fitted(val_items: Sequence[VideoItem]) -> bool:
    """Whether the validation videos are enough to fit the pool's weights on."""
    return len(val_items) >= MIN_CALIBRATION_VIDEOS


def head_smoothing(val_items: Sequence[VideoItem]) -> float:
    """The changes head's label smoothing (see :func:`fit_head`)."""
    return LABEL_SMOOTHING if pool_is_fitted(val_items) else 0.0


@dataclass(frozen=True)
class TrainSettings:
    """Everything that decides a training run besides the data."""

    model: VcmConfig = field(default_factory=VcmConfig)
    epochs: int = 60
    batch_size: int = 8
    lr: float = 3e-4  # the paper's 5e-4 was for batch 32; 1e-3 stalled the conv stem at chance
    #: the patch embedding (stem) learns at ``lr * stem_lr_scale``: a small CNN learns well
    #: at several times the rate that keeps the attention blocks stable
    stem_lr_scale: float = 1.0
    weight_decay: float = 0.05
    warmup_epochs: int = 3
    label_smoothing: float = 0.1
    patience: int = 20
    val_fraction: float = 0.2
    seed: int = 0
    threads: int = 2
    normalisation: str = "clip"
    augment: Augment = field(default_factory=Augment)
    #: what the network learns: ``video_type`` (the classifier) or ``activity`` (the
    #: attributes of an activity folder, one head each: pretraining, which exports
    #: ``backbone.pt`` instead of ``vcm.pt``)
    targets: str = "video_type"
    #: a backbone file to start from (every weight but the head's), or "" for from scratch
    init: str = ""
    #: ``bfloat16``: the training passes under bfloat16 autocast (weights and optimiser in
    #: float32), 1.5 times as fast on a CPU with native bfloat16 (a 224 px batch of 8 on
    #: one thread: 1.3 s a step against 2.0); validation and export stay float32
    precision: str = "float32"
    #: also fit the demo's changes head (:mod:`.changes`) beside the trained network
    changes: bool = True
    #: the sizes (px) the changes head reads START and END at (:mod:`.places`)
    place_scales: tuple[int, ...] = PLACE_SCALES
    #: how many MLPs the changes head averages (:data:`.changes.MEMBERS`)
    head_members: int = MEMBERS
    #: a cell config whose detector reads the demos' START and END (:mod:`.objects`): an
    #: objects head is fitted beside the changes head; "" for none
    objects_cell: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _with_defaults(saved: dict, defaults: dict) -> dict:
    """Saved settings with the keys added since they were saved at their defaults: a run
    from before a setting existed is the run that setting's default would make."""
    out = dict(saved)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], value)
    return out


def lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def param_groups(model: TimeSformer, settings: TrainSettings) -> list[dict]:
    """AdamW groups: weight decay on matrices and kernels only (not norms, biases, the
    CLS token or the embeddings); the stem's at ``stem_lr_scale`` times the rate. The
    first group is the attention blocks' weights, whose rate the history records."""
    groups: dict[tuple[bool, bool], list] = {(s, d): [] for s in (False, True) for d in (True, False)}
    for name, p in model.named_parameters():
        decays = p.ndim >= 2 and "embed" not in name.split(".")[-1]
        groups[(name.startswith("patch_embed."), decays)].append(p)
    out = []
    for (stem, decays), params in groups.items():
        if params:
            out.append(
                {
                    "params": params,
                    "weight_decay": settings.weight_decay if decays else 0.0,
                    "lr_scale": settings.stem_lr_scale if stem else 1.0,
                }
            )
    return out


class Clips:
    """Cached clips of a list of videos, held in memory, with their labels."""

    def __init__(self, items: Sequence[VideoItem], cfg: VcmConfig, cache_dir: Path, progress=None) -> None:
        self.items = list(items)
        self.labels = np.array([it.label for it in self.items], dtype=np.int64)
        self.clips = []
        for it in self.items:
            self.clips.append(cached_clip(it.path, cfg.frames * CACHE_FACTOR, cfg.image_size, cache_dir))
            if progress:
                progress()

    def __len__(self) -> int:
        return len(self.items)

    def batch(
        self,
        idx: Sequence[int],
        cfg: VcmConfig,
        norm: str,
        rng: np.random.Generator | None,
        aug: Augment,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clips ``idx`` as a network batch for ``cfg``: augmented when ``rng`` is given."""
        xs = []
        frames, ends = cfg.frames, cfg.keeps_ends
        for i in idx:
            clip = self.clips[i]
            if rng is None:
                x = clip[eval_indices(len(clip), frames, ends)]
            else:
                x = augment_frames(clip[train_indices(len(clip), frames, rng, aug, ends)], rng, aug)
            xs.append(normalise(x, norm))
        return torch.from_numpy(np.stack(xs)), torch.from_numpy(self.labels[list(idx)])


class Bar:
    """A one-line progress bar on stderr (a line per update when not a terminal)."""

    def __init__(self, enabled: bool = True, stream=None) -> None:
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def show(self, label: str, done: int, total: int, extra: str = "") -> None:
        if not self.enabled:
            return
        width = 24
        filled = int(width * done / max(1, total))
        text = f"{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} {extra}"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
        elif done >= total:
            self.stream.write(text + "\n")
        self.stream.flush()


def predict_logits(
    model: TimeSformer, clips: Clips, settings: TrainSettings, batch: int = 16
) -> torch.Tensor:
    """Validation logits (no augmentation, segment middles)."""
    model.eval()
    out = []
    with torch.inference_mode():
        for s in range(0, len(clips), batch):
            idx = list(range(s, min(len(clips), s + batch)))
            x, _ = clips.batch(idx, settings.model, settings.normalisation, None, settings.augment)
            out.append(model(x))
    return torch.cat(out) if out else torch.zeros(0, settings.model.num_classes)


def _settings_from_dict(d: dict) -> TrainSettings:
    d = dict(d)
    d["model"] = VcmConfig.from_dict(d["model"])
    aug = {k: tuple(v) if isinstance(v, list) else v for k, v in d["augment"].items()}
    d["augment"] = Augment(**aug)
    if "place_scales" in d:
        d["place_scales"] = tuple(d["place_scales"])
    return TrainSettings(**d)


def train(
    train_items: Sequence[VideoItem],
    val_items: Sequence[VideoItem],
    settings: TrainSettings,
    out: Path,
    resume: bool = True,
    progress: bool = True,
    command: str = "",
    max_steps: int | None = None,
    log: Callable[[str], None] | None = None,
    cache_dir: Path | None = None,
    finish: bool = False,
    heads: dict[str, int] | None = None,
) -> dict:
    """Train, early-stop, calibrate and export; returns the metrics (also in metrics.json).

    With ``settings.targets == "activity"`` the labels are attribute tuples of the
    ``heads`` (name: class count) and the run exports ``backbone.pt`` (pretraining).

    With ``resume`` and an ``out/last.pt`` of the same settings and data, the run goes on
    from that checkpoint. ``finish`` ends a stopped run where it is instead: no more
    epochs, its best checkpoint calibrated and exported. ``max_steps`` stops early (tests).
    """
    if settings.precision not in NUMERIC_PRECISIONS:
        expected = ", ".join(NUMERIC_PRECISIONS)
        raise ValueError(f"precision (--precision): expected one of {expected}, got {settings.precision!r}")
    sizes = _head_sizes(settings, heads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda text: print(text, flush=True))
    torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    bar = Bar(progress)
    cfg = settings.model
    if not train_items:
        raise ValueError("no training videos")
    all_items = list(train_items) + list(val_items)
    n = [0]

    def loaded() -> None:
        n[0] += 1
        bar.show("cache", n[0], len(all_items))

    cache = Path(cache_dir) if cache_dir else out / "cache"
    train_clips = Clips(train_items, cfg, cache, loaded)
    val_clips = Clips(val_items, cfg, cache, loaded)

    model = TimeSformer(cfg)
    if settings.init:
        load_backbone(model, Path(settings.init))
    opt = torch.optim.AdamW(param_groups(model, settings), lr=settings.lr)
    steps_per_epoch = math.ceil(len(train_clips) / settings.batch_size)
    total_steps = steps_per_epoch * settings.epochs
    warmup = steps_per_epoch * settings.warmup_epochs
    data_id = sorted(str(Path(it.path).resolve()) for it in all_items)
    state = {"epoch": 0, "step": 0, "best": None, "best_epoch": -1, "history": [], "stopped": ""}
    rng = np.random.default_rng(settings.seed)

    last = out / "last.pt"
    if resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        if (
            _with_defaults(ck["settings"], TrainSettings().to_dict()) != settings.to_dict()
            or ck["data"] != data_id
        ):
            raise ValueError(
                f"{last}: belongs to a run with other settings or data; use a new --out or --restart"
            )
        model.load_state_dict(ck["model"])
        state = ck["state"]
        if not (finish or state["stopped"] or state["epoch"] >= settings.epochs):
            opt.load_state_dict(ck["optimizer"])  # a run that trains on needs its optimiser
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed {last} at epoch {state['epoch']}")
        if finish and not state["stopped"]:
            state["stopped"] = f"finished_early_at_epoch_{state['epoch']}"
    elif finish:
        raise ValueError(f"{last}: no checkpoint to finish")
    state.setdefault("command", command)

    def save_last() -> None:
        tmp = last.with_suffix(".tmp")
        torch.save(
            {
                "settings": settings.to_dict(),
                "data": data_id,
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "state": state,
                "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            },
            tmp,
        )
        tmp.replace(last)  # atomic: a kill mid-save keeps the previous checkpoint

    started = time.monotonic()
    while state["epoch"] < settings.epochs and not state["stopped"]:
        epoch = state["epoch"]
        model.train()
        order = rng.permutation(len(train_clips))
        losses = []
        for b in range(steps_per_epoch):
            for g in opt.param_groups:
                g["lr"] = settings.lr * g["lr_scale"] * lr_factor(state["step"], total_steps, warmup)
            idx = order[b * settings.batch_size : (b + 1) * settings.batch_size]
            x, y = train_clips.batch(idx, cfg, settings.normalisation, rng, settings.augment)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=settings.precision == "bfloat16"):
                logits = model(x)
            loss = objective_loss(logits.float(), y, sizes, settings.label_smoothing)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            state["step"] += 1
            losses.append(float(loss.detach()))
            bar.show(
                f"epoch {epoch + 1}/{settings.epochs}", b + 1, steps_per_epoch, f"loss {np.mean(losses):.3f}"
            )
            if max_steps is not None and state["step"] >= max_steps:
                break
        record = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "lr": opt.param_groups[0]["lr"]}
        if len(val_clips):
            logits = predict_logits(model, val_clips, settings)
            labels = torch.from_numpy(val_clips.labels)
            record["val_loss"] = float(objective_loss(logits, labels, sizes))
            if sizes:
                accuracies = head_accuracies(logits, labels, sizes)
                record["val_acc_by_head"] = dict(zip(heads or {}, accuracies, strict=True))
                record["val_acc"] = float(np.mean(accuracies))
            else:
                record["val_acc"] = float((logits.argmax(1) == labels).float().mean())
            score = [record["val_acc"], -record["val_loss"]]
        else:
            score = [0.0, -record["train_loss"]]
        state["history"].append(record)
        log(json.dumps(record))
        state["epoch"] = epoch + 1
        if state["best"] is None or score > state["best"]:
            state["best"], state["best_epoch"] = score, epoch + 1
            torch.save(model.state_dict(), out / "best.pt")
        if state["epoch"] - state["best_epoch"] >= settings.patience:
            state["stopped"] = "early_stopping"
        save_last()
        if max_steps is not None and state["step"] >= max_steps:
            break

    model.load_state_dict(torch.load(out / "best.pt", map_location="cpu", weights_only=True))
    metrics = {
        "command": state["command"],
        "settings": settings.to_dict(),
        "data": _data_summary(train_items, val_items),
        "parameters": count_parameters(model),
        "flops": count_flops(cfg),
        "train_seconds_this_session": round(time.monotonic() - started, 1),
        "epochs_run": state["epoch"],
        "best_epoch": state["best_epoch"],
        "stopped_by": state["stopped"] or ("epochs" if state["epoch"] >= settings.epochs else "max_steps"),
        "history": state["history"],
    }
    if settings.init:
        metrics["init"] = backbone_record(Path(settings.init))
    if sizes:
        return _export_backbone(model, settings, heads or {}, val_clips, out, metrics)
    temperature = 1.0
    logits = None
    if len(val_clips):
        logits = predict_logits(model, val_clips, settings)
        if len(val_clips) >= MIN_CALIBRATION_VIDEOS:
            temperature = fit_temperature(logits, torch.from_numpy(val_clips.labels))
        else:
            metrics["temperature_note"] = (
                f"not fitted: {len(val_clips)} validation videos, fewer than {MIN_CALIBRATION_VIDEOS}"
            )
    metrics["temperature"] = temperature
    heads = fit_heads(train_items, val_items, settings, bar) if settings.changes else None
    return _export_classifier(model, settings, temperature, heads, val_items, logits, out, metrics)


@dataclass
class FittedHeads:
    """The heads fitted beside a network, and the validation videos' inputs to them."""

    changes: ChangesHead
    val_changes: np.ndarray
    objects: ObjectsHead | None = None
    val_objects: np.ndarray | None = None


def fit_heads(
    train_items: Sequence[VideoItem], val_items: Sequence[VideoItem], settings: TrainSettings, bar: Bar
) -> FittedHeads:
    """The demo's changes head and, with ``settings.objects_cell``, its objects head, with
    the validation videos' features (each video is decoded once: they serve the fit or
    the pool, and the validation). Both heads learn from the same videos, from the same
    seed, smoothed alike.

    With enough validation videos to fit the pool (:data:`MIN_CALIBRATION_VIDEOS`) they
    are fitted on the training videos alone, with label smoothing, and the pool weighs
    them. With fewer, nothing is fitted on the validation videos but the network's early
    stop, so the heads learn from them too, without label smoothing: the experts are
    averaged, and a smoothed head's capped certainty handed the decision to the network,
    the weaker expert at 10 a type (session 16: 75% against the head's 91% on 300 test
    demos; fused 92% smoothed, 96% not)."""
    features = changes_features(train_items, bar, settings.place_scales)
    val_features = changes_features(val_items, bar, settings.place_scales)
    objects = val_objects = None
    if settings.objects_cell:
        objects, val_objects = objects_features(train_items, val_items, Path(settings.objects_cell), bar)
    items = list(train_items)
    if not pool_is_fitted(val_items):
        features, items = np.concatenate([features, val_features]), [*items, *val_items]
        if objects is not None:
            objects = np.concatenate([objects, val_objects])
    labels = [it.label for it in items]
    smoothing = head_smoothing(val_items)
    members, seed = settings.head_members, settings.seed
    head = fit_changes_head(
        features,
        labels,
        len(VIDEO_TYPES),
        seed,
        label_smoothing=smoothing,
        place_scales=settings.place_scales,
        members=members,
    )
    if objects is None:
        return FittedHeads(head, val_features)
    objects_head = fit_objects_head(objects, labels, len(VIDEO_TYPES), seed, smoothing, members)
    return FittedHeads(head, val_features, objects_head, val_objects)


def objects_features(
    train_items: Sequence[VideoItem], val_items: Sequence[VideoItem], cell: Path, bar: Bar
) -> tuple[np.ndarray, np.ndarray]:
    """(training, validation) videos' :func:`.objects.demo_objects`, read by ``cell``'s detector."""
    videos = [it.path for it in (*train_items, *val_items)]
    with ObjectReader(cell) as reader:
        rows = reader.read_all(videos, lambda done, total: bar.show("objects", done, total))
    return rows[: len(train_items)], rows[len(train_items) :]


def changes_features(
    items: Sequence[VideoItem], bar: Bar, place_scales: Sequence[int] = PLACE_SCALES
) -> np.ndarray:
    """(N, :func:`.changes.feature_count`) change features of videos, START and END read at
    ``place_scales``, each decoded as a job decodes its demo."""
    rows = []
    for k, it in enumerate(items):
        rows.append(video_changes(it.path, place_scales))
        bar.show("changes", k + 1, len(items))
    return np.stack(rows) if rows else np.zeros((0, feature_count(place_scales)), np.float32)


def _export_classifier(
    model: TimeSformer,
    settings: TrainSettings,
    temperature: float,
    heads: FittedHeads | None,
    val_items: Sequence[VideoItem],
    logits: torch.Tensor | None,
    out: Path,
    metrics: dict,
) -> dict:
    """Validate what the file will classify with (the network, fused with the heads when
    there are any, that sum calibrated again), write ``vcm.pt``, metrics and confusion."""
    pool_weights = objects_weights = UNCALIBRATED_POOL_WEIGHTS
    if logits is not None:
        labels = np.array([it.label for it in val_items])
        lighting = [it.lighting for it in val_items]
        final, final_t = logits, temperature
        if heads is not None:
            metrics["validation_timesformer"] = evaluation(logits, labels, temperature, lighting)
            network_log_p = F.log_softmax(logits / temperature, dim=1)
            with torch.inference_mode():
                head_logits = heads.changes(torch.from_numpy(heads.val_changes))
                objects_logits = (
                    None if heads.objects is None else heads.objects(torch.from_numpy(heads.val_objects))
                )
            y = torch.from_numpy(labels)
            if pool_is_fitted(val_items):
                pool_weights = fit_pool_weights(network_log_p, demo_reading(head_logits), y)
            final, final_t = fused_logits(network_log_p, head_logits, pool_weights), 1.0
            if objects_logits is not None:
                metrics["validation_without_objects"] = evaluation(final, labels, final_t, lighting)
                if pool_is_fitted(val_items):
                    objects_weights = fit_pool_weights(
                        network_log_p, demo_reading(head_logits, objects_logits), y
                    )
                final = fused_logits(network_log_p, head_logits, objects_weights, objects_logits)
        metrics["validation"] = evaluation(final, labels, final_t, lighting)
        write_confusion_png(
            out / "confusion.png",
            confusion_matrix(labels, final.argmax(1).numpy(), len(VIDEO_TYPES)),
            VIDEO_TYPES,
        )
    if heads is not None:
        fitted_on = "training videos" if pool_is_fitted(val_items) else "training and validation videos"
        metrics["changes_head"] = {
            "parameters": count_parameters(heads.changes),
            "flops": count_head_flops(heads.changes),
            "features": heads.changes.features,
            "place_scales": list(heads.changes.place_scales),
            "members": heads.changes.members,
            "pool_weights": list(pool_weights),
            "fitted_on": fitted_on,
            "label_smoothing": head_smoothing(val_items),
        }
        if heads.objects is not None:
            metrics["objects_head"] = {
                "parameters": count_parameters(heads.objects),
                "flops": count_head_flops(heads.objects),
                "features": OBJECT_FEATURES,
                "members": heads.objects.members,
                "pool_weights": list(objects_weights),
                "cell": settings.objects_cell,
                "fitted_on": fitted_on,
            }
        if not pool_is_fitted(val_items) and val_items:
            metrics["validation_note"] = (
                "the heads were fitted on the validation videos too (too few to fit the pool"
                " on), so the fused validation figures are not held out; validation_timesformer is"
            )
    export(model, settings, temperature, out / "vcm.pt", metrics, heads, pool_weights, objects_weights)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def add_changes_head(
    base: Path,
    train_items: Sequence[VideoItem],
    val_items: Sequence[VideoItem],
    out: Path,
    seed: int = 0,
    threads: int = 2,
    cache_dir: Path | None = None,
    command: str = "",
    progress: bool = True,
    place_scales: Sequence[int] = PLACE_SCALES,
    head_members: int = MEMBERS,
    objects_cell: str = "",
) -> dict:
    """A trained classifier file (``base``, e.g. a shipped ``vcm.pt``) with a changes head
    fitted beside its network, which is kept as it is: ``out/vcm.pt`` and its metrics. A
    head the base has already is replaced; the new one reads START and END at
    ``place_scales`` and averages ``head_members`` MLPs. With ``objects_cell`` (a cell
    config) an objects head is fitted beside it, on what that cell's detector reads.

    ``train_items`` should be what the base network was trained on and ``val_items`` what
    it was not (its run's split: the same data, seed and fraction), since the fused output
    is calibrated on them."""
    from .classifier import load_weights
    from .ship import manifest_path, sha256

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(threads)
    bar = Bar(progress)
    # the network alone: a head the base may have (an older one) is replaced
    loaded = load_weights(Path(base), head=False)
    settings = TrainSettings(
        model=loaded.config,
        normalisation=loaded.normalisation,
        seed=seed,
        threads=threads,
        place_scales=tuple(place_scales),
        head_members=head_members,
        objects_cell=objects_cell,
    )
    val_clips = Clips(val_items, loaded.config, Path(cache_dir) if cache_dir else out / "cache")
    logits = predict_logits(loaded.model, val_clips, settings) if len(val_clips) else None
    described = manifest_path(Path(base))
    base_manifest = json.loads(described.read_text()) if described.is_file() else {}
    metrics = {
        "command": command,
        # what decides this run: the head's seed; the network's own settings are the base's
        "settings": {
            "seed": seed,
            "threads": threads,
            "place_scales": list(place_scales),
            "head_members": head_members,
            "objects_cell": objects_cell,
            "model": loaded.config.to_dict(),
        },
        "data": _data_summary(train_items, val_items),
        "parameters": count_parameters(loaded.model),
        "flops": count_flops(loaded.config),
        "temperature": loaded.temperature,
        "base": {"weights": str(base), "sha256": sha256(Path(base)), "manifest": base_manifest},
    }
    for key in ("epochs_run", "best_epoch", "stopped_by"):
        metrics[key] = base_manifest.get(key)
    if "pretraining" in base_manifest:
        metrics["init"] = base_manifest["pretraining"]
    heads = fit_heads(train_items, val_items, settings, bar)
    return _export_classifier(
        loaded.model, settings, loaded.temperature, heads, val_items, logits, out, metrics
    )


def _head_sizes(settings: TrainSettings, heads: dict[str, int] | None) -> list[int]:
    """The class counts of the heads when pretraining ([] for the classifier)."""
    if settings.targets == "video_type":
        return []
    if settings.targets != "activity":
        raise ValueError(f"targets: expected video_type or activity, got {settings.targets!r}")
    if not heads or sum(heads.values()) != settings.model.num_classes:
        raise ValueError(f"activity targets need heads whose classes sum to num_classes, got {heads!r}")
    return list(heads.values())


def objective_loss(
    logits: torch.Tensor, labels: torch.Tensor, sizes: Sequence[int], label_smoothing: float = 0.0
) -> torch.Tensor:
    """Cross-entropy of the video type, or the mean of the heads' when ``sizes`` is given."""
    if sizes:
        return multi_head_loss(logits, labels, sizes, label_smoothing)
    return F.cross_entropy(logits, labels, label_smoothing=label_smoothing)


def _export_backbone(
    model: TimeSformer,
    settings: TrainSettings,
    heads: dict[str, int],
    val_clips: Clips,
    out: Path,
    metrics: dict,
) -> dict:
    """Pretraining's end: the heads' validation accuracies and ``backbone.pt``."""
    validation: dict = {"videos": len(val_clips)}
    if len(val_clips):
        logits = predict_logits(model, val_clips, settings)
        labels = torch.from_numpy(val_clips.labels)
        accuracies = head_accuracies(logits, labels, list(heads.values()))
        validation["accuracy_by_head"] = dict(zip(heads, accuracies, strict=True))
        validation["accuracy"] = float(np.mean(accuracies))
        exact = torch.ones(len(labels), dtype=torch.bool)
        for i, part in enumerate(torch.split(logits, list(heads.values()), dim=1)):
            exact &= part.argmax(1) == labels[:, i]
        validation["all_heads_right"] = float(exact.float().mean())
    metrics["validation"] = validation
    metrics["attributes"] = heads
    save_backbone(model, heads, out / "backbone.pt", validation)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def evaluation(logits: torch.Tensor, labels: np.ndarray, temperature: float, lighting: Sequence[str]) -> dict:
    """Accuracy, per-class recall, NLL and ECE before and after temperature, by lighting."""
    pred = logits.argmax(1).numpy()
    y = torch.from_numpy(np.asarray(labels))
    probs = F.softmax(logits / temperature, dim=1)
    res = {
        "videos": len(labels),
        "accuracy": float((pred == labels).mean()) if len(labels) else 0.0,
        "recall": per_class_recall(labels, pred, VIDEO_TYPES),
        "nll": float(F.cross_entropy(logits, y)),
        "nll_calibrated": float(F.cross_entropy(logits / temperature, y)),
        "ece": expected_calibration_error(F.softmax(logits, 1), y),
        "ece_calibrated": expected_calibration_error(probs, y),
        "confusion": confusion_matrix(labels, pred, len(VIDEO_TYPES)).tolist(),
    }
    light = np.asarray(lighting)
    for cond in sorted(set(lighting)):
        m = light == cond
        res[f"accuracy_{cond}"] = float((pred[m] == labels[m]).mean())
    return res


def export(
    model: TimeSformer,
    settings: TrainSettings,
    temperature: float,
    path: Path,
    metrics: dict,
    heads: FittedHeads | None = None,
    pool_weights: tuple[float, float] = (1.0, 1.0),
    objects_pool_weights: tuple[float, float] = (1.0, 1.0),
) -> None:
    """The classifier file: everything needed to classify, nothing to resume training."""
    changes = objects = None
    if heads is not None:
        changes = {
            "state_dict": heads.changes.state_dict(),
            "features": heads.changes.features,
            "place_scales": list(heads.changes.place_scales),
            "members": heads.changes.members,
            "pool_weights": list(pool_weights),
        }
        if heads.objects is not None:
            objects = {
                "state_dict": heads.objects.state_dict(),
                "features": OBJECT_FEATURES,
                "members": heads.objects.members,
                "pool_weights": list(objects_pool_weights),
            }
    torch.save(
        {
            "changes": changes,
            "objects": objects,
            "format": WEIGHTS_FORMAT,
            "classes": list(VIDEO_TYPES),
            "config": settings.model.to_dict(),
            "normalisation": settings.normalisation,
            "temperature": float(temperature),
            "state_dict": model.state_dict(),
            "validation": metrics.get("validation", {}),
        },
        path,
    )


def _data_summary(train_items: Sequence[VideoItem], val_items: Sequence[VideoItem]) -> dict:
    def count(items: Sequence[VideoItem]) -> dict:
        c: dict[str, int] = {}
        for it in items:
            key = f"{it.video_type}/{it.lighting}"
            c[key] = c.get(key, 0) + 1
        return dict(sorted(c.items()))

    return {
        "train": len(train_items),
        "val": len(val_items),
        "train_by_type": count(train_items),
        "val_by_type": count(val_items),
    }
