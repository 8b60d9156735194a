"""The demonstrator's hand and arm as the top-down camera sees them.

A right hand, palm down, hangs from a shoulder outside the view; the elbow follows from
two-link inverse kinematics in the vertical plane through shoulder and wrist. The hand
is placed by its *grasp point*, the spot under the knuckles where a carried object sits,
so the carried object is always under the palm and fingers (the hand occludes it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .render import HAND_ID, Layer, Look, horizontal

# Skin tones (sRGB 0..1) from light to dark; a demonstrator is a blend of two neighbours.
_SKIN = ((0.93, 0.78, 0.68), (0.85, 0.66, 0.54), (0.72, 0.52, 0.40), (0.55, 0.38, 0.27), (0.36, 0.24, 0.18))
_SLEEVES = (
    (0.10, 0.12, 0.35),
    (0.85, 0.85, 0.86),
    (0.15, 0.15, 0.16),
    (0.55, 0.10, 0.12),
    (0.25, 0.40, 0.25),
    (0.45, 0.55, 0.70),
    (0.60, 0.50, 0.35),
)


@dataclass(frozen=True)
class Demonstrator:
    """How a demonstrator looks: skin and sleeve colours, hand size, sleeve length (0 bare
    forearm, 1 sleeve to the wrist) and the shoulder's position in the base frame."""

    skin: tuple[float, float, float]
    sleeve: tuple[float, float, float]
    size: float
    sleeve_length: float
    shoulder: tuple[float, float, float]


def sample_demonstrator(rng: np.random.Generator, view_centre: tuple[float, float]) -> Demonstrator:
    """A random demonstrator standing opposite the robot or at one side of the table."""
    i = int(rng.integers(len(_SKIN) - 1))
    t = float(rng.random())
    skin = tuple(float((1 - t) * a + t * b) for a, b in zip(_SKIN[i], _SKIN[i + 1], strict=True))
    sleeve = tuple(
        float(np.clip(c + rng.uniform(-0.05, 0.05), 0, 1)) for c in _SLEEVES[int(rng.integers(len(_SLEEVES)))]
    )
    # +x is the far side from the robot; the demonstrator stands there or at a side.
    side = float(rng.choice([0.0, math.pi / 2, -math.pi / 2], p=[0.6, 0.2, 0.2])) + rng.uniform(-0.3, 0.3)
    distance = rng.uniform(0.45, 0.55)
    cx, cy = view_centre
    shoulder = (cx + distance * math.cos(side), cy + distance * math.sin(side), float(rng.uniform(0.24, 0.3)))
    return Demonstrator(
        skin=skin,  # type: ignore[arg-type]
        sleeve=sleeve,  # type: ignore[arg-type]
        size=float(rng.uniform(0.88, 1.12)),
        sleeve_length=float(rng.choice([0.0, rng.uniform(0.3, 0.8), 1.0])),
        shoulder=shoulder,  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class HandPose:
    """Where the hand is: its grasp point (base frame, palm height as z) and its grip
    (0 open, 1 closed)."""

    grasp: tuple[float, float, float]
    grip: float


def _quad_layer(a: np.ndarray, b: np.ndarray, wa: float, wb: float, colour, shade: float) -> Layer:
    """A flat strip from a to b (3-D), wa and wb wide at its ends, tilted along its length."""
    axis = b - a
    side = np.array([-axis[1], axis[0], 0.0])
    side /= np.linalg.norm(side) + 1e-12
    corners = np.array([a + side * wa / 2, b + side * wb / 2, b - side * wb / 2, a - side * wa / 2])
    normal = np.cross(axis, side)
    if normal[2] < 0:
        normal = -normal
    return Layer([corners], albedo=colour, shade=shade, ident=HAND_ID, point=a.copy(), normal=normal)


def _elbow(shoulder: np.ndarray, wrist: np.ndarray, upper: float, fore: float, ceiling: float) -> np.ndarray:
    d = wrist - shoulder
    dist = float(np.linalg.norm(d))
    u = d / (dist + 1e-12)
    if dist >= upper + fore - 1e-6:
        elbow = shoulder + u * dist * upper / (upper + fore)
    else:
        a = (upper**2 - fore**2 + dist**2) / (2 * dist)
        h = math.sqrt(max(upper**2 - a**2, 0.0))
        up = np.array([0.0, 0.0, 1.0]) - u * u[2]
        up /= np.linalg.norm(up) + 1e-12
        elbow = shoulder + u * a + up * h
    elbow[2] = min(elbow[2], ceiling)
    return elbow


def _capsule(base: np.ndarray, direction: np.ndarray, length: float, width: float) -> np.ndarray:
    """A finger's outline (2-D): a strip with a rounded tip."""
    left = np.array([-direction[1], direction[0]])
    tip = base + direction * (length - width / 2)
    arc = [
        tip + width / 2 * (math.cos(a) * left + math.sin(a) * direction) for a in np.linspace(0, math.pi, 7)
    ]
    return np.array([base - left * width / 2, *arc[::-1], base + left * width / 2])[::-1]


def hand_layers(pose: HandPose, who: Demonstrator, look: Look, camera_height: float) -> list[Layer]:
    """The faces of the arm and hand for one frame (upper arm, forearm, palm, fingers, thumb)."""
    s = who.size
    g = float(np.clip(pose.grip, 0, 1))
    grasp = np.asarray(pose.grasp, dtype=float)
    shoulder = np.asarray(who.shoulder, dtype=float)
    heading = grasp[:2] - shoulder[:2]
    heading /= np.linalg.norm(heading) + 1e-12
    left = np.array([-heading[1], heading[0]])
    z = grasp[2]
    palm_c = grasp[:2] - heading * 0.035 * s
    wrist = np.array([*(palm_c - heading * 0.05 * s), z + 0.012])
    elbow = _elbow(shoulder, wrist, 0.29 * s, 0.26 * s, camera_height - 0.08)
    top = look.ambient + look.diffuse * math.sin(look.light_elevation)
    layers = [_quad_layer(shoulder, elbow, 0.10 * s, 0.085 * s, who.sleeve, 0.95 * top)]
    cuff = elbow + (wrist - elbow) * who.sleeve_length
    if who.sleeve_length > 0:
        layers.append(_quad_layer(elbow, cuff, 0.085 * s, 0.07 * s, who.sleeve, 0.95 * top))
    if who.sleeve_length < 1:
        layers.append(_quad_layer(cuff, wrist, 0.07 * s, 0.056 * s, who.skin, top))
    # palm: a rounded rectangle (superellipse) in the hand's frame
    a = np.linspace(0, 2 * math.pi, 28, endpoint=False)
    cu, su = np.cos(a), np.sin(a)
    fwd = 0.047 * s * np.sign(cu) * np.abs(cu) ** 0.6
    lat = 0.042 * s * np.sign(su) * np.abs(su) ** 0.6
    palm = palm_c + np.outer(fwd, heading) + np.outer(lat, left)
    layers.append(horizontal([palm], z + 0.004, albedo=who.skin, shade=top, ident=HAND_ID))
    fingers = []
    for lateral, length, spread in (
        (0.026, 0.068, 0.12),
        (0.009, 0.077, 0.04),
        (-0.009, 0.073, -0.04),
        (-0.026, 0.057, -0.12),
    ):
        angle = spread * (1 - g)
        direction = math.cos(angle) * heading + math.sin(angle) * left
        knuckle = palm_c + heading * 0.038 * s + left * lateral * s
        fingers.append(_capsule(knuckle, direction, length * s * (1 - 0.45 * g), 0.017 * s))
    finger_colour = tuple(0.94 * c for c in who.skin)
    layers.append(horizontal(fingers, z - 0.002 - 0.008 * g, albedo=finger_colour, shade=top, ident=HAND_ID))
    thumb_angle = 0.95 - 0.5 * g
    thumb_dir = math.cos(thumb_angle) * heading + math.sin(thumb_angle) * left
    thumb = _capsule(palm_c - heading * 0.01 * s + left * 0.035 * s, thumb_dir, 0.06 * s, 0.021 * s)
    layers.append(horizontal([thumb], z - 0.003 - 0.006 * g, albedo=finger_colour, shade=top, ident=HAND_ID))
    return layers
