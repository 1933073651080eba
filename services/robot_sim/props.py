"""What the participant looks at in the pybullet scene: box signs and the objects' visuals.

pybullet's software renderer (TinyRenderer, the one that works headless) draws textures but no
transparency: an alpha below 1 renders opaque. A clear container is therefore drawn as glass
edges around its visible contents: one textured block per layer of material (``textures.py``),
stacked from the bottom to the protocol's levels, with nothing drawn where it is empty. Meshes
are built here with their own texture coordinates, so a sign reads the right way round (the
built-in box shape maps a texture stretched and mirrored).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet
from PIL import Image

from services.robot_sim.render import rgb_for
from services.robot_sim.sorting import SortObject
from services.robot_sim.textures import MATERIALS, material_image, sign_image

GLASS = (0.72, 0.84, 0.9)
"""Colour of a clear container's edges."""
GLASS_HALF = 0.0025
"""Half thickness of the glass edges (m)."""
OPAQUE = ("", "none", "opaque")
"""Fillings that cannot be seen: the object is a solid block in its colour (Ex.1)."""

Vec = Sequence[float]


class Textures:
    """Texture ids of one physics client, each picture loaded once (pybullet keeps the pixels)."""

    def __init__(self, p: Any) -> None:
        self.p = p
        self._ids: dict[tuple[object, ...], int] = {}

    def get(self, key: tuple[object, ...], draw: Callable[[], Image.Image]) -> int:
        if key not in self._ids:
            fd, path = tempfile.mkstemp(prefix="lunaa-texture-", suffix=".png")
            os.close(fd)
            try:
                draw().save(path)
                self._ids[key] = int(self.p.loadTexture(path))
            finally:
                os.unlink(path)
        return self._ids[key]


Face = tuple[np.ndarray, np.ndarray, np.ndarray, float]
"""A rectangle: centre, half vectors right and up (right x up points out), texture height."""


def _face(centre: np.ndarray, right: np.ndarray, up: np.ndarray,
          v: float) -> tuple[list[Vec], list[Vec]]:
    """Four corners (counter-clockwise seen from outside) and their texture coordinates."""
    corners = [centre - right - up, centre + right - up, centre + right + up, centre - right + up]
    return [list(map(float, c)) for c in corners], [[0, 0], [1, 0], [1, v], [0, v]]


def _mesh(p: Any, faces: Sequence[Face], rgba: Vec = (1, 1, 1, 1)) -> int:
    vertices: list[Vec] = []
    uvs: list[Vec] = []
    normals: list[Vec] = []
    indices: list[int] = []
    for centre, right, up, tex_v in faces:
        n = np.cross(right, up)
        n = n / np.linalg.norm(n)
        v, uv = _face(centre, right, up, tex_v)
        base = len(vertices)
        vertices += v
        uvs += uv
        normals += [list(map(float, n))] * 4
        indices += [base, base + 1, base + 2, base, base + 2, base + 3]
    return int(p.createVisualShape(pybullet.GEOM_MESH, vertices=vertices, indices=indices,
                                   uvs=uvs, normals=normals, rgbaColor=list(rgba)))


def quad(p: Any, half_width: float, half_height: float) -> int:
    """A flat visual in the local y-z plane facing +x; the texture reads upright from +x."""
    return _mesh(p, [(np.zeros(3), np.array([0.0, half_width, 0.0]),
                      np.array([0.0, 0.0, half_height]), 1.0)])


def block(p: Any, half: Vec, side_v: float = 1.0) -> int:
    """A box visual showing a square texture upright on its four sides and whole on top.

    The sides show the texture's lower ``side_v`` share, so a low block (a thin layer) keeps
    the grain of a full one instead of a squashed copy.
    """
    hx, hy, hz = half
    X, Y, Z = np.array([hx, 0.0, 0.0]), np.array([0.0, hy, 0.0]), np.array([0.0, 0.0, hz])
    faces = [(X, Y, Z, side_v), (-X, -Y, Z, side_v), (Y, -X, Z, side_v), (-Y, X, Z, side_v),
             (Z, Y, -X, 1.0)]
    return _mesh(p, faces)


def add_sign(p: Any, textures: Textures, label: str, colour: str | None, position: Vec,
             half_width: float, tilt: float) -> int:
    """A static sign with ``label`` (on ``colour`` if given) facing +x, leaning back by ``tilt``."""
    rgb = rgb_for(colour) if colour else None
    tex = textures.get(("sign", label, rgb), lambda: sign_image(label, rgb))
    vis = quad(p, half_width, half_width * 0.4)
    body = int(p.createMultiBody(0, -1, vis, list(position),
                                 p.getQuaternionFromEuler([0.0, -tilt, 0.0])))
    p.changeVisualShape(body, -1, textureUniqueId=tex)
    return body


@dataclass(frozen=True)
class Look:
    """An object's visuals: the base's visual shape and colour, and textured extra parts."""

    base_visual: int
    base_rgba: tuple[float, float, float, float]
    parts: tuple[tuple[int, tuple[float, float, float], int], ...] = ()
    """(visual shape, position in the object's frame, texture id or -1) per extra part."""


def contents_of(obj: SortObject) -> tuple[tuple[str, float], ...]:
    """The object's visible layers, bottom first, as (material, level)."""
    return tuple((m, float(level)) for m, level in obj.contents)


def object_look(p: Any, textures: Textures, obj: SortObject, half: Vec) -> Look:
    """A clear container showing ``obj.contents``, or a solid block in ``obj.colour``.

    ``half`` are the object's half extents. Without contents, a filling that is not opaque
    shows as a band in the filling's colour (an object a test or a lab builds by name only).
    """
    hx, hy, hz = (float(h) for h in half)
    layers = contents_of(obj)
    if not layers:
        rgb = rgb_for(obj.colour)
        vis = int(p.createVisualShape(pybullet.GEOM_BOX, halfExtents=[hx, hy, hz],
                                      rgbaColor=[*rgb, 1.0]))
        if obj.filling.strip().lower() in OPAQUE:
            return Look(vis, (*rgb, 1.0))
        band = int(p.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=[hx * 1.04, hy * 1.04, hz * 0.3],
            rgbaColor=[*rgb_for(obj.filling, obj.colour), 1.0]))
        return Look(vis, (*rgb, 1.0), ((band, (0.0, 0.0, 0.0), -1),))
    edges = _glass_edges(p, (hx, hy, hz))
    ix, iy, iz = hx - 2 * GLASS_HALF, hy - 2 * GLASS_HALF, hz - 2 * GLASS_HALF
    parts = []
    z = -iz
    for material, level in layers:
        if material not in MATERIALS:
            raise ValueError(f"object {obj.name!r}: material {material!r} is not one of "
                             f"{', '.join(MATERIALS)}")
        h = iz * level  # half height of the layer
        tex = textures.get(("material", material), lambda m=material: material_image(m))
        parts.append((block(p, (ix, iy, h), level), (0.0, 0.0, z + h), tex))
        z += 2 * h
    return Look(edges, (*GLASS, 1.0), tuple(parts))


def _glass_edges(p: Any, half: Vec) -> int:
    """The 12 edges and the floor of a box of half extents ``half``, as one visual shape."""
    t = GLASS_HALF
    halves: list[Vec] = []
    places: list[Vec] = []
    for axis in range(3):
        for a in (-1, 1):
            for b in (-1, 1):
                extent, pos = [t, t, t], [0.0, 0.0, 0.0]
                extent[axis] = half[axis]
                i, j = (k for k in range(3) if k != axis)
                pos[i], pos[j] = a * (half[i] - t), b * (half[j] - t)
                halves.append(extent)
                places.append(pos)
    halves.append([half[0], half[1], t])
    places.append([0.0, 0.0, -half[2] + t])
    n = len(halves)
    return int(p.createVisualShapeArray(shapeTypes=[pybullet.GEOM_BOX] * n, halfExtents=halves,
                                        visualFramePositions=places))
