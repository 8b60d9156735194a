"""The renderer of the optical platform as the cell camera sees it: RGB, depth and ids.

Geometry is exact: every face is a planar polygon in the base frame, projected with the
cell's pinhole model and depth-tested per pixel, where a pixel's depth is the distance
along the optical axis at which its ray meets the face's plane (what a RealSense reports).
Objects are prisms drawn as a few horizontal slices (their sides) under their top face.
Appearance is a :class:`Look` (lighting, table texture, white balance, blur, noise),
drawn once per scene or video so frames of one video share it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from mlmd.shapes import LETTER_STROKES

from .camera import CameraModel
from .scene import CONTAINER_FLOOR, PlacedObject

HAND_ID = 1000  # the id buffer's value on hand and arm pixels; objects have id + 1, the table 0
LIGHTINGS = ("bright", "dim")
TABLE_KINDS = ("breadboard", "cutting_mat", "wood")
_SUBPIXEL = 4  # fillPoly fixed-point bits, so edges land within 1/16 pixel


@dataclass(frozen=True)
class Look:
    """Appearance of one scene or video. ``light_azimuth``/``light_elevation`` (rad) point
    from the table towards the main light; gains are per RGB channel."""

    lighting: str
    exposure: float
    ambient: float
    diffuse: float
    light_azimuth: float
    light_elevation: float
    shadow_strength: float
    white_balance: tuple[float, float, float]
    vignette: float
    gradient: float
    blur_sigma: float
    noise_sigma: float
    table_kind: str
    table_tone: tuple[float, float, float]
    table_phase: tuple[float, float]
    seed: int


def sample_look(rng: np.random.Generator, lighting: str) -> Look:
    """A random look around the ``bright`` or ``dim`` condition of paper Figure 3."""
    if lighting not in LIGHTINGS:
        raise ValueError(f"lighting must be one of {LIGHTINGS}, got {lighting!r}")
    bright = lighting == "bright"
    kind = TABLE_KINDS[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
    base = {
        "breadboard": (0.16, 0.16, 0.17),
        "cutting_mat": (0.18, 0.34, 0.26),
        "wood": (0.55, 0.40, 0.26),
    }[kind]
    level = rng.uniform(0.8, 1.2)  # one brightness for the surface, a faint tint per channel
    tone = tuple(float(c * level * rng.uniform(0.97, 1.03)) for c in base)
    if bright:
        exposure, ambient, diffuse = rng.uniform(0.95, 1.15), rng.uniform(0.45, 0.6), rng.uniform(0.45, 0.6)
        wb = (rng.uniform(0.95, 1.05), 1.0, rng.uniform(0.95, 1.05))
        noise, vignette, blur = rng.uniform(1.0, 2.5), rng.uniform(0.05, 0.2), rng.uniform(0.3, 0.8)
    else:
        # A dim room: low exposure (sensor gain makes noise), warm tungsten light, stronger falloff.
        exposure, ambient, diffuse = rng.uniform(0.42, 0.6), rng.uniform(0.35, 0.5), rng.uniform(0.3, 0.5)
        wb = (rng.uniform(1.05, 1.2), 1.0, rng.uniform(0.7, 0.9))
        noise, vignette, blur = rng.uniform(3.0, 6.0), rng.uniform(0.2, 0.4), rng.uniform(0.5, 1.1)
    return Look(
        lighting=lighting,
        exposure=float(exposure),
        ambient=float(ambient),
        diffuse=float(diffuse),
        light_azimuth=float(rng.uniform(-math.pi, math.pi)),
        light_elevation=float(rng.uniform(math.radians(45), math.radians(80))),
        shadow_strength=float(rng.uniform(0.35, 0.65)),
        white_balance=tuple(float(g) for g in wb),  # type: ignore[arg-type]
        vignette=float(vignette),
        gradient=float(rng.uniform(0.0, 0.25)),
        blur_sigma=float(blur),
        noise_sigma=float(noise),
        table_kind=kind,
        table_tone=tone,  # type: ignore[arg-type]
        table_phase=(float(rng.uniform(0, 0.025)), float(rng.uniform(0, 0.025))),
        seed=int(rng.integers(2**31)),
    )


@dataclass
class Layer:
    """A planar face: the union of ``polygons`` (each (N, 3), base frame) minus ``hole``.

    Its depth per pixel is that of the plane through ``point`` with ``normal``.
    """

    polygons: list[np.ndarray]
    albedo: tuple[float, float, float]
    shade: float
    ident: int
    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    holes: list[np.ndarray] = field(default_factory=list)


def horizontal(polygons: list[np.ndarray], z: float, **kwargs) -> Layer:
    """A horizontal layer at height ``z`` from 2-D polygons."""
    lifted = [np.column_stack([p, np.full(len(p), z)]) for p in polygons]
    holes = [np.column_stack([p, np.full(len(p), z)]) for p in kwargs.pop("holes", [])]
    return Layer(lifted, point=np.array([0.0, 0.0, z]), holes=holes, **kwargs)


@dataclass(frozen=True)
class Frame:
    """A rendered view: ``rgb`` uint8 (H, W, 3), exact ``depth`` in metres along the
    optical axis (float32), ``ids`` (int16: 0 table, object id + 1, HAND_ID)."""

    rgb: np.ndarray
    depth: np.ndarray
    ids: np.ndarray


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def top_polygons(obj: PlacedObject) -> list[np.ndarray]:
    """The 2-D polygons of an object's top face in the base frame (a letter's strokes)."""
    if obj.class_name in LETTER_STROKES:
        size = obj.shape.extent()[0] * obj.scale
        rot, centre = _rot(obj.yaw), np.array([obj.x, obj.y])
        polys = []
        for x0, y0, x1, y1 in LETTER_STROKES[obj.class_name]:
            rect = (np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - 0.5) * size
            polys.append(rect @ rot.T + centre)
        return polys
    return [obj.outline()]


def object_layers(obj: PlacedObject, look: Look) -> list[Layer]:
    """The faces of one object: side slices, then the top (rim and floor for containers)."""
    top_light = look.ambient + look.diffuse * math.sin(look.light_elevation)
    side_light = look.ambient + 0.45 * look.diffuse * math.cos(look.light_elevation)
    ident = obj.id + 1
    albedo = obj.colour
    slices = (0.0, 0.34, 0.67)
    if obj.is_container:
        outer, inner = obj.outline(), obj.inner_outline()
        layers = [
            horizontal(
                [outer], obj.z + f * obj.height, holes=[inner], albedo=albedo, shade=side_light, ident=ident
            )
            for f in slices
        ]
        floor_albedo = tuple(0.85 * c for c in albedo)
        layers.append(
            horizontal([inner], obj.z + CONTAINER_FLOOR, albedo=floor_albedo, shade=top_light, ident=ident)
        )
        layers.append(
            horizontal([outer], obj.top, holes=[inner], albedo=albedo, shade=top_light, ident=ident)
        )
        return layers
    polys = top_polygons(obj)
    side_albedo = tuple(0.8 * c for c in albedo)
    layers = [
        horizontal(polys, obj.z + f * obj.height, albedo=side_albedo, shade=side_light, ident=ident)
        for f in slices
    ]
    layers.append(horizontal(polys, obj.top, albedo=albedo, shade=top_light, ident=ident))
    return layers


class Renderer:
    """Renders scenes of one look through one camera. Building it precomputes the table."""

    def __init__(self, camera: CameraModel, look: Look, table_z: float = 0.0, table=None) -> None:
        self.camera, self.look, self.table_z = camera, look, table_z
        self.width, self.height = camera.size
        self.rays = camera.ray_grid()
        self.origin = camera.centre.astype(np.float32)
        self.table_depth = ((table_z - self.origin[2]) / self.rays[..., 2]).astype(np.float32)
        hit = self.origin + self.table_depth[..., None] * self.rays
        self.table_xy = hit[..., :2]
        rng = np.random.default_rng(look.seed)
        self.table_albedo = self._table_texture(rng, table)
        self.field = self._illumination_field()
        self.light_dir = np.array(
            [
                math.cos(look.light_azimuth) * math.cos(look.light_elevation),
                math.sin(look.light_azimuth) * math.cos(look.light_elevation),
                math.sin(look.light_elevation),
            ]
        )
        self.table_light = look.ambient + look.diffuse * math.sin(look.light_elevation)
        pad = 32
        self.noise_bank = (
            rng.standard_normal((self.height + pad, self.width + pad, 3), dtype=np.float32) * look.noise_sigma
        )
        self.rng = rng

    # ----------------------------------------------------------------- static parts

    def _table_texture(self, rng: np.random.Generator, table) -> np.ndarray:
        x, y = self.table_xy[..., 0], self.table_xy[..., 1]
        look = self.look
        tone = np.array(look.table_tone, dtype=np.float32)
        h, w = self.height, self.width
        # low-frequency blotches (wear, uneven finish) and fine grain
        blotch = cv2.resize(
            rng.standard_normal((12, 12)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC
        )
        grain = rng.standard_normal((h, w)).astype(np.float32)
        shade = 1.0 + 0.06 * blotch + 0.04 * grain
        px, py = look.table_phase
        if look.table_kind == "breadboard":
            pitch, radius = 0.025, 0.003  # M6 holes on a 25 mm grid
            dx = np.mod(x + px, pitch) - pitch / 2
            dy = np.mod(y + py, pitch) - pitch / 2
            hole = np.clip((np.hypot(dx, dy) - radius) / 0.0006, 0, 1)
            shade = shade * (0.15 + 0.85 * hole)
        elif look.table_kind == "cutting_mat":
            fine = np.minimum(np.abs(np.mod(x + px, 0.01) - 0.005), np.abs(np.mod(y + py, 0.01) - 0.005))
            coarse = np.minimum(np.abs(np.mod(x + px, 0.05) - 0.025), np.abs(np.mod(y + py, 0.05) - 0.025))
            shade = shade * (1.0 + 0.5 * (fine > 0.0047) + 0.8 * (coarse > 0.0243))
        else:
            stripes = np.sin((x * math.cos(px * 100) + y * math.sin(px * 100)) * 180 + 3 * blotch)
            shade = shade * (1.0 + 0.12 * stripes)
        albedo = shade[..., None] * tone
        if table is not None:
            (cx, cy), (sx, sy) = table.centre, table.size
            off = (np.abs(x - cx) > sx / 2) | (np.abs(y - cy) > sy / 2)
            albedo[off] = np.array([0.30, 0.27, 0.24], dtype=np.float32)
        return np.clip(albedo, 0, 1).astype(np.float32)

    def _illumination_field(self) -> np.ndarray:
        h, w = self.height, self.width
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
        nu, nv = (uu - w / 2) / (w / 2), (vv - h / 2) / (h / 2)
        r2 = nu * nu + nv * nv
        look = self.look
        # the light's side of the table is brighter: project its azimuth into the image
        du, dv, _ = self._image_direction(look.light_azimuth)
        field = (1.0 - look.vignette * r2 / 2) * (1.0 + look.gradient * (nu * du + nv * dv))
        return field.astype(np.float32)

    def _image_direction(self, azimuth: float) -> tuple[float, float, float]:
        c = self.camera
        p0 = np.array([[c.centre[0], c.centre[1], self.table_z]])
        p1 = p0 + np.array([[math.cos(azimuth), math.sin(azimuth), 0.0]]) * 0.05
        (a, b), _ = c.project(np.vstack([p0, p1]))
        d = b - a
        n = float(np.linalg.norm(d)) or 1.0
        return float(d[0] / n), float(d[1] / n), 0.0

    # ----------------------------------------------------------------- per frame

    def _pixels(self, points3d: np.ndarray) -> np.ndarray:
        uv, _ = self.camera.project(points3d)
        return uv

    def _fill(self, mask: np.ndarray, polys: Sequence[np.ndarray], value: int, x0: int, y0: int) -> None:
        scale = 1 << _SUBPIXEL
        pts = [np.round((p - (x0, y0)) * scale).astype(np.int32).reshape(-1, 1, 2) for p in polys]
        for contour in pts:
            cv2.fillPoly(mask, [contour], value, lineType=cv2.LINE_8, shift=_SUBPIXEL)

    def _draw_layer(
        self, layer: Layer, albedo: np.ndarray, light: np.ndarray, depth: np.ndarray, ids
    ) -> None:
        pix = [self._pixels(p) for p in layer.polygons]
        allp = np.vstack(pix)
        x0 = max(math.floor(allp[:, 0].min()) - 1, 0)
        y0 = max(math.floor(allp[:, 1].min()) - 1, 0)
        x1 = min(math.ceil(allp[:, 0].max()) + 2, self.width)
        y1 = min(math.ceil(allp[:, 1].max()) + 2, self.height)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        self._fill(mask, pix, 1, x0, y0)
        if layer.holes:
            self._fill(mask, [self._pixels(p) for p in layer.holes], 0, x0, y0)
        rays = self.rays[y0:y1, x0:x1]
        n = layer.normal.astype(np.float32)
        denom = rays @ n
        offset = float(n @ (layer.point - self.origin))
        with np.errstate(divide="ignore", invalid="ignore"):
            d = offset / denom
        sub = depth[y0:y1, x0:x1]
        win = (mask > 0) & (d < sub) & (d > 0)
        sub[win] = d[win]
        albedo[y0:y1, x0:x1][win] = layer.albedo
        light[y0:y1, x0:x1][win] = layer.shade
        ids[y0:y1, x0:x1][win] = layer.ident

    def _shadow_mask(self, polys: Sequence[np.ndarray], sigma: float) -> np.ndarray:
        mask = np.zeros((self.height, self.width), np.uint8)
        if polys:
            pix = [self._pixels(np.column_stack([p, np.full(len(p), self.table_z)])) for p in polys]
            self._fill(mask, pix, 255, 0, 0)
            mask = cv2.GaussianBlur(mask, (0, 0), sigma)
        return mask.astype(np.float32) * (1.0 / 255.0)

    def _object_shadows(self, objects: Sequence[PlacedObject]) -> list[np.ndarray]:
        lx, ly, lz = self.light_dir
        polys = []
        for obj in objects:
            outline = obj.outline()
            for f in (0.33, 0.66, 1.0):
                polys.append(outline - f * obj.top * np.array([lx / lz, ly / lz]))
        return polys

    def _projected_shadow(self, layers: Sequence[Layer]) -> list[np.ndarray]:
        lx, ly, lz = self.light_dir
        out = []
        for layer in layers:
            for p in layer.polygons:
                h = p[:, 2:3] - self.table_z
                out.append(p[:, :2] - h * np.array([lx / lz, ly / lz]))
        return out

    def render(
        self, objects: Sequence[PlacedObject], extra: Sequence[Layer] = (), noise: bool = True
    ) -> Frame:
        """One frame of ``objects`` and ``extra`` layers (the demonstrator's hand and arm)."""
        look = self.look
        albedo = self.table_albedo.copy()
        depth = self.table_depth.copy()
        ids = np.zeros((self.height, self.width), np.int16)
        obj_shadow = self._shadow_mask(self._object_shadows(objects), 2.0)
        light = self.table_light * (1.0 - look.shadow_strength * obj_shadow)
        for obj in sorted(objects, key=lambda o: o.z):
            for layer in object_layers(obj, look):
                self._draw_layer(layer, albedo, light, depth, ids)
        if extra:
            hand_shadow = self._shadow_mask(self._projected_shadow(extra), 7.0)
            light *= 1.0 - 0.8 * look.shadow_strength * hand_shadow
            for layer in extra:
                self._draw_layer(layer, albedo, light, depth, ids)
        rgb = self._expose(albedo, light, noise)
        return Frame(rgb=rgb, depth=depth, ids=ids)

    def _expose(self, albedo: np.ndarray, light: np.ndarray, noise: bool) -> np.ndarray:
        look = self.look
        gains = np.asarray(look.white_balance, dtype=np.float32) * (look.exposure * 255.0)
        lit = albedo * (light * self.field)[..., None] * gains
        if look.blur_sigma > 0.05:
            lit = cv2.GaussianBlur(lit, (0, 0), look.blur_sigma)
        if noise:
            pad = self.noise_bank.shape[0] - self.height
            oy, ox = (int(v) for v in self.rng.integers(0, pad, size=2))
            lit += self.noise_bank[oy : oy + self.height, ox : ox + self.width]
        return np.clip(lit, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- depth sensor


def sensor_depth(depth_m: np.ndarray, rng: np.random.Generator, noise_mm: float = 0.6) -> np.ndarray:
    """A RealSense-like 16-bit depth image in millimetres from exact depths in metres.

    Gaussian noise growing with distance squared (stereo), invalid (0) pixels at depth
    edges, a stereo-occlusion band beside raised surfaces, and a few random dropouts.
    """
    z = depth_m.astype(np.float32)
    sigma = noise_mm * (z / 0.45) ** 2
    mm = z * 1000.0 + rng.standard_normal(z.shape, dtype=np.float32) * sigma
    out = np.clip(np.round(mm), 0, 65535).astype(np.uint16)
    gx = np.abs(np.diff(z, axis=1, append=z[:, -1:]))
    gy = np.abs(np.diff(z, axis=0, append=z[-1:, :]))
    edges = ((gx > 0.004) | (gy > 0.004)).astype(np.uint8)
    edges = cv2.dilate(edges, np.ones((2, 2), np.uint8)) > 0
    holes = edges & (rng.random(z.shape) < 0.6)
    # the left imager cannot see a strip of the far surface beside a nearer one
    for k in (1, 2, 3):
        nearer = np.roll(z, -k, axis=1) < z - 0.005
        holes |= nearer
    holes |= rng.random(z.shape) < 0.002
    out[holes] = 0
    return out
