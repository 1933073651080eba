"""Camera pictures of a session's sorting env: the still of a state and a few frames of a motion
(``render.encode_image`` encodes them for the wire).

The pybullet env gives its camera (``SortingScene.camera_rgb``), the logic env its flat
schematic. Motion frames exist only with physics: the scene runs an action's motion at once,
and :meth:`MotionFrames.step` takes pictures at evenly spaced points of it (spaced by the number
of simulation steps the same action took last time), so a page can replay the motion.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from services.robot_sim.sorting import SortingEnv

StepResult = tuple[int, float, bool, bool, dict[str, Any]]
FIRST_GUESS_STEPS = 150
"""Simulation steps an action is expected to take before it was seen once (1/240 s each)."""


def picture(env: SortingEnv, width: int, height: int) -> np.ndarray:
    """The scene now, ``(H, W, 3)`` uint8: pybullet's camera, or the logic env's schematic."""
    scene = getattr(env, "scene", None)
    if scene is not None:
        return np.asarray(scene.camera_rgb())
    return env.schematic(width, height)


class MotionFrames:
    """Takes up to ``n`` pictures during one action of a pybullet env (none in logic mode)."""

    def __init__(self) -> None:
        self._steps: dict[int, int] = {}
        """Simulation steps each action took the last time it ran."""

    def step(self, env: SortingEnv, action: int, n: int,
             take: Callable[[], np.ndarray]) -> tuple[StepResult, list[np.ndarray]]:
        """``env.step(action)`` and the pictures ``take()`` gave at k / (n + 1) of the motion,
        k = 1..n (fewer when the motion is shorter than last time)."""
        scene = getattr(env, "scene", None)
        if n <= 0 or scene is None:
            return env.step(action), []
        expected = self._steps.get(action, FIRST_GUESS_STEPS)
        marks = [expected * k / (n + 1) for k in range(1, n + 1)]
        shots: list[np.ndarray] = []
        start = scene.steps
        inner = scene._step

        def counted(k: int) -> None:
            inner(k)
            while marks and scene.steps - start >= marks[0]:
                marks.pop(0)
                shots.append(take())

        scene._step = counted
        try:
            result = env.step(action)
        finally:
            del scene._step  # the class's own method again
        self._steps[action] = max(scene.steps - start, 1)
        return result, shots
