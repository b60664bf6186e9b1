"""Build the sample level "market" and write it next to this script as market.glb.

An outdoor market square, 40 m x 40 m of ground: five buildings around it (walls with real doorways
and recessed windows), an arcade in front of the west building, a small shop room (an interior), six
market stalls along a central aisle, tables, crates, barrels, lamp posts, a cart, a fountain, benches
and three skinned humanoid characters.

Units are metres. Axes follow glTF: +Y is up and the ground is the XZ plane at y = 0; +X is east and
+Z is south (so north is -Z). The output is deterministic: the only randomness is a seeded
numpy generator, and the GLB writer sorts its JSON keys, so two runs give byte-identical files.

Run from the repository root: python assets/market/build.py
"""
from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh
from trimesh import creation

from bake.formats import gltf
from bake.scene import add_mesh, load_level

OUT = Path(__file__).with_name("market.glb")
SEED = 20240613
GROUND_HALF = 20.0  # the ground covers x, z in [-20, 20]
STOREY = 3.0  # floor-to-floor height of the buildings
WALL = 0.4  # building wall thickness; window panels sit 0.2 m behind the facade, inside it
RECESS = 0.2
DOOR_W, DOOR_H = 1.4, 2.4
WIN_W, WIN_H, WIN_SILL = 1.0, 1.3, 1.0
#: Box kept free of every object (checked after writing): the central aisle, from the ground to 3 m.
CLEAR_AISLE = (np.array([-11.5, 0.0, -4.4]), np.array([13.5, 3.0, 4.4]))

Placement = tuple[float, float, float, float]  # x, y, z, yaw in degrees (rotation about +Y)


@dataclass
class Part:
    """Triangles with per-vertex unit normals, in the frame of whoever built them."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64, counter-clockwise seen from outside
    normals: np.ndarray  # (n, 3)


# ---------------------------------------------------------------------------------------------------
# Geometry helpers


def flat(mesh: trimesh.Trimesh) -> Part:
    """Faceted shading: every triangle gets its own three vertices, so normals are per face."""
    vertices = mesh.vertices[mesh.faces].reshape(-1, 3)
    return Part(vertices, np.arange(len(vertices)).reshape(-1, 3), np.repeat(mesh.face_normals, 3, axis=0))


def smooth(mesh: trimesh.Trimesh) -> Part:
    """Smooth shading for round shapes (capsules, spheres): averaged normals on shared vertices."""
    return Part(np.array(mesh.vertices), np.array(mesh.faces), np.array(mesh.vertex_normals))


def creased(mesh: trimesh.Trimesh) -> Part:
    """Smooth sides, sharp rims: trimesh splits vertices along edges sharper than 30 degrees
    (cylinders and rings would otherwise get normals averaged between cap and side)."""
    return smooth(mesh.smooth_shaded)


def merge(parts: Iterable[Part]) -> Part:
    """One part from many (pieces may overlap: the baker needs no booleans)."""
    parts = list(parts)
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return Part(np.concatenate([p.vertices for p in parts]),
                np.concatenate([p.faces + o for p, o in zip(parts, offsets)]),
                np.concatenate([p.normals for p in parts]))


def moved(part: Part, matrix: np.ndarray) -> Part:
    """The part under a proper (det > 0) 4x4 transform; normals use the inverse transpose."""
    linear = matrix[:3, :3]
    assert np.linalg.det(linear) > 0, "a mirroring transform would flip the winding"
    normals = part.normals @ np.linalg.inv(linear)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Part(part.vertices @ linear.T + matrix[:3, 3], part.faces, normals)


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """4x4: rotate `yaw` degrees about +Y, then translate."""
    m = trimesh.transformations.rotation_matrix(np.radians(yaw), [0, 1, 0])
    m[:3, 3] = (x, y, z)
    return m


def box(lo: Iterable[float], hi: Iterable[float]) -> Part:
    """Axis-aligned flat-shaded box between two corners."""
    return flat(creation.box(bounds=np.array([lo, hi], dtype=np.float64)))


def cylinder(radius: float, p0: Iterable[float], p1: Iterable[float], sections: int = 16) -> Part:
    """Cylinder from point p0 to point p1 (cap centres)."""
    return creased(creation.cylinder(radius=radius, sections=sections, segment=np.array([p0, p1], float)))


def ring(r_min: float, r_max: float, y0: float, y1: float, sections: int = 32) -> Part:
    """Vertical annulus (a hoop or a basin wall) around the Y axis, from y0 to y1."""
    return creased(creation.annulus(r_min=r_min, r_max=r_max, sections=sections,
                                    segment=np.array([[0, y0, 0], [0, y1, 0]], float)))


def capsule(radius: float, p0: np.ndarray, p1: np.ndarray, count: tuple[int, int] = (12, 12)) -> Part:
    """Capsule whose hemisphere centres are p0 and p1."""
    d = np.asarray(p1, float) - np.asarray(p0, float)
    m = trimesh.geometry.align_vectors([0, 0, 1], d / np.linalg.norm(d))
    m[:3, 3] = (np.asarray(p0) + np.asarray(p1)) / 2
    return smooth(creation.capsule(height=float(np.linalg.norm(d)), radius=radius, count=list(count), transform=m))


def sphere(radius: float, centre: Iterable[float], subdivisions: int = 2) -> Part:
    """Smooth icosphere around `centre`."""
    m = creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(np.asarray(centre, float))
    return smooth(m)


def hull(points: np.ndarray) -> Part:
    """Flat-shaded convex hull: used for the wedge-shaped voussoirs of an arch."""
    return flat(trimesh.convex.convex_hull(points))


# ---------------------------------------------------------------------------------------------------
# Writing


def tags_extras(tags: list[str] | None) -> dict | None:
    return {"bake": {"tags": tags}} if tags else None


def add_object(writer: gltf.Writer, name: str, part: Part, tags: list[str] | None = None,
               matrix: np.ndarray | None = None) -> int:
    """A node with its own mesh (the node's matrix is written only when it is not the identity)."""
    return add_mesh(writer, name, part.vertices, part.faces, normals=part.normals,
                    extras=tags_extras(tags), matrix=matrix)


def add_instances(writer: gltf.Writer, prefix: str, part: Part, placements: list[Placement],
                  tags: list[str] | None = None) -> None:
    """One mesh shared by one node per placement (glTF instancing), each node with a T/R transform.

    add_mesh always makes a new mesh, so it writes the first node; the others are appended by hand.
    """
    first = add_object(writer, f"{prefix}_00", part, tags)
    mesh = writer.json["nodes"][first]["mesh"]
    for k, (x, y, z, yaw) in enumerate(placements):
        if k == 0:
            node = writer.json["nodes"][first]
        else:
            node = {"name": f"{prefix}_{k:02d}", "mesh": mesh}
            if tags:
                node["extras"] = tags_extras(tags)
            writer.json["nodes"].append(node)
            writer.json["scenes"][0]["nodes"].append(len(writer.json["nodes"]) - 1)
        node["translation"] = [float(x), float(y), float(z)]
        if yaw:
            half = np.radians(yaw) / 2
            node["rotation"] = [0.0, float(np.sin(half)), 0.0, float(np.cos(half))]


# ---------------------------------------------------------------------------------------------------
# Ground and walls


def ground(cells: int = 120) -> Part:
    """A flat grid of cells x cells quads over the whole level (fine, so per-vertex AO has detail)."""
    t = np.linspace(-GROUND_HALF, GROUND_HALF, cells + 1)
    x, z = np.meshgrid(t, t)  # row r runs along +X at z = t[r]
    vertices = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    r, c = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    a = (r * (cells + 1) + c).ravel()
    b, south, diag = a + 1, a + cells + 1, a + cells + 2
    # (a, south, b): edge +Z then +X, so the normal is +Z x +X = +Y (up).
    faces = np.concatenate([np.stack([a, south, b], 1), np.stack([b, south, diag], 1)])
    return Part(vertices, faces, np.tile([0.0, 1.0, 0.0], (len(vertices), 1)))


@dataclass(frozen=True)
class Opening:
    """A hole in a wall, in the wall's frame (u along it, v up). Windows get a recessed back panel and
    a sill; doors go down to the ground and get a protruding lintel over the gap."""

    u0: float
    u1: float
    v0: float
    v1: float
    window: bool


def door(u: float, width: float = DOOR_W, height: float = DOOR_H) -> Opening:
    return Opening(u - width / 2, u + width / 2, 0.0, height, window=False)


def window(u: float, sill: float, width: float = WIN_W, height: float = WIN_H) -> Opening:
    return Opening(u - width / 2, u + width / 2, sill, sill + height, window=True)


def wall(length: float, height: float, openings: list[Opening], thickness: float = WALL) -> Part:
    """A wall in its own frame: u = x in [0, length], v = y in [0, height], facade at z = 0 facing +z,
    body in z in [-thickness, 0].

    The wall is built around its holes: the u axis is cut at every opening edge, and each column is
    filled with boxes wherever no opening covers it (so a door leaves a real gap with wall above it).
    """
    cuts = sorted({0.0, length, *(o.u0 for o in openings), *(o.u1 for o in openings)})
    parts = []
    for a, b in zip(cuts, cuts[1:]):
        holes = [o for o in openings if o.u0 <= a and b <= o.u1]
        levels = sorted({0.0, height, *(o.v0 for o in holes), *(o.v1 for o in holes)})
        start = None  # bottom of the solid run being collected in this column
        for c, d in zip(levels, levels[1:]):
            open_here = any(o.v0 <= c and d <= o.v1 for o in holes)
            if not open_here and start is None:
                start = c
            if open_here and start is not None:
                parts.append(box((a, start, -thickness), (b, c, 0.0)))
                start = None
        if start is not None:
            parts.append(box((a, start, -thickness), (b, height, 0.0)))
    for o in openings:
        if o.window:
            parts.append(box((o.u0, o.v0, -RECESS - 0.05), (o.u1, o.v1, -RECESS)))  # glazing panel
            parts.append(box((o.u0 - 0.08, o.v0 - 0.08, -thickness), (o.u1 + 0.08, o.v0, 0.08)))  # sill
        else:
            parts.append(box((o.u0 - 0.15, o.v1, 0.0), (o.u1 + 0.15, o.v1 + 0.25, 0.06)))  # lintel
    return merge(parts)


def side_frame(x0: float, x1: float, z0: float, z1: float, side: str) -> tuple[np.ndarray, float]:
    """(4x4 wall-to-world matrix, length) for one side of a rectangular footprint; the wall frame's
    +z is the side's outward normal, its u axis runs counter-clockwise seen from above."""
    normal, origin, length = {
        "+z": ((0, 0, 1), (x0, 0, z1), x1 - x0), "-z": ((0, 0, -1), (x1, 0, z0), x1 - x0),
        "+x": ((1, 0, 0), (x1, 0, z1), z1 - z0), "-x": ((-1, 0, 0), (x0, 0, z0), z1 - z0),
    }[side]
    n = np.array(normal, float)
    m = np.eye(4)
    m[:3, 0] = np.cross([0, 1, 0], n)  # u: up x normal, so (u, up, normal) is right-handed
    m[:3, 1] = (0, 1, 0)
    m[:3, 2] = n
    m[:3, 3] = origin
    return m, length


def along(frame: np.ndarray, p: float, side: str) -> float:
    """The wall coordinate u of world coordinate p (x for a +-z side, z for a +-x side)."""
    axis = 0 if side in ("+z", "-z") else 2
    return float((p - frame[axis, 3]) * frame[axis, 0])  # the u axis is +-1 along that world axis


# ---------------------------------------------------------------------------------------------------
# Buildings, arcade, shop


@dataclass(frozen=True)
class BuildingSpec:
    name: str
    x0: float
    x1: float
    z0: float
    z1: float
    height: float
    facade: str  # the side facing the square: "+x", "-x", "+z" or "-z"
    doors: tuple[float, ...]  # door centres along the facade, as world x (for +-z) or world z (for +-x)


BUILDINGS = [
    BuildingSpec("building_north", -14.0, 8.0, -20.0, -15.0, 8.0, "+z", (-9.0, -2.0, 4.0)),
    BuildingSpec("building_northeast", 10.0, 20.0, -20.0, -14.0, 10.0, "+z", (13.0, 17.0)),
    BuildingSpec("building_east", 15.0, 20.0, -10.0, 10.0, 7.0, "-x", (-6.0, 2.0, 7.0)),
    BuildingSpec("building_south", -10.0, 12.0, 15.0, 20.0, 9.0, "-z", (-6.0, 1.0, 8.0)),
    # Its doors open into the arcade bays (centred on odd z between the arcade's columns).
    BuildingSpec("building_west", -20.0, -15.0, -12.0, 8.0, 6.0, "+x", (-7.0, -1.0, 3.0)),
]


def window_openings(length: float, height: float, doors: list[float], margin: float = 1.2,
                    spacing: float = 2.5) -> list[Opening]:
    """Evenly spaced windows on every storey that fits; ground-floor windows give way to doors."""
    count = int((length - 2 * margin - WIN_W) // spacing) + 1
    first = (length - (count - 1) * spacing) / 2
    out = []
    for storey in range(int(height // STOREY)):
        sill = storey * STOREY + WIN_SILL
        if sill + WIN_H > height - 0.4:
            break
        for k in range(count):
            u = first + k * spacing
            if storey == 0 and any(abs(u - d) < (DOOR_W + WIN_W) / 2 + 0.3 for d in doors):
                continue
            out.append(window(u, sill))
    return out


def building(spec: BuildingSpec) -> Part:
    """A hollow shell: the facade has doors and windows, the two side walls windows, the back wall
    none; inner floor slabs per storey, a roof slab and a cornice along the facade."""
    parts = []
    for side in ("+x", "-x", "+z", "-z"):
        frame, length = side_frame(spec.x0, spec.x1, spec.z0, spec.z1, side)
        if side == spec.facade:
            doors = [along(frame, d, side) for d in spec.doors]
            openings = [door(u) for u in doors] + window_openings(length, spec.height, doors)
            cornice = box((0.0, spec.height - 0.35, 0.0), (length, spec.height, 0.3))
            parts.append(moved(merge([wall(length, spec.height, openings), cornice]), frame))
        elif side[1] != spec.facade[1]:  # a side wall (perpendicular to the facade)
            parts.append(moved(wall(length, spec.height, window_openings(length, spec.height, [])), frame))
        else:  # the back wall, at the edge of the level
            parts.append(moved(wall(length, spec.height, []), frame))
    inner = ((spec.x0 + WALL, spec.z0 + WALL), (spec.x1 - WALL, spec.z1 - WALL))
    for storey in range(1, int(spec.height // STOREY)):
        y = storey * STOREY
        parts.append(box((inner[0][0], y - 0.2, inner[0][1]), (inner[1][0], y, inner[1][1])))
    parts.append(box((spec.x0, spec.height, spec.z0), (spec.x1, spec.height + 0.25, spec.z1)))
    return merge(parts)


def arcade(x: float = -12.5, z0: float = -10.0, z1: float = 6.0, back: float = -15.0,
           spacing: float = 2.0, spring: float = 3.0) -> Part:
    """A row of columns along z at x, semicircular arches between them (built from wedge segments),
    spandrel fill above the arches, and a roof slab reaching back to the west building's facade."""
    radius, depth = 0.22, 0.44
    r_out = spacing / 2
    r_in = r_out - radius
    top = spring + r_out  # the crown of the arches is where the roof slab starts
    zs = np.arange(z0, z1 + 1e-9, spacing)
    parts = []
    for zc in zs:
        parts.append(box((x - 0.3, 0.0, zc - 0.3), (x + 0.3, 0.2, zc + 0.3)))  # plinth
        parts.append(cylinder(radius, (x, 0.2, zc), (x, spring - 0.15, zc), sections=16))
        parts.append(box((x - 0.28, spring - 0.15, zc - 0.28), (x + 0.28, spring, zc + 0.28)))  # capital
    fx = np.array([x - depth / 2, x + depth / 2])
    for zm in (zs[:-1] + zs[1:]) / 2:
        angles = np.linspace(0.0, np.pi, 13)
        for a0, a1 in zip(angles, angles[1:]):  # one voussoir per 15 degrees
            pts = [(px, spring + r * np.sin(a), zm + r * np.cos(a)) for a in (a0, a1) for r in (r_in, r_out)
                   for px in fx]
            parts.append(hull(np.array(pts)))
        edges = np.linspace(0.0, r_out, 9)
        for e0, e1 in zip(edges, edges[1:]):
            # Each slice starts at the outer ring's height at its far edge, so it overlaps the ring
            # and never dips into the opening (r_out^2 - r_in^2 > e1^2 - e0^2 for these slices).
            bottom = spring + np.sqrt(max(r_out ** 2 - e1 ** 2, 0.0))
            for sign in (-1, 1):
                za, zb = sorted((zm + sign * e0, zm + sign * e1))
                parts.append(box((fx[0], bottom, za), (fx[1], top, zb)))
    parts.append(box((back, top, z0 - 0.4), (x + 0.35, top + 0.3, z1 + 0.4)))
    return merge(parts)


SHOP = (-19.0, -13.0, 11.0, 17.0)  # x0, x1, z0, z1 of the shop room's outer walls


def shop_room(height: float = 3.45, thickness: float = 0.25) -> Part:
    """A closed room: four walls (a door on the east side, towards the square, and one recessed
    window on the north side), a floor slab and a ceiling slab."""
    x0, x1, z0, z1 = SHOP
    parts = []
    for side in ("+x", "-x", "+z", "-z"):
        frame, length = side_frame(x0, x1, z0, z1, side)
        openings = {"+x": [door(along(frame, 14.0, side), width=1.2, height=2.2)],
                    "-z": [window(length / 2, sill=1.1, width=1.2, height=1.0)]}.get(side, [])
        parts.append(moved(wall(length, height, openings, thickness), frame))
    parts.append(box((x0 + thickness, 0.0, z0 + thickness), (x1 - thickness, 0.1, z1 - thickness)))
    parts.append(box((x0, height - 0.25, z0), (x1, height, z1)))
    return merge(parts)


def shop_counter() -> Part:
    return merge([box((-17.2, 0.1, 13.2), (-15.0, 1.0, 13.8)), box((-17.3, 1.0, 13.1), (-14.9, 1.05, 13.9))])


def shop_shelf() -> Part:
    """Three uprights and three boards along the shop's west wall."""
    parts = [box((-18.7, 0.1, z - 0.03), (-18.3, 2.2, z + 0.03)) for z in (12.0, 14.0, 16.0)]
    parts += [box((-18.7, y, 11.97), (-18.3, y + 0.04, 16.03)) for y in (0.5, 1.1, 1.7, 2.2)]
    return merge(parts)


# ---------------------------------------------------------------------------------------------------
# Props (each built in its own frame, resting on y = 0)


def stall(rng: np.random.Generator) -> Part:
    """Four posts, a counter and a slanted awning; the counter faces local +z. Footprint: x in
    [-1.6, 1.6], z in [-1.0, 1.35] (the awning overhangs the front)."""
    parts = []
    for px in (-1.45, 1.45):
        parts.append(box((px - 0.05, 0.0, -0.9), (px + 0.05, 2.6, -0.8)))  # back posts, taller
        parts.append(box((px - 0.05, 0.0, 0.8), (px + 0.05, 2.2, 0.9)))  # front posts
    parts.append(box((-1.4, 0.0, 0.35), (1.4, 0.95, 0.9)))  # counter
    parts.append(box((-1.45, 0.95, 0.3), (1.45, 1.0, 1.0)))  # counter top
    # The awning rests on the post tops (back 2.6 at z=-0.85, front 2.2 at z=0.85), extended forward.
    slope = np.arctan2(0.4, 1.7)
    z_back, z_front = -1.0, 1.35
    length = (z_front - z_back) / np.cos(slope)
    awning = box((-1.6, 0.0, -length / 2), (1.6, 0.04, length / 2))
    z_mid = (z_back + z_front) / 2
    m = trimesh.transformations.rotation_matrix(slope, [1, 0, 0])
    m[:3, 3] = (0.0, 2.6 - np.tan(slope) * (z_mid + 0.85), z_mid)
    parts.append(moved(awning, m))
    for _ in range(6):  # produce on the counter
        r = rng.uniform(0.07, 0.12)
        parts.append(sphere(r, (rng.uniform(-1.2, 1.2), 1.0 + r, rng.uniform(0.45, 0.85)), subdivisions=1))
    return merge(parts)


def table(width: float, depth: float, height: float = 0.75) -> Part:
    """A top and four legs, centred on the origin."""
    w, d = width / 2, depth / 2
    parts = [box((-w, height - 0.05, -d), (w, height, d))]
    parts += [box((sx * (w - 0.1) - 0.03, 0.0, sz * (d - 0.1) - 0.03),
                  (sx * (w - 0.1) + 0.03, height - 0.05, sz * (d - 0.1) + 0.03))
              for sx in (-1, 1) for sz in (-1, 1)]
    return merge(parts)


def crate(size: float = 0.6, batten: float = 0.06) -> Part:
    """A slatted crate: a slightly smaller core with battens along its twelve edges."""
    h = size / 2
    parts = [box((-h + 0.02, 0.0, -h + 0.02), (h - 0.02, size - 0.02, h - 0.02))]
    lo, hi = (-h, 0.0, -h), (h, size, h)
    for axis in range(3):  # four battens run along each axis, one at each edge parallel to it
        others = [k for k in range(3) if k != axis]
        for corner in itertools.product((False, True), repeat=2):
            b_lo, b_hi = list(lo), list(hi)
            for k, at_hi in zip(others, corner):
                if at_hi:
                    b_lo[k] = hi[k] - batten
                else:
                    b_hi[k] = lo[k] + batten
            parts.append(box(b_lo, b_hi))
    return merge(parts)


def barrel(radius: float = 0.3, height: float = 0.9) -> Part:
    """A 32-sided cylinder with three iron hoops."""
    parts = [cylinder(radius, (0, 0, 0), (0, height, 0), sections=32)]
    for y in (0.1, height / 2, height - 0.1):
        parts.append(ring(radius - 0.005, radius + 0.015, y - 0.02, y + 0.02, sections=32))
    return merge(parts)


def lamp_post() -> Part:
    """Base, post, an arm along local +x and a hanging lantern (its lowest point is 3.15 m up)."""
    return merge([
        box((-0.15, 0.0, -0.15), (0.15, 0.3, 0.15)),
        cylinder(0.06, (0, 0.3, 0), (0, 3.7, 0), sections=16),
        box((0.0, 3.6, -0.03), (0.7, 3.66, 0.03)),
        box((0.58, 3.45, -0.02), (0.62, 3.6, 0.02)),
        sphere(0.15, (0.6, 3.3, 0.0), subdivisions=2),
        box((0.48, 3.42, -0.12), (0.72, 3.47, 0.12)),
    ])


def cart() -> Part:
    """A two-wheeled hand cart: a boarded bed, wheels on an axle, shafts along local +z on props."""
    parts = [box((-0.6, 0.75, -1.0), (0.6, 0.85, 1.0))]
    for sx in (-1, 1):
        parts.append(box((sx * 0.6 - 0.03, 0.85, -1.0), (sx * 0.6 + 0.03, 1.15, 1.0)))
        parts.append(cylinder(0.5, (sx * 0.68, 0.5, 0), (sx * 0.76, 0.5, 0), sections=24))  # wheel
        parts.append(cylinder(0.08, (sx * 0.64, 0.5, 0), (sx * 0.82, 0.5, 0), sections=12))  # hub
        parts.append(box((sx * 0.4 - 0.03, 0.72, 0.9), (sx * 0.4 + 0.03, 0.78, 2.6)))  # shaft
        parts.append(box((sx * 0.4 - 0.025, 0.0, 2.35), (sx * 0.4 + 0.025, 0.72, 2.4)))  # prop
    for sz in (-1, 1):
        parts.append(box((-0.6, 0.85, sz * 1.0 - 0.03), (0.6, 1.1, sz * 1.0 + 0.03)))
    parts.append(cylinder(0.04, (-0.68, 0.5, 0), (0.68, 0.5, 0), sections=12))  # axle
    return merge(parts)


def fountain() -> Part:
    """A round basin (annulus wall) with water, a column and an upper bowl; radius 2.1 m."""
    return merge([
        cylinder(2.1, (0, 0, 0), (0, 0.15, 0), sections=64),
        ring(1.8, 2.0, 0.15, 0.7, sections=64),
        cylinder(1.8, (0, 0.15, 0), (0, 0.45, 0), sections=64),
        cylinder(0.2, (0, 0.45, 0), (0, 1.5, 0), sections=24),
        cylinder(0.45, (0, 1.3, 0), (0, 1.36, 0), sections=32),
        ring(0.45, 0.6, 1.3, 1.45, sections=32),
        sphere(0.12, (0, 1.62, 0), subdivisions=2),
    ])


def bench() -> Part:
    return merge([box((-0.8, 0.42, -0.2), (0.8, 0.48, 0.2)),
                  box((-0.7, 0.0, -0.18), (-0.62, 0.42, 0.18)), box((0.62, 0.0, -0.18), (0.7, 0.42, 0.18))])


# ---------------------------------------------------------------------------------------------------
# Skinned characters

#: (joint, parent, offset from the parent in the parent's frame, rotation about (axis, degrees)).
#: Character frame: facing +z, its left is +x, feet on y = 0, about 1.8 m tall at scale 1.
SKELETON: list[tuple[str, str | None, tuple[float, float, float], tuple[str, float]]] = [
    ("hips", None, (0.0, 0.95, 0.0), ("y", 0.0)),
    ("spine", "hips", (0.0, 0.10, 0.0), ("y", 0.0)),
    ("chest", "spine", (0.0, 0.25, 0.0), ("y", 0.0)),
    ("neck", "chest", (0.0, 0.20, 0.0), ("y", 0.0)),
    ("head", "neck", (0.0, 0.08, 0.0), ("y", 0.0)),
    ("upper_arm_l", "chest", (0.21, 0.15, 0.0), ("z", 12.0)),  # arms hang slightly outwards (A-pose)
    ("forearm_l", "upper_arm_l", (0.0, -0.28, 0.0), ("x", -20.0)),  # elbows bent forwards
    ("hand_l", "forearm_l", (0.0, -0.25, 0.0), ("y", 0.0)),
    ("upper_arm_r", "chest", (-0.21, 0.15, 0.0), ("z", -12.0)),
    ("forearm_r", "upper_arm_r", (0.0, -0.28, 0.0), ("x", -20.0)),
    ("hand_r", "forearm_r", (0.0, -0.25, 0.0), ("y", 0.0)),
    ("thigh_l", "hips", (0.10, -0.03, 0.0), ("y", 0.0)),
    ("shin_l", "thigh_l", (0.0, -0.44, 0.0), ("y", 0.0)),
    ("foot_l", "shin_l", (0.0, -0.40, 0.0), ("y", 0.0)),
    ("thigh_r", "hips", (-0.10, -0.03, 0.0), ("y", 0.0)),
    ("shin_r", "thigh_r", (0.0, -0.44, 0.0), ("y", 0.0)),
    ("foot_r", "shin_r", (0.0, -0.40, 0.0), ("y", 0.0)),
]
#: Limb capsules: joint -> (child joint it reaches, radius).
LIMBS = {"spine": ("chest", 0.13), "neck": ("head", 0.05), "upper_arm_l": ("forearm_l", 0.05),
         "forearm_l": ("hand_l", 0.045), "upper_arm_r": ("forearm_r", 0.05), "forearm_r": ("hand_r", 0.045),
         "thigh_l": ("shin_l", 0.075), "shin_l": ("foot_l", 0.06), "thigh_r": ("shin_r", 0.075),
         "shin_r": ("foot_r", 0.06)}
#: Rigid boxes in a joint's own frame: joint -> (lo, hi).
BLOCKS = {"hips": ((-0.17, -0.08, -0.1), (0.17, 0.1, 0.1)), "chest": ((-0.2, -0.02, -0.11), (0.2, 0.24, 0.11)),
          "hand_l": ((-0.03, -0.16, -0.04), (0.03, 0.0, 0.04)), "hand_r": ((-0.03, -0.16, -0.04), (0.03, 0.0, 0.04)),
          "foot_l": ((-0.05, -0.08, -0.06), (0.05, 0.02, 0.2)), "foot_r": ((-0.05, -0.08, -0.06), (0.05, 0.02, 0.2))}
#: Near its parent end (first BLEND of its length) a limb's vertices blend in the parent joint.
BLEND = 0.3


def joint_matrix(offset: tuple[float, float, float], rotation: tuple[str, float], scale: float) -> np.ndarray:
    axis = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[rotation[0]]
    m = trimesh.transformations.rotation_matrix(np.radians(rotation[1]), axis)
    m[:3, 3] = np.asarray(offset) * scale
    return m


def character(writer: gltf.Writer, name: str, x: float, z: float, yaw: float, scale: float) -> None:
    """A skinned humanoid: joint nodes (root in the scene), a mesh in bind (= world, = rest) space,
    JOINTS_0 / WEIGHTS_0, and a skin whose inverse bind matrices invert each joint's world matrix."""
    js = writer.json
    index = {j: k for k, (j, *_rest) in enumerate(SKELETON)}
    first = len(js["nodes"])
    world = []
    for joint, parent, offset, rotation in SKELETON:
        local = joint_matrix(offset, rotation, scale)
        if parent is None:  # the root also carries the character's place and heading
            local = pose(x, 0.0, z, yaw) @ local
        node = {"name": f"{name}_{joint}", "translation": [float(v) for v in local[:3, 3]]}
        quat = trimesh.transformations.quaternion_from_matrix(local)  # (w, x, y, z)
        if not np.allclose(quat, [1, 0, 0, 0]):
            node["rotation"] = [float(quat[1]), float(quat[2]), float(quat[3]), float(quat[0])]
        js["nodes"].append(node)
        world.append(local if parent is None else world[index[parent]] @ local)
        if parent is not None:
            js["nodes"][first + index[parent]].setdefault("children", []).append(first + index[joint])
    js["scenes"][0]["nodes"].append(first)

    parts, joints, weights = [], [], []
    for joint, parent, _offset, _rotation in SKELETON:
        j = index[joint]
        pieces: list[tuple[Part, np.ndarray | None]] = []  # (part in joint frame, blend weights or None)
        if joint in LIMBS:
            child, radius = LIMBS[joint]
            tip = np.asarray(SKELETON[index[child]][2]) * scale
            p = capsule(radius * scale, np.zeros(3), tip)
            t = (p.vertices @ tip) / (tip @ tip)  # 0 at this joint, 1 at the child
            pieces.append((p, 0.5 * np.clip(1.0 - t / BLEND, 0.0, 1.0)))
        if joint in BLOCKS:
            lo, hi = BLOCKS[joint]
            pieces.append((box(np.asarray(lo) * scale, np.asarray(hi) * scale), None))
        if joint == "head":
            pieces.append((sphere(0.115 * scale, (0.0, 0.11 * scale, 0.0), subdivisions=3), None))
            pieces.append((box((-0.03 * scale, 0.08 * scale, 0.1 * scale), (0.03 * scale, 0.12 * scale, 0.14 * scale)),
                           None))  # nose, so the facing is visible
        for p, w_parent in pieces:
            parts.append(moved(p, world[j]))
            n = len(p.vertices)
            jt = np.zeros((n, 4), np.uint8)
            wt = np.zeros((n, 4), np.float32)
            jt[:, 0] = j
            if w_parent is None or parent is None:
                wt[:, 0] = 1.0
            else:
                jt[:, 1] = index[parent]
                wt[:, 1] = w_parent.astype(np.float32)
                wt[:, 0] = np.float32(1.0) - wt[:, 1]  # exact float32 complement: rows sum to 1
                jt[wt[:, 1] == 0, 1] = 0  # unused slots name joint 0, as glTF recommends
            joints.append(jt)
            weights.append(wt)
    body = merge(parts)
    attrs = {"JOINTS_0": writer.add_accessor(np.concatenate(joints)),
             "WEIGHTS_0": writer.add_accessor(np.concatenate(weights))}
    mesh_node = add_mesh(writer, name, body.vertices, body.faces, normals=body.normals,
                         extras=tags_extras(["character"]), attributes=attrs)
    # glTF inverse bind matrices are column-major: transpose each row-major inverse before flattening.
    ibm = np.stack([np.linalg.inv(w).T.ravel() for w in world]).astype(np.float32)
    skins = js.setdefault("skins", [])
    skins.append({"name": name, "joints": [first + k for k in range(len(SKELETON))], "skeleton": first,
                  "inverseBindMatrices": writer.add_accessor(ibm, target=None)})
    js["nodes"][mesh_node]["skin"] = len(skins) - 1


# ---------------------------------------------------------------------------------------------------
# The level


STALLS: list[Placement] = [(x, 0.0, -6.2, 0.0) for x in (-5.0, 0.0, 5.0)] + \
                          [(x, 0.0, 6.2, 180.0) for x in (5.0, 0.0, -5.0)]  # two rows facing the aisle
TABLE_SPOTS = [(x, z) for z in (-12.2, -9.6, -7.0) for x in (8.6, 11.2, 13.6)][:8]  # cafe, north-east
CRATES: list[Placement] = [
    (-5.6, 0.0, -7.8, 10.0), (-4.8, 0.0, -7.9, -5.0), (-5.2, 0.6, -7.85, 30.0),  # behind the stalls
    (0.4, 0.0, -7.9, 0.0), (4.6, 0.0, -7.8, 15.0), (5.4, 0.0, -7.9, -10.0),
    (-4.6, 0.0, 7.9, 5.0), (0.0, 0.0, 7.8, -20.0), (0.0, 0.6, 7.8, 10.0), (5.3, 0.0, 7.9, 0.0),
    (-11.0, 0.0, 13.2, 20.0), (-11.0, 0.6, 13.2, -15.0), (-10.3, 0.0, 13.9, 40.0),  # by the cart
    (-13.7, 0.1, 16.2, 0.0), (-14.5, 0.1, 16.2, 12.0),  # inside the shop, on its floor slab
    (13.8, 0.0, 12.5, 25.0),  # in the open south-east corner
]
BARRELS: list[Placement] = [
    (14.4, 0.0, 4.4, 0.0), (14.4, 0.0, 5.05, 40.0), (13.8, 0.0, 4.75, 75.0),  # along the east facade
    (-14.4, 0.0, -8.4, 0.0), (-14.4, 0.0, -5.2, 20.0), (-14.4, 0.0, 4.6, 0.0), (-14.4, 0.0, 5.3, 60.0),  # arcade
    (7.2, 0.0, 6.6, 0.0), (-7.2, 0.0, -6.4, 30.0),  # next to the stall rows
    (-12.4, 0.0, 12.6, 0.0),  # by the shop door
]
#: Arms point away from the aisle (local +x turned to -z for the north lamps, +z for the south ones).
LAMPS: list[Placement] = [(-10.0, 0.0, -5.0, 90.0), (10.0, 0.0, -5.0, 90.0), (-10.0, 0.0, 5.0, -90.0),
                          (10.0, 0.0, 5.0, -90.0), (0.0, 0.0, -11.0, 0.0), (-2.5, 0.0, 9.5, 180.0)]
CHARACTERS = [("character_0", 0.0, -4.75, 180.0, 1.0),  # at the middle north stall's counter
              ("character_1", 5.7, 10.6, -90.0, 0.93),  # by the fountain, facing west
              ("character_2", -13.6, -3.0, 90.0, 1.05)]  # under the arcade, facing the square


def build() -> bytes:
    rng = np.random.default_rng(SEED)
    writer = gltf.Writer()
    structural, field = ["structural"], ["field"]
    add_object(writer, "ground", ground(), structural)
    for spec in BUILDINGS:
        add_object(writer, spec.name, building(spec), structural)
    add_object(writer, "arcade", arcade(), structural)
    add_object(writer, "shop_room", shop_room(), structural)
    add_object(writer, "shop_counter", shop_counter(), field)
    add_object(writer, "shop_shelf", shop_shelf(), field)
    add_object(writer, "fountain", fountain(), structural, pose(3.0, 0.0, 11.0))
    for k, (x, y, z, yaw) in enumerate(STALLS):
        add_object(writer, f"stall_{k:02d}", stall(rng), field, pose(x, y, z, yaw))
    for k, (x, z) in enumerate(TABLE_SPOTS):
        top = table(rng.uniform(1.0, 1.3), rng.uniform(0.7, 0.9))
        add_object(writer, f"table_{k:02d}", top, field, pose(x, 0.0, z, rng.uniform(-15.0, 15.0)))
    add_instances(writer, "crate", crate(), CRATES, field)
    add_instances(writer, "barrel", barrel(), BARRELS, field)
    for k, (x, y, z, yaw) in enumerate(LAMPS):
        add_object(writer, f"lamp_post_{k:02d}", lamp_post(), None, pose(x, y, z, yaw))  # untagged: rigid
    add_object(writer, "cart", cart(), field, pose(-8.0, 0.0, 11.5, 35.0))
    add_object(writer, "bench_00", bench(), None, pose(3.0, 0.0, 13.8))
    add_object(writer, "bench_01", bench(), None, pose(8.5, 0.0, 11.0, 90.0))
    for name, x, z, yaw, scale in CHARACTERS:
        character(writer, name, x, z, yaw, scale)
    return writer.glb()


def main() -> None:
    OUT.write_bytes(build())
    level = load_level(OUT)
    lo, hi = CLEAR_AISLE
    for obj in level.objects:
        if np.all(obj.vertices.min(axis=0) < hi) and np.all(obj.vertices.max(axis=0) > lo):
            raise SystemExit(f"{obj.name} intrudes into the clear aisle {lo.tolist()}..{hi.tolist()}")
    tags = Counter(tag for obj in level.objects for tag in sorted(obj.tags))
    print(f"{OUT}: {len(level.objects)} objects, {sum(len(o.faces) for o in level.objects)} triangles, "
          f"{OUT.stat().st_size} bytes; tags {dict(sorted(tags.items()))}")


if __name__ == "__main__":
    main()
