"""Ground truth of a synthetic demo and job, as JSON-serialisable frozen dataclasses.

Poses are in the robot base frame (m, rad); boxes are (x1, y1, x2, y2) pixels of the
visible part of an object; frames are 0-based indices into the demo video.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .hand import Demonstrator
from .layouts import Goal
from .render import Look
from .scene import PlacedObject, inside


@dataclass(frozen=True)
class ObjectTruth:
    """One object of a scene: class, category, pose, size and where the camera sees it.

    ``position`` is the centre of the top face (what a detector reports), ``z`` the
    bottom's height; ``pixel_centre`` the projection of ``position``; ``box`` the visible
    pixels' bounding box (None when nothing of it is visible); ``in_container`` the id of
    the container it lies in.
    """

    id: int
    class_name: str
    category: str
    position: tuple[float, float, float]
    z: float
    yaw: float
    scale: float
    height: float
    colour: tuple[float, float, float]
    box: tuple[int, int, int, int] | None
    pixel_centre: tuple[float, float]
    in_container: int | None = None

    def placed(self) -> PlacedObject:
        x, y, _ = self.position
        return PlacedObject(
            self.id, self.class_name, x, y, self.yaw, self.scale, self.height, self.colour, self.z
        )


@dataclass(frozen=True)
class SceneTruth:
    """Every object of one view and the look it was rendered with."""

    objects: tuple[ObjectTruth, ...]
    look: Look

    def by_id(self, ident: int) -> ObjectTruth:
        for o in self.objects:
            if o.id == ident:
                return o
        raise KeyError(f"no object {ident} in this scene")


@dataclass(frozen=True)
class PickPlaceTruth:
    """One carry in the demo. ``start_frame``: the hand starts towards the object;
    ``pick_frame``: it is grasped; ``place_frame``: released; ``end_frame``: the hand has
    lifted off (the baseline's first and last frames are start and end)."""

    object_id: int
    start_frame: int
    pick_frame: int
    place_frame: int
    end_frame: int
    pick: tuple[float, float, float]
    place: tuple[float, float, float]
    container_id: int | None


@dataclass(frozen=True)
class KeyFrame:
    """A frame a prompt needs: ``initial``, ``final`` (task 2's arrangement), ``pause``
    (task 4's positions) or ``after_place`` (task 6's containers in order)."""

    frame: int
    purpose: str
    object_id: int | None = None


@dataclass(frozen=True)
class GroundTruth:
    """Everything known about one synthetic demo and the job built from it."""

    task: int
    video_type: str
    seed: int
    lighting: str
    nouns: tuple[str, ...]
    fps: float
    frame_count: int
    width: int
    height: int
    demonstrator: Demonstrator
    demo_initial: SceneTruth
    demo_final: SceneTruth
    object_ids: tuple[int, ...]
    #: per frame, per object of ``object_ids``: (x, y, z, yaw) of its bottom centre
    frame_poses: tuple[tuple[tuple[float, float, float, float], ...], ...]
    hand_visible: tuple[bool, ...]
    picks: tuple[PickPlaceTruth, ...]
    key_frames: tuple[KeyFrame, ...]
    container_order: tuple[int, ...]
    scene_moved: bool
    current_scene: SceneTruth
    goals: tuple[Goal, ...]

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.fps

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    def save(self, path: Path) -> None:
        path.write_text(self.to_json())

    @staticmethod
    def load(path: Path) -> GroundTruth:
        return from_dict(json.loads(Path(path).read_text()))


def from_dict(data: Mapping[str, Any]) -> GroundTruth:
    """Rebuild a :class:`GroundTruth` from its JSON form."""

    def scene(d: Mapping[str, Any]) -> SceneTruth:
        objs = tuple(
            ObjectTruth(
                **{
                    **o,
                    "position": tuple(o["position"]),
                    "colour": tuple(o["colour"]),
                    "box": tuple(o["box"]) if o["box"] is not None else None,
                    "pixel_centre": tuple(o["pixel_centre"]),
                }
            )
            for o in d["objects"]
        )
        look = dict(d["look"])
        for key in ("white_balance", "table_tone", "table_phase"):
            look[key] = tuple(look[key])
        return SceneTruth(objs, Look(**look))

    who = dict(data["demonstrator"])
    for key in ("skin", "sleeve", "shoulder"):
        who[key] = tuple(who[key])
    return GroundTruth(
        task=data["task"],
        video_type=data["video_type"],
        seed=data["seed"],
        lighting=data["lighting"],
        nouns=tuple(data["nouns"]),
        fps=data["fps"],
        frame_count=data["frame_count"],
        width=data["width"],
        height=data["height"],
        demonstrator=Demonstrator(**who),
        demo_initial=scene(data["demo_initial"]),
        demo_final=scene(data["demo_final"]),
        object_ids=tuple(data["object_ids"]),
        frame_poses=tuple(tuple(tuple(p) for p in f) for f in data["frame_poses"]),
        hand_visible=tuple(data["hand_visible"]),
        picks=tuple(
            PickPlaceTruth(**{**p, "pick": tuple(p["pick"]), "place": tuple(p["place"])})
            for p in data["picks"]
        ),
        key_frames=tuple(KeyFrame(**k) for k in data["key_frames"]),
        container_order=tuple(data["container_order"]),
        scene_moved=data["scene_moved"],
        current_scene=scene(data["current_scene"]),
        goals=tuple(
            Goal(**{**g, "position": tuple(g["position"]) if g["position"] is not None else None})
            for g in data["goals"]
        ),
    )


# --------------------------------------------------------------------------- success


def goal_met(goal: Goal, scene: SceneTruth, final: Mapping[int, tuple[float, float, float]]) -> bool:
    """Whether ``goal`` holds when each object id of ``scene`` ends at ``final[id]`` =
    (x, y, yaw); objects not in ``final`` stayed where ``scene`` has them."""

    def placed(ident: int) -> PlacedObject:
        o = scene.by_id(ident).placed()
        if ident in final:
            x, y, yaw = final[ident]
            o = o.moved(x, y, yaw, o.z)
        return o

    if goal.kind == "visit":
        raise ValueError("a visit goal depends on the order of releases; use succeeded(..., releases)")
    obj = placed(goal.object_id)
    if goal.kind in ("inside", "not_inside"):
        assert goal.target_id is not None
        result = inside(obj.outline(), placed(goal.target_id).inner_outline())
        return result if goal.kind == "inside" else not result
    assert goal.position is not None
    distance = math.hypot(obj.x - goal.position[0], obj.y - goal.position[1])
    if goal.kind in ("at", "stays"):
        return distance <= goal.tolerance
    if goal.kind == "clear":
        return distance >= goal.tolerance
    raise ValueError(f"unknown goal kind {goal.kind!r}")


def succeeded(
    truth: GroundTruth,
    final: Mapping[int, tuple[float, float, float]],
    releases: Sequence[tuple[int, tuple[float, float, float]]] = (),
) -> bool:
    """The paper's success for a job: every goal holds for the final object poses.

    ``releases`` lists, in execution order, each (object id, (x, y, yaw)) where the robot
    put an object down; ``visit`` goals (task 6) must be met by releases in their order.
    """
    return _visits_met(truth, releases) and all(
        goal_met(g, truth.current_scene, final) for g in truth.goals if g.kind != "visit"
    )


def _visits_met(truth: GroundTruth, releases: Sequence[tuple[int, tuple[float, float, float]]]) -> bool:
    pending = [g for g in truth.goals if g.kind == "visit"]
    for ident, (x, y, yaw) in releases:
        if not pending:
            break
        goal = pending[0]
        if ident != goal.object_id or goal.target_id is None:
            continue
        obj = truth.current_scene.by_id(ident).placed().moved(x, y, yaw)
        if any(inside(obj.outline(), host.placed().inner_outline()) for host in _visit_hosts(truth, goal)):
            pending.pop(0)
    return not pending


def _visit_hosts(truth: GroundTruth, goal: Goal) -> list[ObjectTruth]:
    """The containers that meet a visit goal: its target and, once the scene has been
    rearranged, every container of the target's class but the object's own home. The
    prompt shows a container by its image and containers of one class look alike, so
    after a rearrangement no reading of the demo can tell such look-alikes apart; in an
    unmoved scene their places do, and only the target counts."""
    target = truth.current_scene.by_id(goal.target_id)
    if not truth.scene_moved:
        return [target]
    home = {g.target_id for g in truth.goals if g.kind == "inside" and g.object_id == goal.object_id}
    return [
        o
        for o in truth.current_scene.objects
        if o.id == target.id or (o.class_name == target.class_name and o.id not in home)
    ]


def placement_error(truth: GroundTruth, final: Mapping[int, tuple[float, float, float]]) -> float:
    """Eq. 3's EID for one job: mean distance (m) between each moved object's centre and
    the centre of the container or position it had to reach."""
    errors = []
    for g in truth.goals:
        if g.object_id not in final:
            continue
        x, y, _ = final[g.object_id]
        if g.kind == "inside" and g.target_id is not None:
            target = truth.current_scene.by_id(g.target_id)
            tx, ty = final.get(g.target_id, target.position)[:2]
        elif g.kind == "at" and g.position is not None:
            tx, ty = g.position
        else:
            continue
        errors.append(math.hypot(x - tx, y - ty))
    return float(np.mean(errors)) if errors else float("nan")
