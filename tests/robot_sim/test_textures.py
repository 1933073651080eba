"""Tests for the scene's texture pictures (pure Pillow): box signs and filling materials."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_sim.render import encode_image, rgb_for
from services.robot_sim.textures import MATERIALS, luminance, material_image, sign_image


def contrast(a: np.ndarray, b: np.ndarray) -> float:
    """WCAG 2 contrast ratio of two RGB colours in 0..255."""
    la, lb = sorted((luminance(a / 255), luminance(b / 255)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


@pytest.mark.parametrize("colour", ["blue", "orange", None, "yellow", "black"])
def test_sign_letters_contrast_with_the_sign(colour: str | None) -> None:
    img = np.asarray(sign_image("orange" if colour else "medium",
                                rgb_for(colour) if colour else None)).astype(int)
    h, w, _ = img.shape
    inner = img[h // 8: -h // 8, w // 12: -w // 12].reshape(-1, 3)
    colours, counts = np.unique(inner, axis=0, return_counts=True)
    ground, ink = colours[np.argsort(counts)[-1]], colours[np.argsort(counts)[-2]]
    share = counts.max() / counts.sum()
    assert 0.4 < share < 0.92, "the letters cover a good part of the sign"
    assert contrast(ground, ink) >= 4.5, (colour, ground, ink)


def test_sign_text_fits_and_differs() -> None:
    short, long = np.asarray(sign_image("light")), np.asarray(sign_image("a very long label"))
    assert short.shape == long.shape == (128, 320, 3)
    dark = [(s.max(axis=2) < 90)[12:-12, 12:-12] for s in (short, long)]
    assert (dark[0] != dark[1]).mean() > 0.1
    # the long label was shrunk to fit inside the frame: no letter pixels touch the border band
    assert not dark[1][:, :4].any() and not dark[1][:, -4:].any()
    # a sign too small for letters of more than 8 px gets 8-px ones (it raised UnboundLocalError)
    for size in ((40, 10), (24, 12)):
        assert np.asarray(sign_image("medium", size=size)).shape == (size[1], size[0], 3)


def test_materials_differ() -> None:
    imgs = {m: np.asarray(material_image(m)).astype(int) for m in MATERIALS}
    assert all(i.shape == (128, 128, 3) for i in imgs.values())
    mean = {m: i.mean() for m, i in imgs.items()}
    assert mean["feathers"] > mean["screws"] + 60 and mean["feathers"] > mean["stones"] + 60
    assert (imgs["screws"][..., 2] - imgs["screws"][..., 0]).mean() > \
        (imgs["stones"][..., 2] - imgs["stones"][..., 0]).mean() + 10
    assert (np.asarray(material_image("stones")) == imgs["stones"]).all(), "drawn the same"
    with pytest.raises(ValueError, match="not one of feathers, stones, screws"):
        material_image("sand")


def test_jpeg_and_png_of_one_picture() -> None:
    img = np.asarray(material_image("stones"))
    jpeg, png = encode_image(img), encode_image(img, "png")
    assert jpeg[:3] == b"\xff\xd8\xff" and png[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="quality"):
        encode_image(img, "jpeg", 0)
