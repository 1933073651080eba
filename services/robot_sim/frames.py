"""Camera pictures of a session's sorting env, encoded for the wire: the still of a state and a
few pictures of an action's motion.

The scene module draws them (h-scene's ``render_frame`` / ``render_motion`` on the envs); until
an env has those, this module takes the pictures itself: pybullet's camera or the logic env's
schematic for a still, and for a motion pictures at evenly spaced points of the action's
simulation steps (spaced by the steps the same action took last time). The logic env has no
motion pictures.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.robot_sim.render import Encoding, encode_image
from services.robot_sim.sorting import SortingEnv

StepResult = tuple[int, float, bool, bool, dict[str, Any]]
FIRST_GUESS_STEPS = 150
"""Simulation steps an action is expected to take before it was seen once (1/240 s each)."""


def _encode(rgb: np.ndarray, encoding: Encoding, quality: int | None) -> bytes:
    return encode_image(rgb, encoding) if quality is None else encode_image(rgb, encoding,
                                                                            quality)


def _picture(env: SortingEnv) -> np.ndarray:
    scene = getattr(env, "scene", None)
    if scene is not None:
        return np.asarray(scene.camera_rgb())
    size = getattr(env, "image_size", None)
    return env.schematic(*size) if size else env.schematic()


def render_frame(env: SortingEnv, encoding: Encoding = "jpeg",
                 quality: int | None = None) -> bytes:
    """The scene now, encoded: pybullet's camera, or the logic env's schematic."""
    own = getattr(env, "render_frame", None)
    if own is not None:
        return bytes(own(encoding) if quality is None else own(encoding, quality))
    return _encode(_picture(env), encoding, quality)


def render_motion(env: SortingEnv, action: int, n: int, encoding: Encoding = "jpeg",
                  quality: int | None = None) -> tuple[StepResult, list[bytes]]:
    """``env.step(action)`` and up to ``n`` encoded pictures of the motion, in order (none in
    logic mode, none for an impossible action)."""
    own = getattr(env, "render_motion", None)
    if own is not None:
        r = own(action, n, encoding) if quality is None else own(action, n, encoding, quality)
        return (r[0], r[1], r[2], r[3], r[4]), list(r[5])
    scene = getattr(env, "scene", None)
    if n <= 0 or scene is None:
        return env.step(action), []
    steps_of: dict[int, int] = env.__dict__.setdefault("_motion_steps", {})  # action -> steps
    expected = steps_of.get(action, FIRST_GUESS_STEPS)
    marks = [expected * k / (n + 1) for k in range(1, n + 1)]
    shots: list[bytes] = []
    start = scene.steps
    inner = scene._step

    def counted(k: int) -> None:
        inner(k)
        while marks and scene.steps - start >= marks[0]:
            marks.pop(0)
            shots.append(_encode(_picture(env), encoding, quality))

    scene._step = counted
    try:
        result = env.step(action)
    finally:
        del scene._step  # the class's own method again
    if scene.steps > start:
        steps_of[action] = scene.steps - start
    return result, shots
