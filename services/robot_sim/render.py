"""Pictures of the sorting task without physics: named colours, the flat schematic, PNG / JPEG.

Pure (numpy, and Pillow for JPEG): the logic env draws its schematic here, and the pybullet scene
encodes its camera images here, so neither the env nor the scene imports the other for pictures.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Sequence
from typing import Literal

import numpy as np

Encoding = Literal["png", "jpeg"]
"""How a camera frame is encoded on the wire (``CameraFrame.encoding``)."""
ENCODINGS: tuple[Encoding, ...] = ("png", "jpeg")
JPEG_QUALITY = 85
"""Default JPEG quality: sharp edges on the box signs at about a third of the PNG's size."""

PALETTE = {
    "blue": (0.1, 0.35, 0.85), "orange": (0.95, 0.55, 0.1), "red": (0.85, 0.15, 0.15),
    "green": (0.15, 0.65, 0.25), "yellow": (0.95, 0.85, 0.15), "purple": (0.55, 0.25, 0.7),
    "grey": (0.55, 0.55, 0.55), "gray": (0.55, 0.55, 0.55), "white": (0.95, 0.95, 0.95),
    "black": (0.08, 0.08, 0.08), "brown": (0.5, 0.3, 0.12), "pink": (0.95, 0.55, 0.7),
    "cyan": (0.1, 0.75, 0.85), "clear": (0.86, 0.92, 0.95),
    # fillings (Ex.2) and box labels
    "feathers": (0.98, 0.97, 0.9), "stones": (0.4, 0.38, 0.36), "screws": (0.72, 0.74, 0.78),
    "mixed": (0.7, 0.65, 0.55), "light": (0.7, 0.9, 1.0), "medium": (0.4, 0.6, 0.9),
    "heavy": (0.1, 0.2, 0.55),
}


def rgb_for(name: str, default: str | None = None) -> tuple[float, float, float]:
    """RGB in 0..1 for a colour / filling / label name, ``#rrggbb``, or a stable hash colour.

    ``"none"`` / ``""`` give ``default``'s colour (an object without a visible filling).
    """
    key = name.strip().lower()
    if key in ("", "none") and default is not None:
        return rgb_for(default)
    if key in PALETTE:
        return PALETTE[key]
    if len(key) == 7 and key[0] == "#":
        try:
            return tuple(int(key[i:i + 2], 16) / 255 for i in (1, 3, 5))  # type: ignore[return-value]
        except ValueError:
            pass
    h = zlib.crc32(key.encode())
    return ((h & 255) / 255, (h >> 8 & 255) / 255, (h >> 16 & 255) / 255)


def _image(rgb: np.ndarray) -> np.ndarray:
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image of shape {img.shape} is not (H, W, 3|4)")
    return img


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes for an ``(H, W, 3)`` or ``(H, W, 4)`` uint8 image (stdlib zlib, no Pillow)."""
    img = _image(rgb)
    h, w, c = img.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * c)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    header = struct.pack(">IIBBBBB", w, h, 8, 6 if c == 4 else 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes (Pillow, baseline, 4:2:0) for an ``(H, W, 3|4)`` uint8 image; alpha dropped."""
    from PIL import Image

    if not 1 <= quality <= 95:
        raise ValueError(f"JPEG quality {quality!r} is not in 1..95")
    img = _image(rgb)[:, :, :3]
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(out, format="JPEG", quality=quality)
    return out.getvalue()


def encode_image(rgb: np.ndarray, encoding: Encoding = "jpeg",
                 quality: int = JPEG_QUALITY) -> bytes:
    """``rgb`` as ``encoding`` ("png" lossless, "jpeg" about a third the size at 640x480)."""
    if encoding == "png":
        return encode_png(rgb)
    if encoding == "jpeg":
        return encode_jpeg(rgb, quality)
    raise ValueError(f"encoding {encoding!r} is not one of {', '.join(ENCODINGS)}")


def draw_schematic(box_labels: Sequence[str], gripper_at: int, object_at: int, colour: str,
                   filling: str, width: int = 320, height: int = 240,
                   box_colours: Sequence[str | None] | None = None,
                   contents: Sequence[tuple[str, float]] = ()) -> np.ndarray:
    """A flat top view (boxes, object, gripper cross) for pages in logic mode, ``(H, W, 3)``.

    Places are the sorting env's positions: 0 home, 1 the object's place, 1 + j box j. A box
    is drawn in its colour if it has one, else in its label's (``rgb_for``). An object with
    ``contents`` (material, level) shows them as coloured layers from the bottom of its square,
    else a square of its filling's colour in the middle. Drawn for 320x240 and scaled to the
    size asked for.
    """
    img = np.full((height, width, 3), 235, dtype=np.uint8)
    k = min(width / 320, height / 240)
    n_boxes = len(box_labels)
    colours = list(box_colours) if box_colours else [None] * n_boxes
    slot = width // (n_boxes + 1)

    def rect(cx: int, cy: int, half: float, rgb: tuple[float, float, float]) -> None:
        r = max(round(half * k), 1)
        img[max(cy - r, 0):cy + r, max(cx - r, 0):cx + r] = np.round(np.array(rgb) * 255)
    top = round(40 * k)
    centres = {0: (width // 2, height - round(30 * k)), 1: (width // 2, height // 2)}
    for j in range(1, n_boxes + 1):
        centres[1 + j] = (slot * j, top)
        rect(slot * j, top, 28, (0.45, 0.3, 0.15))
        rect(slot * j, top, 22, rgb_for(colours[j - 1] or box_labels[j - 1]))
    ox, oy = centres[object_at]
    rect(ox, oy, 14, rgb_for(colour))
    if contents:
        r = max(round(12 * k), 1)
        bottom = oy + r
        for material, level in contents:
            top = bottom - max(round(2 * r * level), 1)
            img[max(top, 0):bottom, max(ox - r, 0):ox + r] = np.round(
                np.array(rgb_for(material)) * 255)
            bottom = top
    else:
        rect(ox, oy, 6, rgb_for(filling, colour))
    gx, gy = centres[gripper_at]
    arm, t = round(20 * k), max(round(k), 1)
    img[max(gy - arm, 0):gy + arm, gx - t:gx + t + 1] = 20
    img[gy - t:gy + t + 1, max(gx - arm, 0):gx + arm] = 20
    return img
