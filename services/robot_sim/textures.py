"""Texture pictures for the pybullet scene: the boxes' signs and the fillings' materials.

Pure (Pillow and numpy, no pybullet), drawn procedurally from a fixed seed, so the same protocol
gives the same pictures on every machine. The scene maps them onto meshes (``props.py``).

- A sign carries a box's protocol label in large letters: on the box's colour when the protocol
  gives one (Ex.1's blue and orange), else black on white (Ex.2's light / medium / heavy).
- A material is what a clear container is filled with (Ex.2): ``feathers`` (white plumes on
  cream), ``stones`` (grey-brown pebbles), ``screws`` (steel screws on dark). The three differ in
  brightness as well as in pattern, so they stay apart at tablet size and on a grey-scale print.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
from PIL import Image, ImageDraw, ImageFont

Material = Literal["feathers", "stones", "screws"]
MATERIALS: tuple[Material, ...] = ("feathers", "stones", "screws")
SIGN_PX = (320, 128)
"""Sign texture size (width, height); the scene's sign plate has the same 5:2 aspect."""
MATERIAL_PX = 128
"""Material texture pixels per side."""
_SEED = 20_240_517

RGB = tuple[float, float, float]


def _u8(rgb: Sequence[float]) -> tuple[int, int, int]:
    return (round(rgb[0] * 255), round(rgb[1] * 255), round(rgb[2] * 255))


def luminance(rgb: Sequence[float]) -> float:
    """Relative luminance (WCAG 2), 0 black .. 1 white, of an RGB in 0..1."""
    def lin(c: float) -> float:
        return c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4
    return 0.2126 * lin(rgb[0]) + 0.7152 * lin(rgb[1]) + 0.0722 * lin(rgb[2])


def sign_image(label: str, colour: RGB | None = None,
               size: tuple[int, int] = SIGN_PX) -> Image.Image:
    """A box's sign: ``label`` centred, as large as fits, with a dark frame.

    On ``colour`` (white or black letters, whichever contrasts more), or black on white.
    """
    w, h = size
    bg = _u8(colour) if colour is not None else (250, 250, 250)
    ink = (255, 255, 255) if colour is not None and luminance(colour) < 0.35 else (15, 15, 15)
    img = Image.new("RGB", size, bg)
    d = ImageDraw.Draw(img)
    border = max(h // 16, 2)
    d.rectangle([0, 0, w - 1, h - 1], outline=(40, 30, 20), width=border)
    text = label.strip() or "?"
    px = int(h * 0.72)
    while True:  # the largest size that fits, 8 px at least (a tiny sign raised here once)
        font = ImageFont.load_default(size=max(px, 8))
        stroke = max(px // 28, 1)
        x0, y0, x1, y1 = d.textbbox((0, 0), text, font=font, stroke_width=stroke)
        if px <= 8 or (x1 - x0 <= w - 4 * border and y1 - y0 <= h - 3 * border):
            break
        px -= 4
    d.text((w / 2, h / 2), text, fill=ink, font=font, anchor="mm", stroke_width=stroke,
           stroke_fill=ink)
    return img


def _feathers(d: ImageDraw.ImageDraw, w: int, h: int, rng: np.random.Generator) -> None:
    for _ in range(int(w * h / 1400) + 2):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        length, width = rng.uniform(0.5, 0.7) * MATERIAL_PX, rng.uniform(0.16, 0.22) * MATERIAL_PX
        angle = rng.uniform(0.2, math.pi - 0.2)
        ux, uy = math.cos(angle), math.sin(angle)
        # the vane: a leaf outline around the quill, wider near the base
        outline = []
        for k in range(17):
            t = k / 16
            outline.append((t, width / 2 * math.sin(math.pi * t) ** 0.6 * (1.15 - 0.3 * t)))
        pts = [(cx + ux * (t - 0.5) * length - uy * half, cy + uy * (t - 0.5) * length + ux * half)
               for t, half in outline]
        pts += [(cx + ux * (t - 0.5) * length + uy * half, cy + uy * (t - 0.5) * length - ux * half)
                for t, half in reversed(outline)]
        white = int(rng.integers(246, 256))
        d.polygon(pts, fill=(white, white, white - 4), outline=(150, 145, 135), width=2)
        for k in range(3, 14, 3):  # a few barbs
            t = k / 16 - 0.5
            bx, by = cx + ux * t * length, cy + uy * t * length
            for side in (-1, 1):
                d.line([bx, by, bx + (ux * 0.25 - side * uy) * width * 0.4,
                        by + (uy * 0.25 + side * ux) * width * 0.4], fill=(200, 195, 185), width=1)
        d.line([cx - ux * length * 0.62, cy - uy * length * 0.62, cx + ux * length / 2,
                cy + uy * length / 2], fill=(120, 110, 95), width=3)


def _stones(d: ImageDraw.ImageDraw, w: int, h: int, rng: np.random.Generator) -> None:
    for _ in range(int(w * h / 420) + 3):
        cx, cy = rng.uniform(-6, w + 6), rng.uniform(-6, h + 6)
        rx, ry = rng.uniform(11, 19), rng.uniform(8, 14)
        g = int(rng.integers(75, 150))
        tone = (g, g - int(rng.integers(0, 12)), g - int(rng.integers(5, 25)))
        d.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=tone, outline=(35, 32, 28), width=2)
        d.ellipse([cx - rx * 0.55, cy - ry * 0.7, cx, cy - ry * 0.15],
                  fill=tuple(min(c + 40, 255) for c in tone))


def _screws(d: ImageDraw.ImageDraw, w: int, h: int, rng: np.random.Generator) -> None:
    for _ in range(int(w * h / 700) + 3):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        length, angle = rng.uniform(40, 56), rng.uniform(0, math.pi)
        ux, uy = math.cos(angle), math.sin(angle)
        x0, y0 = cx - ux * length / 2, cy - uy * length / 2
        x1, y1 = cx + ux * length / 2, cy + uy * length / 2
        d.line([x0, y0, x1, y1], fill=(165, 172, 184), width=9)
        for k in range(1, 8):  # the thread
            tx, ty = x0 + (x1 - x0) * k / 8, y0 + (y1 - y0) * k / 8
            d.line([tx - uy * 5, ty + ux * 5, tx + uy * 5, ty - ux * 5], fill=(60, 64, 74),
                   width=2)
        d.ellipse([x0 - 8, y0 - 8, x0 + 8, y0 + 8], fill=(225, 230, 238), outline=(60, 64, 74),
                  width=2)
        d.line([x0 - uy * 5, y0 + ux * 5, x0 + uy * 5, y0 - ux * 5], fill=(60, 64, 74), width=2)


_BACKGROUND = {"feathers": (222, 214, 192), "stones": (92, 84, 74), "screws": (42, 50, 68)}
_DRAW = {"feathers": _feathers, "stones": _stones, "screws": _screws}


def material_image(material: str, px: int = MATERIAL_PX) -> Image.Image:
    """A square ``px`` texture of ``material``; a layer's sides show its lower part."""
    if material not in _DRAW:
        raise ValueError(f"material {material!r} is not one of {', '.join(MATERIALS)}")
    img = Image.new("RGB", (px, px), _BACKGROUND[material])
    seed = _SEED + MATERIALS.index(material)  # type: ignore[arg-type]
    _DRAW[material](ImageDraw.Draw(img), px, px, np.random.default_rng(seed))
    return img
