"""Demonstration videos: the hand enters, reaches, grasps, carries, releases and leaves.

A :class:`DemoScript` is the timeline of one demo: straight-ish minimum-jerk moves of the
hand's grasp point with a sideways bow, short pauses to grasp and release, and (task 4)
a step back at each position so the camera sees the object there. The script gives the
hand and every object at any time; rendering a frame is then a pure function of time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .hand import Demonstrator, HandPose, hand_layers
from .layouts import TaskLayout
from .render import HAND_ID, Frame, Renderer
from .scene import PlacedObject

FPS_CHOICES = (15.0, 20.0, 24.0, 25.0, 30.0)
MAX_DURATION_S = 10.0
_UNDER_PALM = 0.012  # gap from the palm's plane down to a carried object's top (m)
_CARRY_CLEARANCE = 0.07  # a carried object's bottom clears the table by at least this much (m)


@dataclass(frozen=True)
class Segment:
    """The hand's grasp point moves from ``p0`` to ``p1`` over [t0, t1] with a sideways bow
    of ``arc`` metres; the grip goes from ``g0`` to ``g1``; ``carried`` rides along,
    turning from ``yaw0`` to ``yaw1``."""

    t0: float
    t1: float
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    g0: float = 0.0
    g1: float = 0.0
    carried: int | None = None
    yaw0: float = 0.0
    yaw1: float = 0.0
    arc: float = 0.0


@dataclass(frozen=True)
class Carry:
    """When one transfer happened (s) and between which poses."""

    object_id: int
    start: float
    pick: float
    place: float
    end: float
    pause: float | None
    source: PlacedObject
    target: PlacedObject
    container_id: int | None


@dataclass
class DemoScript:
    """The timeline of one demo over the layout's initial objects."""

    layout: TaskLayout
    demonstrator: Demonstrator
    segments: list[Segment]
    carries: list[Carry]
    duration: float
    #: (time, object) events: from this time on the object rests at this pose
    rests: list[tuple[float, PlacedObject]] = field(default_factory=list)

    def objects_at(self, t: float) -> tuple[list[PlacedObject], HandPose | None]:
        """Every object and the hand at time ``t`` (None before it enters or after it left)."""
        current = {o.id: o for o in self.layout.objects}
        for when, obj in self.rests:
            if when <= t:
                current[obj.id] = obj
        seg = next((s for s in self.segments if s.t0 <= t < s.t1), None)
        if seg is None:
            return list(current.values()), None
        tau = (t - seg.t0) / (seg.t1 - seg.t0)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5  # minimum jerk
        p0, p1 = np.asarray(seg.p0), np.asarray(seg.p1)
        p = p0 + (p1 - p0) * s
        d = (p1 - p0)[:2]
        if seg.arc and np.linalg.norm(d) > 1e-6:
            perp = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            p[:2] += perp * seg.arc * math.sin(math.pi * s)
        grip = seg.g0 + (seg.g1 - seg.g0) * s
        if seg.carried is not None:
            obj = current[seg.carried]
            yaw = seg.yaw0 + (seg.yaw1 - seg.yaw0) * s
            current[obj.id] = obj.moved(p[0], p[1], yaw, p[2] - _UNDER_PALM - obj.height)
        return list(current.values()), HandPose((float(p[0]), float(p[1]), float(p[2])), float(grip))


def _angle_to(a: float, b: float) -> float:
    """b expressed as the nearest equivalent angle to a."""
    return a + (b - a + math.pi) % (2 * math.pi) - math.pi


#: How far the hand steps back from a demonstrated position to hold still (m). The fingers
#: reach 8 cm past the grasp point and, 16 cm above the table, look half as large again to
#: the camera: at 13 cm the hand still covered or touched the object in 14 of 110 pauses
#: (tasks 4 and 6, seeds 0-19), at 20 cm in none.
PAUSE_STEP_BACK_M = 0.20


def plan_demo(layout: TaskLayout, rng: np.random.Generator, who: Demonstrator) -> DemoScript:
    """A natural-looking timeline for the layout's transfers, between 2 and ~10 s long."""
    speed = float(rng.uniform(0.22, 0.5))  # m/s of the grasp point over long moves
    centre = np.array([0.40, 0.0])
    out_dir = np.asarray(who.shoulder[:2]) - centre
    out_dir /= np.linalg.norm(out_dir)
    entry = np.array([*(centre + out_dir * 0.5), 0.16])
    segments: list[Segment] = []
    carries: list[Carry] = []
    rests: list[tuple[float, PlacedObject]] = []
    objects = {o.id: o for o in layout.objects}
    t = float(rng.uniform(0.2, 0.6))  # the empty scene first
    here = entry.copy()

    def move(to, dur=None, **kw) -> None:
        nonlocal t, here
        to = np.asarray(to, dtype=float)
        dist = float(np.linalg.norm(to - here))
        if dur is None:
            dur = max(0.3, dist / speed) * float(rng.uniform(0.9, 1.15))
        arc = kw.pop("arc", float(rng.uniform(-0.25, 0.25)) * dist if dist > 0.05 else 0.0)
        segments.append(Segment(t, t + dur, tuple(here), tuple(to), arc=arc, **kw))  # type: ignore[arg-type]
        t += dur
        here = to

    walls = max((o.top for o in layout.objects if o.is_container), default=0.0)
    for tr in layout.transfers:
        obj, target = objects[tr.object_id], tr.target
        start = t
        grasp_z = obj.top + _UNDER_PALM
        move((obj.x, obj.y, grasp_z + 0.06))
        move((obj.x, obj.y, grasp_z), dur=float(rng.uniform(0.25, 0.4)), arc=0.0)
        move(here, dur=float(rng.uniform(0.15, 0.35)), g0=0.0, g1=1.0, arc=0.0)
        pick = t
        carry_z = max(walls, obj.top) + _CARRY_CLEARANCE + obj.height + _UNDER_PALM
        yaw1 = _angle_to(obj.yaw, target.yaw)
        hold = {"g0": 1.0, "g1": 1.0, "carried": obj.id}
        move(
            (obj.x, obj.y, carry_z),
            dur=float(rng.uniform(0.25, 0.4)),
            yaw0=obj.yaw,
            yaw1=obj.yaw,
            arc=0.0,
            **hold,
        )
        move((target.x, target.y, carry_z), yaw0=obj.yaw, yaw1=yaw1, **hold)
        place_z = target.z + obj.height + _UNDER_PALM
        move(
            (target.x, target.y, place_z),
            dur=float(rng.uniform(0.25, 0.4)),
            yaw0=yaw1,
            yaw1=yaw1,
            arc=0.0,
            **hold,
        )
        move(here, dur=float(rng.uniform(0.15, 0.3)), g0=1.0, g1=0.0, arc=0.0)
        place = t
        rests.append((place, target))
        objects[obj.id] = target
        move((target.x, target.y, place_z + 0.05), dur=float(rng.uniform(0.2, 0.35)), arc=0.0)
        end = t
        pause = None
        if tr.pause:
            # step back towards the demonstrator so the object shows, and hold still
            back = np.array([*(here[:2] + out_dir * PAUSE_STEP_BACK_M), 0.16])
            move(back, dur=float(rng.uniform(0.35, 0.5)), arc=0.0)
            hold_s = float(rng.uniform(0.6, 1.1))
            pause = t + hold_s / 2
            move(here, dur=hold_s, arc=0.0)
        carries.append(Carry(obj.id, start, pick, place, end, pause, obj, target, tr.container_id))
    move(entry)
    duration = t + float(rng.uniform(0.4, 0.9))  # the final arrangement, hand gone
    script = DemoScript(layout, who, segments, carries, duration, rests)
    if duration > MAX_DURATION_S:
        script = _rescaled(script, MAX_DURATION_S / duration)
    return script


def _rescaled(script: DemoScript, k: float) -> DemoScript:
    """The same demo performed faster (times scaled by ``k``)."""
    from dataclasses import replace

    segs = [replace(s, t0=s.t0 * k, t1=s.t1 * k) for s in script.segments]
    carries = [
        replace(
            c,
            start=c.start * k,
            pick=c.pick * k,
            place=c.place * k,
            end=c.end * k,
            pause=c.pause * k if c.pause is not None else None,
        )
        for c in script.carries
    ]
    rests = [(when * k, o) for when, o in script.rests]
    return DemoScript(script.layout, script.demonstrator, segs, carries, script.duration * k, rests)


def frame_count(script: DemoScript, fps: float) -> int:
    return math.ceil(script.duration * fps)


def render_demo(
    script: DemoScript, renderer: Renderer, fps: float
) -> Iterator[tuple[Frame, list[PlacedObject]]]:
    """Every frame of the demo at ``fps`` with the objects' poses in it."""
    height = float(renderer.camera.centre[2])
    for i in range(frame_count(script, fps)):
        objects, hand = script.objects_at(i / fps)
        extra = hand_layers(hand, script.demonstrator, renderer.look, height) if hand else []
        yield renderer.render(objects, extra), objects


def hand_in_view(frame: Frame) -> bool:
    return bool((frame.ids == HAND_ID).any())
