"""Class shapes as convex parts in the object frame of a KITTI box.

Object frame: x along the length (+x is the front, the way the object faces), y down
(y = 0 is the bottom of the box, y = -h its top), z along the width. Every part lies inside
the labelled box, so the projected 3D box is what the rendered object covers.

A shape is a list of convex ``Part``s; each part has planar convex faces with outward
normals, one base colour, and ``Decal``s: flat polygons drawn on top of one of its faces
(windows, lights, faces of people) when that face is visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# BGR colours (OpenCV order), 0-255.
GLASS = (70.0, 52.0, 40.0)
TYRE = (28.0, 28.0, 30.0)
RIM = (150.0, 150.0, 155.0)
HEADLIGHT_WHITE = (235.0, 245.0, 250.0)
HEADLIGHT_YELLOW = (120.0, 215.0, 250.0)
TAIL_RED = (30.0, 25.0, 205.0)
GRILLE = (35.0, 35.0, 38.0)
PLATE = (225.0, 225.0, 225.0)
UNDERBODY = (18.0, 18.0, 20.0)
BUMPER_BLACK = (38.0, 38.0, 40.0)

CAR_PAINTS = np.array(
    [
        [230, 230, 232], [30, 30, 32], [150, 150, 155], [110, 110, 115], [40, 40, 170],
        [150, 70, 30], [50, 110, 40], [40, 180, 220], [180, 190, 200], [80, 40, 100],
        [200, 210, 215], [60, 60, 60], [30, 80, 150], [120, 90, 60],
    ],
    dtype=np.float64,
)  # fmt: skip
# Style 3 paints with the frequencies of the road (white, black, silvers and greys most):
# BGR, weight.
REAL_CAR_PAINTS = (
    ((235, 236, 238), 0.2), ((22, 22, 24), 0.17), ((165, 165, 168), 0.16),
    ((110, 110, 114), 0.13), ((70, 70, 74), 0.08), ((90, 45, 25), 0.08), ((35, 35, 150), 0.07),
    ((200, 205, 210), 0.05), ((40, 70, 40), 0.02), ((120, 140, 160), 0.02), ((40, 160, 210), 0.02),
)  # fmt: skip
SKIN = np.array([[150, 180, 225], [110, 145, 200], [70, 100, 150], [170, 200, 235]], float)
CLOTH = np.array(
    [[40, 40, 45], [140, 60, 30], [50, 50, 150], [200, 200, 200], [60, 120, 60], [30, 90, 170],
     [120, 120, 120], [90, 40, 120], [20, 150, 220]],
    dtype=np.float64,
)  # fmt: skip
HAIR = np.array([[20, 25, 30], [30, 50, 80], [60, 90, 130], [160, 170, 180]], float)


@dataclass
class Decal:
    """A flat polygon (k, 3) lying on face ``face`` of its part; ``emissive`` skips shading."""

    face: int
    verts: FloatArray
    colour: tuple[float, float, float]
    emissive: bool = False


@dataclass
class Part:
    """A convex solid: faces (list of (k, 3) polygons) with outward unit normals."""

    faces: list[FloatArray]
    normals: FloatArray  # (F, 3)
    colour: tuple[float, float, float]
    decals: list[Decal] = field(default_factory=list)
    underneath: bool = False  # drawn before the object's other parts (wheels, underbody)

    @property
    def center(self) -> FloatArray:
        return np.mean(np.concatenate(self.faces, axis=0), axis=0)

    def face_decal(
        self, face: int, s0: float, s1: float, t0: float, t1: float, colour, emissive=False
    ) -> None:
        """Add a decal covering fractions [s0, s1] x [t0, t1] of quad face ``face``.

        Quads are ordered q0 -> q1 along the bottom edge and q3 -> q2 along the top edge, so
        s runs horizontally and t from bottom (0) to top (1).
        """
        q = self.faces[face]
        s = np.array([[s0], [s1], [s1], [s0]])
        t = np.array([[t0], [t0], [t1], [t1]])
        bottom = q[0] + s * (q[1] - q[0])
        top = q[3] + s * (q[2] - q[3])
        pts = bottom + t * (top - bottom)
        self.decals.append(Decal(face, pts, tuple(colour), emissive))


def _make_part(faces: list[FloatArray], colour) -> Part:
    centre = np.mean(np.concatenate(faces, axis=0), axis=0)
    # Newell's method: robust for any planar polygon, degenerate edges included. Quads are
    # done together; other polygons one by one (same arithmetic, same order of additions).
    normals = np.zeros((len(faces), 3))
    quads = [k for k, f in enumerate(faces) if len(f) == 4]
    if quads:
        q = np.stack([faces[k] for k in quads])
        nxt = np.roll(q, -1, axis=1)
        normals[quads] = np.stack(
            [
                np.sum((q[..., 1] - nxt[..., 1]) * (q[..., 2] + nxt[..., 2]), axis=1),
                np.sum((q[..., 2] - nxt[..., 2]) * (q[..., 0] + nxt[..., 0]), axis=1),
                np.sum((q[..., 0] - nxt[..., 0]) * (q[..., 1] + nxt[..., 1]), axis=1),
            ],
            axis=1,
        )
    for k, f in enumerate(faces):
        if len(f) == 4:
            continue
        nxt = np.roll(f, -1, axis=0)
        normals[k] = [
            np.sum((f[:, 1] - nxt[:, 1]) * (f[:, 2] + nxt[:, 2])),
            np.sum((f[:, 2] - nxt[:, 2]) * (f[:, 0] + nxt[:, 0])),
            np.sum((f[:, 0] - nxt[:, 0]) * (f[:, 1] + nxt[:, 1])),
        ]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    centroids = np.zeros((len(faces), 3))
    if quads:
        centroids[quads] = q.mean(axis=1)
    for k, face in enumerate(faces):
        if len(face) != 4:
            centroids[k] = face.mean(axis=0)
    outward = np.einsum("ij,ij->i", normals, centroids - centre) >= 0
    normals[~outward] *= -1.0
    return Part(faces, normals, (float(colour[0]), float(colour[1]), float(colour[2])))


# Face indices of hexahedra made by ``frustum`` / ``box``.
FRONT, REAR, LEFT, RIGHT, TOP = 0, 1, 2, 3, 4  # LEFT is +z, RIGHT is -z


def frustum(
    bottom: tuple[float, float, float, float],
    top: tuple[float, float, float, float],
    y_bottom: float,
    y_top: float,
    colour,
) -> Part:
    """A hexahedron between rectangle ``bottom`` (x0, x1, z0, z1) at y_bottom and ``top`` at
    y_top (y_top < y_bottom: up is -y). Faces: front (+x), rear, +z side, -z side, top.
    The bottom face is omitted: the camera (above the ground) never sees it."""
    bx0, bx1, bz0, bz1 = bottom
    tx0, tx1, tz0, tz1 = top

    def B(x: float, z: float) -> list[float]:
        return [x, y_bottom, z]

    def T(x: float, z: float) -> list[float]:
        return [x, y_top, z]

    faces = [
        np.array([B(bx1, bz0), B(bx1, bz1), T(tx1, tz1), T(tx1, tz0)]),  # front, s along +z
        np.array([B(bx0, bz1), B(bx0, bz0), T(tx0, tz0), T(tx0, tz1)]),  # rear, s along -z
        np.array([B(bx1, bz1), B(bx0, bz1), T(tx0, tz1), T(tx1, tz1)]),  # +z side, s along -x
        np.array([B(bx0, bz0), B(bx1, bz0), T(tx1, tz0), T(tx0, tz0)]),  # -z side, s along +x
        np.array([T(tx0, tz0), T(tx1, tz0), T(tx1, tz1), T(tx0, tz1)]),  # top
    ]
    return _make_part(faces, colour)


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, colour) -> Part:
    """An axis-aligned box from y0 (bottom, larger y) up to y1."""
    return frustum((x0, x1, z0, z1), (x0, x1, z0, z1), y0, y1, colour)


def disc(xc: float, yc: float, radius: float, z0: float, z1: float, colour, sides: int = 10):
    """A prism with a regular polygon cross-section in the x-y plane (a wheel), axis along z."""
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False) + np.pi / sides
    ring = np.stack([xc + radius * np.cos(a), yc + radius * np.sin(a)], axis=1)
    cap0 = np.column_stack([ring, np.full(sides, z0)])
    cap1 = np.column_stack([ring, np.full(sides, z1)])
    faces = [cap1, cap0[::-1]]
    for k in range(sides):
        m = (k + 1) % sides
        faces.append(np.array([cap0[k], cap0[m], cap1[m], cap1[k]]))
    part = _make_part(faces, colour)
    return part


def _hub(part: Part, xc: float, yc: float, radius: float, colour, sides: int = 8) -> None:
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    for face in (0, 1):
        z = part.faces[face][0, 2]
        hub = np.column_stack([xc + radius * np.cos(a), yc + radius * np.sin(a), np.full(sides, z)])
        part.decals.append(Decal(face, hub, tuple(colour)))


def _wheels(l: float, w: float, radius: float, xs: tuple[float, ...], inset: float) -> list[Part]:
    parts = []
    for x in xs:
        for z0, z1 in ((w / 2 - inset, w / 2), (-w / 2, -w / 2 + inset)):
            wheel = disc(x, -radius, radius, z0, z1, TYRE)
            _hub(wheel, x, -radius, 0.55 * radius, RIM)
            parts.append(wheel)
    return parts


def _lights(body: Part, rng: np.random.Generator, top: float = 0.85, low: float = 0.6) -> None:
    head = HEADLIGHT_WHITE if rng.random() < 0.6 else HEADLIGHT_YELLOW
    for s0, s1 in ((0.04, 0.24), (0.76, 0.96)):
        body.face_decal(FRONT, s0, s1, low, top, head, emissive=True)
        body.face_decal(REAR, s0, s1, low, top, TAIL_RED, emissive=True)
    body.face_decal(FRONT, 0.3, 0.7, low - 0.05, top - 0.05, GRILLE)
    body.face_decal(REAR, 0.38, 0.62, 0.25, 0.45, PLATE)


def _paint(rng: np.random.Generator) -> NDArray[np.float64]:
    base = CAR_PAINTS[rng.integers(len(CAR_PAINTS))]
    return np.clip(base * rng.uniform(0.85, 1.15) + rng.normal(0, 8, 3), 0, 255)


def car(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """Lower body, a narrower cabin leaning back (windscreen slanted more than the rear
    window), glass, wheels at the bottom corners, head lights front, tail lights rear."""
    paint = _paint(rng)
    radius = min(0.21 * h, 0.16 * l, 0.36)
    clear = 0.9 * radius
    belt = h * rng.uniform(0.52, 0.6)
    lx = l / 2
    body = box(-lx + 0.02, lx - 0.02, -clear, -belt, -w / 2 + 0.04, w / 2 - 0.04, paint)
    _lights(body, rng)
    front_end = lx * rng.uniform(0.2, 0.45)  # where the windscreen starts (bonnet ahead)
    rear_end = -lx * rng.uniform(0.6, 0.85)
    cw = w / 2 - 0.12
    cabin = frustum(
        (rear_end, front_end, -cw, cw),
        (rear_end + 0.25 * l * 0.15, front_end - 0.35 * l * 0.2, -cw + 0.1, cw - 0.1),
        -belt,
        -h,
        paint,
    )
    cabin.face_decal(FRONT, 0.06, 0.94, 0.1, 0.92, GLASS)  # windscreen
    cabin.face_decal(REAR, 0.08, 0.92, 0.15, 0.88, GLASS)
    for side in (LEFT, RIGHT):
        cabin.face_decal(side, 0.06, 0.47, 0.12, 0.86, GLASS)
        cabin.face_decal(side, 0.53, 0.94, 0.12, 0.86, GLASS)
    return [body, cabin, *_wheels(l, w, radius, (lx - 1.4 * radius, -lx + 1.4 * radius), 0.2)]


def _real_paint(rng: np.random.Generator) -> NDArray[np.float64]:
    colours = np.array([c for c, _ in REAL_CAR_PAINTS], np.float64)
    weights = np.array([p for _, p in REAL_CAR_PAINTS])
    base = colours[rng.choice(len(colours), p=weights / weights.sum())]
    return np.clip(base * rng.uniform(0.9, 1.1) + rng.normal(0, 5, 3), 0, 255)


def _side_decal(part: Part, face: int, xc: float, yc: float, radius: float, y_low: float,
                y_high: float, colour, sides: int = 16) -> None:  # fmt: skip
    """A disc (xc, yc, radius) cut to y_high <= y <= y_low, on a side face of a frustum: the
    face is planar with z a linear function of y, so each vertex takes the face's z there."""
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = np.stack([xc + radius * np.cos(a), np.clip(yc + radius * np.sin(a), y_high, y_low)], 1)
    q = part.faces[face]  # bottom edge q0 q1, top edge q2 q3
    y_b, y_t, z_b, z_t = q[0, 1], q[3, 1], q[0, 2], q[3, 2]
    z = z_b + (z_t - z_b) * (ring[:, 1] - y_b) / (y_t - y_b)
    part.decals.append(Decal(face, np.column_stack([ring, z]), tuple(colour)))


def sedan(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """Style 3's car: a lower body tucked in at the bumpers and the sills, sloping bonnet and
    boot, a wide glasshouse with slanted glass, wheels inside the body and under it (only
    their lower part and the wheel arches show), a dark underbody, plates on the bumpers."""
    paint = _real_paint(rng)
    radius = min(0.21 * h, 0.16 * l, 0.34) * rng.uniform(0.9, 1.0)
    clear = rng.uniform(0.16, 0.24)  # bumper and sill height
    belt = h * rng.uniform(0.5, 0.58)
    lx = l / 2
    tuck_front, tuck_rear = rng.uniform(0.05, 0.15, 2)
    body = frustum(
        (-lx + tuck_rear, lx - tuck_front, -w / 2 + 0.06, w / 2 - 0.06),
        (-lx + rng.uniform(0.05, 0.2), lx - rng.uniform(0.15, 0.35), -w / 2 + 0.05, w / 2 - 0.05),
        -clear,
        -belt,
        paint,
    )
    if rng.random() < 0.35:  # unpainted bumpers
        for face in (FRONT, REAR):
            body.face_decal(face, 0.0, 1.0, 0.0, 0.3, BUMPER_BLACK)
    lamp = HEADLIGHT_WHITE if rng.random() < 0.6 else HEADLIGHT_YELLOW
    width = rng.uniform(0.12, 0.22)
    for s0, s1 in ((0.03, 0.03 + width), (0.97 - width, 0.97)):
        body.face_decal(FRONT, s0, s1, 0.62, 0.88, lamp, emissive=True)
        body.face_decal(REAR, s0, s1, 0.6, 0.9, TAIL_RED, emissive=True)
    body.face_decal(FRONT, 0.32, 0.68, 0.5, 0.8, GRILLE)
    body.face_decal(FRONT, 0.4, 0.6, 0.15, 0.4, PLATE)
    body.face_decal(REAR, 0.38, 0.62, 0.3, 0.55, PLATE)
    front_end = lx * rng.uniform(0.15, 0.4)
    rear_end = -lx * rng.uniform(0.55, 0.9)
    side = w / 2 - rng.uniform(0.08, 0.12)
    roof_side = w / 2 - rng.uniform(0.2, 0.3)
    rear_top = rear_end + rng.uniform(0.15, 0.5)
    front_top = max(front_end - rng.uniform(0.6, 0.9), rear_top + 0.4)
    cabin = frustum((rear_end, front_end, -side, side), (rear_top, front_top, -roof_side,
                    roof_side), -belt, -h, paint)  # fmt: skip
    glass = np.full(3, rng.uniform(25, 75)) + np.array([rng.uniform(0, 25), 5.0, 0.0])
    cabin.face_decal(FRONT, 0.04, 0.96, 0.06, 0.94, glass)
    cabin.face_decal(REAR, 0.05, 0.95, 0.1, 0.9, glass)
    for face in (LEFT, RIGHT):
        cabin.face_decal(face, 0.04, 0.48, 0.1, 0.88, glass)
        cabin.face_decal(face, 0.52, 0.96, 0.1, 0.88, glass)
    xs = (lx - l * rng.uniform(0.18, 0.23), -lx + l * rng.uniform(0.2, 0.25))
    rim = np.array(RIM) * rng.uniform(0.5, 1.0)
    for x in xs:
        for face in (LEFT, RIGHT):
            _side_decal(body, face, x, -radius, 1.12 * radius, -clear, -belt + 0.05, UNDERBODY)
            _side_decal(body, face, x, -radius, 0.6 * radius, -clear, -belt + 0.05, rim)
    wheels = _wheels(l, w, radius, xs, 0.2)
    for wheel in wheels:  # pulled inside the body: the sill hides their tops
        for polygon in wheel.faces:
            polygon[:, 2] -= np.sign(polygon[:, 2].mean()) * 0.03
        for decal in wheel.decals:
            decal.verts[:, 2] -= np.sign(decal.verts[:, 2].mean()) * 0.03
    underbody = box(-lx + 0.3, lx - 0.3, -0.1, -clear - 0.02, -w / 2 + 0.2, w / 2 - 0.2, UNDERBODY)
    for part in (*wheels, underbody):
        part.underneath = True
    return [underbody, *wheels, body, cabin]


def van(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """Tall box body with a short sloped nose, a big windscreen and side windows."""
    paint = _paint(rng) if rng.random() < 0.5 else np.array([235.0, 235.0, 235.0])
    radius = min(0.16 * h, 0.38)
    clear = 0.8 * radius
    lx = l / 2
    nose = 0.16 * l
    low = box(lx - nose, lx - 0.02, -clear, -0.45 * h, -w / 2 + 0.03, w / 2 - 0.03, paint)
    _lights(low, rng)
    body = frustum(
        (-lx + 0.02, lx - nose + 0.01, -w / 2 + 0.03, w / 2 - 0.03),
        (-lx + 0.02, lx - nose - 0.25 * nose, -w / 2 + 0.05, w / 2 - 0.05),
        -clear,
        -h,
        paint,
    )
    body.face_decal(FRONT, 0.05, 0.95, 0.5, 0.94, GLASS)
    body.face_decal(REAR, 0.08, 0.46, 0.55, 0.9, GLASS)
    body.face_decal(REAR, 0.54, 0.92, 0.55, 0.9, GLASS)
    body.face_decal(REAR, 0.05, 0.15, 0.3, 0.45, TAIL_RED, emissive=True)
    body.face_decal(REAR, 0.85, 0.95, 0.3, 0.45, TAIL_RED, emissive=True)
    n_windows = 2 if rng.random() < 0.5 else 3
    for side in (LEFT, RIGHT):
        # s runs along -x for LEFT and +x for RIGHT; front windows at the front end
        for k in range(n_windows):
            a, b = 0.05 + k * 0.9 / n_windows, 0.05 + (k + 0.85) * 0.9 / n_windows
            if side == LEFT:
                a, b = 1 - b, 1 - a
            body.face_decal(side, a, b, 0.58, 0.88, GLASS)
    return [low, body, *_wheels(l, w, radius, (lx - 2.0 * radius, -lx + 1.8 * radius), 0.22)]


def truck(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """A cab at the front and a taller cargo box behind it on a chassis."""
    cab_colour = _paint(rng)
    cargo_colour = np.clip(rng.uniform(90, 240) + rng.normal(0, 20, 3), 0, 255)
    radius = min(0.15 * h, 0.52)
    lx = l / 2
    cab_len = min(2.3, 0.3 * l)
    chassis_top = 2.0 * radius
    cab = box(lx - cab_len, lx - 0.02, -0.7 * radius, -0.82 * h, -w / 2 + 0.05, w / 2 - 0.05,
              cab_colour)  # fmt: skip
    cab.face_decal(FRONT, 0.06, 0.94, 0.55, 0.9, GLASS)
    cab.face_decal(FRONT, 0.05, 0.2, 0.15, 0.28, HEADLIGHT_WHITE, emissive=True)
    cab.face_decal(FRONT, 0.8, 0.95, 0.15, 0.28, HEADLIGHT_WHITE, emissive=True)
    cab.face_decal(FRONT, 0.3, 0.7, 0.12, 0.4, GRILLE)
    for side in (LEFT, RIGHT):
        a, b = (0.05, 0.45) if side == LEFT else (0.55, 0.95)
        cab.face_decal(side, a, b, 0.55, 0.88, GLASS)
    chassis = box(-lx + 0.1, lx - cab_len, -0.8 * radius, -chassis_top, -w / 2 + 0.2,
                  w / 2 - 0.2, GRILLE)  # fmt: skip
    cargo = box(-lx + 0.02, lx - cab_len - 0.15, -chassis_top, -h, -w / 2 + 0.02, w / 2 - 0.02,
                cargo_colour)  # fmt: skip
    cargo.face_decal(REAR, 0.03, 0.12, 0.02, 0.1, TAIL_RED, emissive=True)
    cargo.face_decal(REAR, 0.88, 0.97, 0.02, 0.1, TAIL_RED, emissive=True)
    cargo.face_decal(REAR, 0.49, 0.51, 0.05, 0.95, GRILLE)  # door seam
    xs = (lx - 0.6 * cab_len, -lx + 1.3 * radius, -lx + 3.5 * radius)
    return [chassis, cargo, cab, *_wheels(l, w, radius, xs, 0.3)]


def tram(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """A long box on low bogies with a row of windows and a coloured band."""
    colour = np.clip(np.array([60, 60, 200]) * rng.uniform(0.6, 1.2) + rng.normal(0, 30, 3), 0, 255)
    lx = l / 2
    body = frustum(
        (-lx + 0.02, lx - 0.02, -w / 2 + 0.02, w / 2 - 0.02),
        (-lx + 0.3, lx - 0.3, -w / 2 + 0.08, w / 2 - 0.08),
        -0.35,
        -h * 0.93,
        (235.0, 235.0, 235.0),
    )
    roof = box(-lx * 0.5, lx * 0.5, -h * 0.93, -h, -w / 4, w / 4, (90.0, 90.0, 95.0))
    n = max(3, int(l / 2.2))
    for side in (LEFT, RIGHT):
        body.face_decal(side, 0.0, 1.0, 0.05, 0.3, tuple(colour))
        for k in range(n):
            body.face_decal(side, (k + 0.15) / n, (k + 0.85) / n, 0.45, 0.85, GLASS)
    for face in (FRONT, REAR):
        body.face_decal(face, 0.08, 0.92, 0.5, 0.9, GLASS)
        body.face_decal(face, 0.0, 1.0, 0.05, 0.3, tuple(colour))
    body.face_decal(FRONT, 0.1, 0.22, 0.32, 0.42, HEADLIGHT_WHITE, emissive=True)
    body.face_decal(FRONT, 0.78, 0.9, 0.32, 0.42, HEADLIGHT_WHITE, emissive=True)
    body.face_decal(REAR, 0.1, 0.22, 0.32, 0.42, TAIL_RED, emissive=True)
    body.face_decal(REAR, 0.78, 0.9, 0.32, 0.42, TAIL_RED, emissive=True)
    bogies = [box(x - 1.0, x + 1.0, 0.0, -0.35, -w / 2 + 0.3, w / 2 - 0.3, TYRE)
              for x in (-lx + 2.0, lx - 2.0)]  # fmt: skip
    return [*bogies, body, roof]


def _person_parts(
    h: float,
    w: float,
    l: float,
    rng: np.random.Generator,
    stride: float,
    x_shift: float = 0.0,
    y_base: float = 0.0,
    legs: bool = True,
    lean: float = 0.0,
) -> list[Part]:
    """Legs, torso, arms and head of a person facing +x (face decal on the front of the
    head, hair on the back), standing on y_base and reaching up to y_base - h."""
    skin = tuple(SKIN[rng.integers(len(SKIN))])
    shirt = tuple(CLOTH[rng.integers(len(CLOTH))])
    trousers = tuple(CLOTH[rng.integers(len(CLOTH))] * 0.7)
    hair = tuple(HAIR[rng.integers(len(HAIR))])
    hw = min(w / 2, 0.3)
    depth = min(l / 2, 0.16)
    leg_top, torso_top, head_top = y_base - 0.47 * h, y_base - 0.82 * h, y_base - h
    parts = []
    if legs:
        for z0, z1, sx in ((0.03, 0.85 * hw * 0.7, stride), (-0.85 * hw * 0.7, -0.03, -stride)):
            parts.append(
                frustum(
                    (x_shift + sx - 0.07, x_shift + sx + 0.07, z0, z1),
                    (x_shift - 0.08, x_shift + 0.08, z0, z1),
                    y_base,
                    leg_top,
                    trousers,
                )
            )
    tx = x_shift + lean
    torso = frustum(
        (x_shift - depth * 0.7, x_shift + depth * 0.7, -0.62 * hw, 0.62 * hw),
        (tx - depth * 0.8, tx + depth * 0.8, -0.72 * hw, 0.72 * hw),
        leg_top,
        torso_top,
        shirt,
    )
    parts.append(torso)
    for sign in (1.0, -1.0):
        z0, z1 = sorted((sign * 0.74 * hw, sign * 0.98 * hw))
        swing = -sign * stride * 0.6
        parts.append(
            frustum(
                (tx + swing - 0.05, tx + swing + 0.05, z0, z1),
                (tx - 0.06, tx + 0.06, z0, z1),
                leg_top + 0.05 * h,
                torso_top + 0.01 * h,
                shirt,
            )
        )
    hs = min(0.105, 0.4 * hw)
    head = box(tx + lean * 0.3 - hs, tx + lean * 0.3 + hs, torso_top - 0.01 * h, head_top, -hs, hs,
               skin)  # fmt: skip
    head.face_decal(FRONT, 0.0, 1.0, 0.8, 1.0, hair)
    head.face_decal(FRONT, 0.2, 0.38, 0.5, 0.62, (40.0, 40.0, 40.0))  # eyes
    head.face_decal(FRONT, 0.62, 0.8, 0.5, 0.62, (40.0, 40.0, 40.0))
    head.face_decal(REAR, 0.0, 1.0, 0.15, 1.0, hair)
    head.face_decal(TOP, 0.0, 1.0, 0.0, 1.0, hair)
    for side in (LEFT, RIGHT):
        a, b = (0.5, 1.0) if side == LEFT else (0.0, 0.5)  # back half of the side is hair
        head.face_decal(side, a, b, 0.35, 1.0, hair)
    parts.append(head)
    return parts


def pedestrian(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    stride = rng.uniform(0.0, min(0.3, l / 2 - 0.08))
    return _person_parts(h, w, l, rng, stride)


def person_sitting(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """A person on a bench: thighs forward at seat height, shins down, upper body above."""
    seat = -0.36 * h
    trousers = tuple(CLOTH[rng.integers(len(CLOTH))] * 0.7)
    hw = min(w / 2, 0.3)
    lx = l / 2
    bench = box(
        -lx + 0.02, 0.05, 0.0, seat + 0.04, -w / 2 + 0.02, w / 2 - 0.02, (60.0, 90.0, 110.0)
    )
    thighs = box(-0.1, lx - 0.08, seat + 0.04, seat - 0.1, -0.7 * hw, 0.7 * hw, trousers)
    shins = box(lx - 0.2, lx - 0.06, 0.0, seat + 0.04, -0.6 * hw, 0.6 * hw, trousers)
    upper = _person_parts((h - 0.36 * h) / 0.53, w, l, rng, 0.0, x_shift=-0.05, y_base=seat,
                          legs=False)  # fmt: skip
    return [bench, thighs, shins, *upper]


def cyclist(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """A bicycle with its wheels along the length axis and a rider leaning forward."""
    lx = l / 2
    radius = min(0.34, 0.27 * l, 0.22 * h)
    frame_colour = tuple(CAR_PAINTS[rng.integers(len(CAR_PAINTS))])
    parts = []
    for x in (lx - radius - 0.01, -lx + radius + 0.01):
        wheel = disc(x, -radius, radius, -0.025, 0.025, TYRE, sides=12)
        _hub(wheel, x, -radius, 0.82 * radius, (95.0, 95.0, 100.0), sides=12)
        parts.append(wheel)
    bar = 2.1 * radius
    parts.append(box(-lx + radius, lx - radius, -1.1 * radius, -bar, -0.02, 0.02, frame_colour))
    parts.append(box(lx - radius - 0.04, lx - radius + 0.02, -radius, -bar - 0.12, -0.02, 0.02,
                     frame_colour))  # fmt: skip
    parts.append(box(lx - radius - 0.06, lx - radius + 0.04, -bar - 0.1, -bar - 0.14,
                     -min(w / 2, 0.28), min(w / 2, 0.28), GRILLE))  # fmt: skip
    rider_h = h - bar * 0.5
    rider = _person_parts(
        rider_h, w, l, rng, stride=0.12, x_shift=-0.1, y_base=-bar * 0.5 - 0.05,
        lean=min(0.3, 0.2 * l),
    )  # fmt: skip
    return parts + rider


def misc(h: float, w: float, l: float, rng: np.random.Generator) -> list[Part]:
    """Box-ish clutter (trailers, containers, carts): one or two boxes."""
    colour = np.clip(rng.uniform(50, 220, 3), 0, 255)
    lx = l / 2
    main = box(-lx + 0.02, lx - 0.02, -0.1 * h, -h * rng.uniform(0.7, 1.0), -w / 2 + 0.02,
               w / 2 - 0.02, colour)  # fmt: skip
    parts = [main]
    if rng.random() < 0.5:
        parts.append(box(-lx * 0.5, lx * 0.5, 0.0, -0.1 * h, -w / 2 + 0.2, w / 2 - 0.2, TYRE))
    return parts


SHAPES = {
    "Car": car,
    "Van": van,
    "Truck": truck,
    "Tram": tram,
    "Pedestrian": pedestrian,
    "Person_sitting": person_sitting,
    "Cyclist": cyclist,
    "Misc": misc,
}


# Shapes a style draws differently from style 1 and 2 (synth.style.STYLES).
STYLE_SHAPES: dict[str, dict] = {"detailed": {"Car": sedan}}


def object_parts(kind: str, dims_hwl, rng: np.random.Generator, style: str = "flat") -> list[Part]:
    """The parts of a labelled object of class ``kind`` with dims (h, w, l) in ``style``."""
    h, w, l = (max(float(v), 0.05) for v in dims_hwl)
    builder = STYLE_SHAPES.get(style, {}).get(kind) or SHAPES.get(kind, misc)
    return builder(h, w, l, rng)
