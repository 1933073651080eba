"""One call site for both sorting envs: the logic :class:`SortingEnv` or the pybullet one.

Its own module so that the pure env (``sorting.py``) never imports the physics scene, which
imports the env: ``sorting`` <- ``scene`` <- ``factory``, no cycle. pybullet is imported only
when ``sim="pybullet"`` is asked for.
"""

from __future__ import annotations

from typing import Any

from services.robot_sim.sorting import SortingEnv

SIMS = ("logic", "pybullet")


def make_sorting_env(sim: str = "logic", **kwargs: Any) -> SortingEnv:
    """The sorting env on ``sim="logic"`` (:class:`SortingEnv`) or ``sim="pybullet"``.

    Keyword arguments are the constructor's; the physics-only ``threshold_kg`` is ignored by
    the logic env, so one call site serves both.
    """
    if sim == "logic":
        kwargs.pop("threshold_kg", None)
        return SortingEnv(**kwargs)
    if sim == "pybullet":
        from services.robot_sim.scene import PhysicsSortingEnv

        return PhysicsSortingEnv(**kwargs)
    raise ValueError(f"sim {sim!r} is not one of {', '.join(SIMS)}")


def protocol_sorting_env(protocol: Any, sim: str = "logic", **kwargs: Any) -> SortingEnv:
    """The sorting env of a (sorting-task) protocol: its boxes in id order with their labels
    and sign colours, its correct box per weight, its step limit and weight threshold.

    Further keyword arguments go to the constructor (e.g. ``image_size``).
    """
    boxes = sorted(protocol.boxes, key=lambda b: b.id)
    return make_sorting_env(
        sim, n_boxes=protocol.n_boxes, correct_box=dict(protocol.correct_box),
        box_labels=[b.label for b in boxes], box_colours=[b.colour for b in boxes],
        max_steps=protocol.max_steps_per_episode, threshold_kg=protocol.weight_threshold_kg,
        **kwargs)
