"""Rasterise a street scene: sky, textured ground plane, background clutter, DontCare blobs,
labelled objects (painter's order, far to near, per-face sun shading) and camera noise.

Pure numpy + OpenCV. Every random choice comes from the ``rng`` passed in, so a frame is a
function of (seed, frame id) only. Alongside the colour image the renderer fills an object-id
buffer (uint16, 0 = background, k = k-th labelled object + 1) with the same painter's order,
from which the procedural labels' occlusion levels are computed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .shapes import GLASS, Part, box, frustum, object_parts
from .style import OBJECT_TEXTURE, STYLES, cast_shadows, contact_shadows, surface_detail, vignette

FloatArray = NDArray[np.float64]

NEAR = 0.15  # metres: polygons are clipped at this depth before projection
SHIFT = 4  # sub-pixel bits for cv2 polygon filling
SUN = np.array([-0.45, -1.0, -0.4]) / np.linalg.norm([-0.45, -1.0, -0.4])  # towards the sun
AMBIENT, DIFFUSE = 0.45, 0.6
HAZE_DISTANCE = 220.0  # metres at which colours have faded half-way to the haze colour


@dataclass(frozen=True)
class SceneObject:
    """A labelled (or background) solid to draw: class shape, KITTI box, draw id."""

    kind: str
    dims: tuple[float, float, float]  # h, w, l
    location: tuple[float, float, float]  # bottom centre, camera frame
    rotation_y: float
    object_id: int  # written into the id buffer; 0 = not tracked


@dataclass
class Mesh:
    """Parts of one object flattened into arrays for vectorised transforms."""

    verts: FloatArray  # (n, 3) object frame
    starts: NDArray[np.int64]  # (F + 1,) polygon k is verts[starts[k]:starts[k + 1]]
    normals: FloatArray  # (F, 3)
    colours: FloatArray  # (F, 3)
    emissive: NDArray[np.bool_]
    parent: NDArray[np.int64]  # face a decal lies on (itself for faces)
    is_decal: NDArray[np.bool_]
    part: NDArray[np.int64]  # part index of each polygon
    part_centers: FloatArray  # (P, 3)
    part_underneath: NDArray[np.bool_]  # (P,) parts drawn before the others


def compile_mesh(parts: list[Part]) -> Mesh:
    """Flatten parts: each part's faces, then the decals on them."""
    polys: list[FloatArray] = []
    normals: list[FloatArray] = []
    centers: list[FloatArray] = []
    colours: list[tuple[float, float, float]] = []
    emissive: list[bool] = []
    is_decal: list[bool] = []
    parent: list[int] = []
    part_idx: list[int] = []
    for p_i, part in enumerate(parts):
        base = len(polys)
        for f, n in zip(part.faces, part.normals, strict=True):
            polys.append(f)
            normals.append(n)
            colours.append(part.colour)
            emissive.append(False)
            parent.append(len(polys) - 1)
            is_decal.append(False)
            part_idx.append(p_i)
        for d in part.decals:
            polys.append(d.verts)
            normals.append(part.normals[d.face])
            colours.append(d.colour)
            emissive.append(d.emissive)
            parent.append(base + d.face)
            is_decal.append(True)
            part_idx.append(p_i)
        centers.append(part.center)
    counts = np.array([len(p) for p in polys], dtype=np.int64)
    return Mesh(
        verts=np.concatenate(polys, axis=0),
        starts=np.concatenate([[0], np.cumsum(counts)]),
        normals=np.array(normals),
        colours=np.array(colours, dtype=np.float64),
        emissive=np.array(emissive),
        parent=np.array(parent, dtype=np.int64),
        is_decal=np.array(is_decal),
        part=np.array(part_idx, dtype=np.int64),
        part_centers=np.array(centers),
        part_underneath=np.array([part.underneath for part in parts]),
    )


def rotation_matrix(rotation_y: float) -> FloatArray:
    """Object frame -> camera frame rotation about +y (KITTI's rotation_y)."""
    c, s = np.cos(rotation_y), np.sin(rotation_y)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_centre(P: FloatArray) -> FloatArray:
    """The optical centre of P in the rectified camera frame (P2 sits ~6 cm from camera 0)."""
    return np.asarray(-np.linalg.solve(P[:, :3], P[:, 3]), dtype=np.float64)


def clip_near(poly: FloatArray, near: float = NEAR) -> FloatArray:
    """Sutherland-Hodgman clip of a convex 3D polygon (k, 3) against the plane z = near."""
    out = []
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


@dataclass
class PlacedMesh:
    """A mesh in the camera frame, with per-polygon visibility and shaded colours."""

    verts: FloatArray
    starts: NDArray[np.int64]
    visible: NDArray[np.bool_]
    colours: FloatArray
    order: NDArray[np.int64]  # polygon drawing order
    is_decal: NDArray[np.bool_]
    distance: float
    pixels: list[NDArray[np.int32] | None] | None = None  # filled by polygon_pixels


def place(mesh: Mesh, rotation_y: float, location, P: FloatArray, centre: FloatArray,
          haze: FloatArray | None = None) -> PlacedMesh:  # fmt: skip
    """Transform a mesh into the camera frame, cull back faces and shade (Lambert, sun)."""
    R = rotation_matrix(rotation_y)
    t = np.asarray(location, dtype=np.float64)
    verts = mesh.verts @ R.T + t
    normals = mesh.normals @ R.T
    counts = np.diff(mesh.starts)
    centroids = np.add.reduceat(verts, mesh.starts[:-1], axis=0) / counts[:, None]
    facing = np.einsum("ij,ij->i", normals, centroids - centre) < 0
    visible = facing[mesh.parent]
    lum = AMBIENT + DIFFUSE * np.clip(normals @ SUN, 0.0, None)
    colours = np.where(mesh.emissive[:, None], mesh.colours, mesh.colours * lum[:, None])
    dist = np.linalg.norm(centroids - centre, axis=1)
    if haze is not None:
        f = (dist / (dist + HAZE_DISTANCE))[:, None]
        colours = colours * (1.0 - f) + haze * f
    part_centres = mesh.part_centers @ R.T + t
    part_dist = np.linalg.norm(part_centres - centre, axis=1)
    # parts underneath first, then far parts first; inside a part faces before decals
    # (polygons are stored that way)
    order = np.lexsort(
        (np.arange(len(counts)), -part_dist[mesh.part], ~mesh.part_underneath[mesh.part])
    )
    obj_dist = float(np.linalg.norm(verts.mean(axis=0) - centre))
    return PlacedMesh(verts, mesh.starts, visible, colours, order, mesh.is_decal, obj_dist)


def _pixels(P: FloatArray, poly: FloatArray) -> NDArray[np.int32] | None:
    if poly[:, 2].min() < NEAR:
        poly = clip_near(poly)
        if len(poly) < 3:
            return None
    hom = poly @ P[:, :3].T + P[:, 3]
    uv = hom[:, :2] / hom[:, 2:3]
    if not np.all(np.abs(uv) < 1e5):
        return None
    return np.round(uv * (1 << SHIFT)).astype(np.int32)


def polygon_pixels(placed: PlacedMesh, P: FloatArray) -> list[NDArray[np.int32] | None]:
    """Fixed-point pixel polygons of the visible polygons (None: hidden or off-screen).

    All vertices are projected at once; polygons reaching in front of the near plane are
    clipped one by one. Cached on ``placed``.
    """
    if placed.pixels is not None:
        return placed.pixels
    hom = placed.verts @ P[:, :3].T + P[:, 3]
    uv = hom[:, :2] / hom[:, 2:3]
    fixed = np.round(uv * (1 << SHIFT))
    finite = np.all(np.abs(uv) < 1e5, axis=1)
    starts = placed.starts
    z_min = np.minimum.reduceat(placed.verts[:, 2], starts[:-1])
    out: list[NDArray[np.int32] | None] = []
    for k in range(len(starts) - 1):
        if not placed.visible[k]:
            out.append(None)
        elif z_min[k] < NEAR:
            out.append(_pixels(P, placed.verts[starts[k] : starts[k + 1]]))
        elif finite[starts[k] : starts[k + 1]].all():
            out.append(fixed[starts[k] : starts[k + 1]].astype(np.int32))
        else:
            out.append(None)
    placed.pixels = out
    return out


def draw_mesh(
    image: NDArray[np.uint8],
    ids: NDArray[np.uint16] | None,
    placed: PlacedMesh,
    P: FloatArray,
    object_id: int = 0,
) -> None:
    """Fill the visible polygons in order; faces (not decals) also write ``object_id``."""
    pixels = polygon_pixels(placed, P)
    for k in placed.order:
        pts = pixels[k]
        if pts is None:
            continue
        colour = tuple(float(c) for c in placed.colours[k])
        cv2.fillConvexPoly(image, pts, colour, cv2.LINE_8, SHIFT)
        if ids is not None and not placed.is_decal[k]:
            cv2.fillConvexPoly(ids, pts, object_id, cv2.LINE_8, SHIFT)


def silhouette(placed: PlacedMesh, P: FloatArray, size: tuple[int, int]) -> NDArray[np.bool_]:
    """The pixels an object covers when drawn alone (its unoccluded, in-image silhouette)."""
    width, height = size
    mask = np.zeros((height, width), dtype=np.uint8)
    for k, pts in enumerate(polygon_pixels(placed, P)):
        if pts is not None and not placed.is_decal[k]:
            cv2.fillConvexPoly(mask, pts, 1, cv2.LINE_8, SHIFT)
    return mask.astype(bool)


# --- ground, sky, background ---------------------------------------------------------------


@dataclass(frozen=True)
class Ground:
    """Ground plane y = height + slope_z z + slope_x x (camera frame, y down) and street layout."""

    height: float
    slope_z: float
    slope_x: float
    road_left: float  # x of the left kerb (metres, negative = left of the camera)
    road_right: float
    sidewalk: float  # sidewalk width
    lane_width: float

    def y_at(self, x: float, z: float) -> float:
        return self.height + self.slope_z * z + self.slope_x * x


_TEXTURES: dict[str, NDArray[np.float32]] = {}


def _texture(name: str = "ground", size: int = 256) -> NDArray[np.float32]:
    """A fixed tileable noise texture (same in every process), values around 0, std ~1."""
    if name not in _TEXTURES:
        rng = np.random.default_rng(12345)
        fine = rng.normal(size=(size, size)).astype(np.float32)
        pad = 32
        tiled = np.pad(fine, pad, mode="wrap")  # blur on a wrapped copy: the tile stays seamless
        coarse = cv2.GaussianBlur(tiled, (0, 0), 6)[pad:-pad, pad:-pad]
        mid = cv2.GaussianBlur(tiled, (0, 0), 1.5)[pad:-pad, pad:-pad]
        tex = 0.35 * fine + mid / mid.std() * 0.45 + coarse / coarse.std() * 0.45
        _TEXTURES[name] = (tex / tex.std()).astype(np.float32)
    return _TEXTURES[name]


def draw_sky_and_ground(
    image: NDArray[np.uint8], P: FloatArray, ground: Ground, rng: np.random.Generator
) -> FloatArray:
    """Fill the sky gradient and the textured ground (road, lane markings, kerbs, sidewalks,
    verges) by intersecting each pixel's ray with the ground plane. Returns the haze colour."""
    height, width = image.shape[:2]
    fx, fy, cx, cy = P[0, 0], P[1, 1], P[0, 2], P[1, 2]
    haze = np.array([rng.uniform(175, 215), rng.uniform(175, 205), rng.uniform(165, 195)])
    top = np.array([rng.uniform(150, 210), rng.uniform(100, 140), rng.uniform(50, 90)])
    rows = np.linspace(0.0, 1.0, height)[:, None] ** 0.7
    sky = top * (1 - rows) + haze * rows
    image[:] = np.clip(sky, 0, 255).astype(np.uint8)[:, None, :]

    # The ground is shaded on a half-resolution grid (pixel centres 2u + 0.5) and upsampled.
    hw, hh = (width + 1) // 2, (height + 1) // 2
    dx = ((2.0 * np.arange(hw, dtype=np.float32) + 0.5 - cx) / fx)[None, :]
    dy = ((2.0 * np.arange(hh, dtype=np.float32) + 0.5 - cy) / fy)[:, None]
    # plane: -slope_x x + y - slope_z z = height; ray (dx, dy, 1) * t
    denom = dy - np.float32(ground.slope_x) * dx - np.float32(ground.slope_z)
    rows_on_ground = (denom > 1e-3).any(axis=1)
    if not rows_on_ground.any():
        return haze
    first = int(np.argmax(rows_on_ground))
    denom = denom[first:]
    with np.errstate(divide="ignore", invalid="ignore"):
        Z = np.where(denom > 1e-3, np.float32(ground.height) / denom, np.float32(1e4))
    X = Z * dx
    Z = np.minimum(Z, np.float32(1e4))

    # region index: 0 verge, 1 sidewalk, 2 kerb, 3 road, 4 marking
    left, right, sw = ground.road_left, ground.road_right, ground.sidewalk
    region = np.zeros(Z.shape, dtype=np.uint8)
    region[(left - sw < X) & (right + sw > X)] = 1
    region[(left - 0.18 < X) & (right + 0.18 > X)] = 2
    road = (left < X) & (right > X)
    region[road] = 3
    phase = rng.uniform(0, 10)
    dash = ((Z + phase) % 9.0) < 3.0
    marks = np.abs(X - (left + 0.25)) < 0.07
    marks |= np.abs(X - (right - 0.25)) < 0.07
    lanes = np.arange(left + ground.lane_width, right - 0.5 * ground.lane_width, ground.lane_width)
    for lane_x in lanes:
        marks |= (np.abs(X - lane_x) < 0.075) & dash
    region[road & marks] = 4

    palette = np.array(
        [
            [rng.uniform(40, 90), rng.uniform(90, 140), rng.uniform(70, 120)],  # verge
            [rng.uniform(130, 175)] * 3,  # sidewalk
            [rng.uniform(150, 200)] * 3,  # kerb
            [rng.uniform(85, 125)] * 3,  # asphalt
            [225.0, 225.0, 225.0],  # paint
        ],
        dtype=np.float32,
    )
    palette[1] += np.float32(rng.uniform(-10, 10))
    palette[3] += np.array(rng.normal(0, 4, 3), dtype=np.float32)
    colour = palette[region]
    tex = _texture()
    n = tex.shape[0]
    iu = (X * 9.0).astype(np.int32) & (n - 1)
    iv = (Z * 9.0).astype(np.int32) & (n - 1)
    grain = tex[iv, iu]
    amp = np.array([0.07, 0.06, 0.05, 0.06, 0.03], dtype=np.float32)[region]
    colour *= (1.0 + amp * grain)[..., None]
    fade = (Z / (Z + np.float32(HAZE_DISTANCE * 0.6)))[..., None]
    colour = (colour * (1 - fade) + haze.astype(np.float32) * fade).astype(np.float32)
    rgba = np.concatenate([colour, np.where(denom > 1e-3, 1.0, 0.0)[..., None]], axis=-1)
    top_row = 2 * first
    full = cv2.resize(
        rgba.astype(np.float32), (width, 2 * (hh - first)), interpolation=cv2.INTER_LINEAR
    )
    full = full[: height - top_row]
    alpha = full[..., 3:4]
    # rows wholly on the ground need no blending (alpha 1 gives exactly the ground colour)
    partial = (
        int(np.argmax(alpha[:, :, 0].min(axis=1) >= 1.0))
        if (alpha >= 1.0).all(axis=1).any()
        else len(full)
    )
    blend = full[:partial]
    sky_px = image[top_row : top_row + partial].astype(np.float32)
    image[top_row : top_row + partial] = np.clip(
        blend[..., :3] * blend[..., 3:4] + sky_px * (1 - blend[..., 3:4]), 0, 255
    ).astype(np.uint8)
    image[top_row + partial :] = np.clip(full[partial:, :, :3], 0, 255).astype(np.uint8)
    return haze


def background_parts(
    ground: Ground, rng: np.random.Generator, keep_clear: list[tuple[float, float, float]]
) -> list[tuple[Part, float]]:
    """Buildings, trees and poles beyond the sidewalks (and a far facade), as (part, 0)
    with world coordinates baked in. ``keep_clear`` (x, z, half-size) of labelled objects are
    avoided: clutter is set back behind the outermost labelled object on each side."""
    parts: list[tuple[Part, float]] = []
    left_edge = ground.road_left - ground.sidewalk
    right_edge = ground.road_right + ground.sidewalk
    for x, _, r in keep_clear:
        if x < 0:
            left_edge = min(left_edge, x - r - 0.5)
        else:
            right_edge = max(right_edge, x + r + 0.5)
    facades = np.array(
        [[150, 170, 190], [120, 130, 140], [70, 90, 140], [180, 190, 195], [100, 110, 120],
         [140, 150, 160], [80, 100, 160], [200, 205, 210]], dtype=np.float64,
    )  # fmt: skip
    z_far = rng.uniform(70, 140)
    for side in (-1.0, 1.0):
        edge = left_edge if side < 0 else right_edge
        z = rng.uniform(-2, 6)
        while z < z_far:
            length = rng.uniform(6, 25)
            if rng.random() < 0.2:  # a gap
                z += length * 0.5
                continue
            setback = rng.uniform(0.5, 6.0)
            depth = rng.uniform(8, 15)
            x_in = edge + side * setback
            x_out = x_in + side * depth
            x0, x1 = sorted((x_in, x_out))
            top = rng.uniform(4, 20)
            y0 = ground.y_at(x_in, z) + 0.05
            colour = facades[rng.integers(len(facades))] * rng.uniform(0.8, 1.1)
            b = box(x0, x1, y0, y0 - top, z, z + length, colour)
            road_face = 0 if side < 0 else 1  # FRONT (+x) faces the road on the left
            floors = max(1, int(top / 3.0))
            cols = max(1, int(length / 3.0))
            glass = tuple(np.array(GLASS) * rng.uniform(0.8, 1.8))
            for fl in range(floors):
                t0 = (fl + 0.3) / floors
                for face, n in ((road_face, cols), (3, max(1, int(depth / 3.0)))):
                    for c in range(n):
                        b.face_decal(face, (c + 0.2) / n, (c + 0.8) / n, t0, t0 + 0.5 / floors,
                                     glass)  # fmt: skip
            parts.append((b, z))
            z += length + rng.uniform(0, 3)
        # trees and poles along the sidewalk's outer edge
        for _ in range(rng.integers(2, 7)):
            z = rng.uniform(3, z_far * 0.8)
            x = edge - side * rng.uniform(0.3, 1.0)
            y0 = ground.y_at(x, z)
            if rng.random() < 0.6:
                trunk_h = rng.uniform(1.8, 3.0)
                parts.append((box(x - 0.12, x + 0.12, y0, y0 - trunk_h, z - 0.12, z + 0.12,
                                  (40.0, 60.0, 85.0)), z))  # fmt: skip
                r = rng.uniform(1.0, 2.2)
                green = (rng.uniform(30, 70), rng.uniform(90, 140), rng.uniform(40, 80))
                crown_y = y0 - trunk_h
                belly = crown_y - 0.6 * r
                parts.append((frustum((x - 0.4 * r, x + 0.4 * r, z - 0.4 * r, z + 0.4 * r),
                                      (x - r, x + r, z - r, z + r), crown_y + 0.2 * r, belly,
                                      green), z))  # fmt: skip
                parts.append((frustum((x - r, x + r, z - r, z + r),
                                      (x - 0.3 * r, x + 0.3 * r, z - 0.3 * r, z + 0.3 * r),
                                      belly, belly - 1.2 * r, green), z))  # fmt: skip
            else:
                pole_h = rng.uniform(3.5, 7.0)
                parts.append((box(x - 0.06, x + 0.06, y0, y0 - pole_h, z - 0.06, z + 0.06,
                                  (110.0, 110.0, 115.0)), z))  # fmt: skip
                if rng.random() < 0.5:
                    parts.append((box(x - 0.35, x + 0.35, y0 - pole_h + 1.2, y0 - pole_h + 0.5,
                                      z - 0.03, z + 0.03, (40.0, 40.0, 170.0)), z))  # fmt: skip
    # the far end of the street
    x = left_edge - 20.0
    while x < right_edge + 20.0:
        w = rng.uniform(8, 25)
        top = rng.uniform(6, 25)
        y0 = ground.y_at(x, z_far)
        colour = facades[rng.integers(len(facades))] * rng.uniform(0.7, 1.0)
        parts.append((box(x, x + w, y0, y0 - top, z_far, z_far + 10, colour), z_far))
        x += w
    return parts


def draw_background(image, P, parts: list[tuple[Part, float]], haze: FloatArray) -> None:
    """Draw background parts far to near (id buffer untouched: clutter is never labelled)."""
    centre = camera_centre(P)
    placed = [place(compile_mesh([p]), 0.0, (0.0, 0.0, 0.0), P, centre, haze) for p, _ in parts]
    for pm in sorted(placed, key=lambda m: -m.distance):
        draw_mesh(image, None, pm, P)


def draw_dontcare(image, box2d, rng: np.random.Generator) -> None:
    """Fill a DontCare region with unlabelled clutter: small car-like blobs or bushes."""
    x1, y1, x2, y2 = (float(v) for v in box2d)
    w, h = x2 - x1, y2 - y1
    if w < 2 or h < 2:
        return
    n = int(np.clip(w / max(h, 1.0), 1, 4))
    for k in range(n):
        bx1 = x1 + k * w / n
        bw = w / n
        if rng.random() < 0.75:  # a distant car: body, darker cabin, two wheels
            paint = np.clip(rng.uniform(30, 230) + rng.normal(0, 20, 3), 0, 255)
            body_top = y1 + 0.45 * h
            cv2.rectangle(image, (int(bx1), int(body_top)), (int(bx1 + bw), int(y2 - 0.15 * h)),
                          tuple(paint.tolist()), -1)  # fmt: skip
            cv2.rectangle(image, (int(bx1 + 0.2 * bw), int(y1 + 0.1 * h)),
                          (int(bx1 + 0.8 * bw), int(body_top)), tuple((paint * 0.5).tolist()),
                          -1)  # fmt: skip
            r = max(1, int(0.15 * h))
            for cxw in (bx1 + 0.22 * bw, bx1 + 0.78 * bw):
                cv2.circle(image, (int(cxw), int(y2 - r)), r, (25, 25, 25), -1)
        else:
            green = (rng.uniform(30, 80), rng.uniform(80, 150), rng.uniform(40, 90))
            cv2.ellipse(image, (int(bx1 + bw / 2), int(y1 + h / 2)),
                        (max(1, int(bw / 2)), max(1, int(h / 2))), 0, 0, 360, green, -1)  # fmt: skip


# --- photometric camera model ------------------------------------------------------------

_NOISE: dict[tuple[int, int], NDArray[np.int16]] = {}
_NOISE_PAD = 64


def _noise_bank(width: int, height: int) -> NDArray[np.int16]:
    """Fixed N(0, 16^2) per-pixel noise, larger than the image; frames crop it at random."""
    key = (width, height)
    if key not in _NOISE:
        rng = np.random.default_rng(777)
        shape = (height + _NOISE_PAD, width + _NOISE_PAD, 3)
        _NOISE[key] = np.clip(rng.normal(0, 16, shape), -120, 120).astype(np.int16)
    return _NOISE[key]


def camera_effects(
    image: NDArray[np.uint8], rng: np.random.Generator, strong: bool = False
) -> NDArray[np.uint8]:
    """Exposure gain, gamma and white balance (one LUT), lens blur, sensor noise and, for some
    frames, JPEG compression artefacts; ``strong`` widens blur, noise and JPEG (style 2)."""
    gain = rng.uniform(0.75, 1.25)
    gamma = rng.uniform(0.8, 1.25)
    balance = rng.uniform(0.93, 1.07, 3)
    x = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([np.clip(255.0 * (gain * b * x) ** gamma, 0, 255) for b in balance], axis=-1)
    out = cv2.LUT(image, lut.astype(np.uint8).reshape(1, 256, 3))
    sigma = rng.uniform(0.3, 1.1)
    out = cv2.GaussianBlur(out, (0, 0), sigma)
    height, width = image.shape[:2]
    bank = _noise_bank(width, height)
    oy, ox = rng.integers(0, _NOISE_PAD, 2)
    amp = int(rng.integers(2, 16 if strong else 8))  # std = 16 * amp / 32 = 1..3.5 (7.5) grey
    noise = (bank[oy : oy + height, ox : ox + width] * amp) >> 5
    out = cv2.add(out, noise, dtype=cv2.CV_8U)
    if rng.random() < (0.6 if strong else 0.3):
        quality = int(rng.integers(30 if strong else 50, 90))
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if decoded is not None:
            out = decoded
    return np.asarray(out, dtype=np.uint8)


# --- a whole frame -------------------------------------------------------------------------


def fit_ground(objects: list[SceneObject], default_height: float) -> tuple[float, float, float]:
    """Ground plane (height, slope_z, slope_x) through the bottoms of the labelled objects:
    least squares when there are enough, clamped to gentle slopes."""
    if not objects:
        return default_height, 0.0, 0.0
    pts = np.array([o.location for o in objects], dtype=np.float64)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    if len(objects) < 3 or np.ptp(z) < 5.0:
        return float(np.median(y)), 0.0, 0.0
    A = np.column_stack([np.ones_like(z), z, x])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    slope_z = float(np.clip(coef[1], -0.04, 0.04))
    slope_x = float(np.clip(coef[2], -0.02, 0.02))
    height = float(np.median(y - slope_z * z - slope_x * x))
    return height, slope_z, slope_x


def street_layout(
    objects: list[SceneObject], height: tuple[float, float, float], rng: np.random.Generator
) -> Ground:
    """Road edges that hold the vehicles near the camera's lane, sidewalks beyond."""
    vehicles = [
        o.location[0] for o in objects if o.kind in ("Car", "Van", "Truck", "Tram") and o.location[2] < 40
    ]  # fmt: skip
    lane = rng.uniform(3.0, 3.8)
    left = -rng.uniform(0.5, 2.5) * lane - 1.0
    right = rng.uniform(0.5, 2.5) * lane + 1.0
    if vehicles:
        left = min(left, max(min(vehicles) - 1.4, -14.0))
        right = max(right, min(max(vehicles) + 1.4, 14.0))
    return Ground(
        height=height[0],
        slope_z=height[1],
        slope_x=height[2],
        road_left=left,
        road_right=right,
        sidewalk=rng.uniform(2.0, 4.5),
        lane_width=lane,
    )


def render_frame(
    P: FloatArray,
    size: tuple[int, int],
    objects: list[SceneObject],
    dontcare: list[tuple[float, float, float, float]],
    rng: np.random.Generator,
    ground: Ground | None = None,
    effects: bool = True,
    style: str = "flat",
) -> tuple[NDArray[np.uint8], NDArray[np.uint16], list[PlacedMesh]]:
    """Render one frame in a ``synth.style`` style; returns the BGR image, the object-id
    buffer and the placed meshes of ``objects`` (in the given order, for silhouettes)."""
    if style not in STYLES:
        raise ValueError(f"unknown render style {style!r}; choose from {STYLES}")
    width, height = size
    P = np.asarray(P, dtype=np.float64)
    if ground is None:
        ground = street_layout(objects, fit_ground(objects, 1.65), rng)
    image = np.zeros((height, width, 3), dtype=np.uint8)
    ids = np.zeros((height, width), dtype=np.uint16)
    haze = draw_sky_and_ground(image, P, ground, rng)
    keep_clear = [(o.location[0], o.location[2], 0.5 * max(o.dims[1], o.dims[2])) for o in objects]
    draw_background(image, P, background_parts(ground, rng, keep_clear), haze)
    for b in dontcare:
        draw_dontcare(image, b, rng)
    textured = style in OBJECT_TEXTURE
    if textured:
        cast_shadows(image, P, [footprint(o) for o in objects], rng)
    if style == "detailed":
        contact_shadows(image, P, [footprint(o) for o in objects], rng)
    centre = camera_centre(P)
    placed = [
        place(
            compile_mesh(object_parts(o.kind, o.dims, rng, style)),
            o.rotation_y,
            o.location,
            P,
            centre,
            haze,
        )  # fmt: skip
        for o in objects
    ]
    for k in sorted(range(len(objects)), key=lambda i: -placed[i].distance):
        draw_mesh(image, ids, placed[k], P, objects[k].object_id)
    if textured:
        image = vignette(surface_detail(image, ids, rng, OBJECT_TEXTURE[style]), rng)
    if effects:
        image = camera_effects(image, rng, strong=textured)
    return image, ids, placed


def footprint(obj: SceneObject) -> FloatArray:
    """The 4 bottom corners (camera frame) of an object's 3D box."""
    _, w, l = obj.dims
    local = np.array([[l, 0, w], [l, 0, -w], [-l, 0, -w], [-l, 0, w]], dtype=np.float64) / 2
    return local @ rotation_matrix(obj.rotation_y).T + np.asarray(obj.location, np.float64)
