"""Tests for the pybullet sorting scene and PhysicsSortingEnv (headless DIRECT mode)."""

from __future__ import annotations

import io

import gymnasium as gym
import matplotlib.image
import numpy as np
import pybullet
import pytest
from gymnasium.utils.env_checker import check_env

from services.robot_sim.factory import make_sorting_env
from services.robot_sim.scene import PhysicsSortingEnv, SortingScene
from services.robot_sim.sorting import DROP, GO_TO_OBJECT, GRASP, SortObject, Weight


def read_png(data: bytes) -> np.ndarray:
    """Decode with matplotlib (Pillow), independent of the encoder under test."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return np.round(matplotlib.image.imread(io.BytesIO(data), format="png") * 255).astype(int)


@pytest.fixture
def env2():
    env = PhysicsSortingEnv(2, correct_box={"HIGH": 1, "LOW": 2}, box_labels=["blue", "orange"])
    yield env
    env.close()


def sort(env: PhysicsSortingEnv, obj: SortObject) -> list[tuple]:
    """One episode on the optimal policy; every step's result."""
    s, _ = env.reset(options={"object": obj})
    out = []
    for _ in range(env.max_steps):
        out.append(env.step(env.optimal_action(s)))
        s, _, term, trunc, _ = out[-1]
        if term or trunc:
            break
    return out


@pytest.mark.parametrize(("weight", "mass", "box"),
                         [(Weight.HIGH, 1.5, 1), (Weight.LOW, 0.15, 2)])
def test_episode_senses_weight_and_sorts(env2: PhysicsSortingEnv, weight: Weight, mass: float,
                                         box: int) -> None:
    obj = SortObject(weight, colour="orange", filling="stones", mass_kg=mass)
    steps = sort(env2, obj)
    names = [t[4]["action_name"] for t in steps]
    assert names == ["GO-TO-OBJECT", "GRASP", f"GO-TO-BOX-{box}", "DROP"]
    grasp = steps[1][4]
    assert grasp["sensed_weight"] == weight.name and not grasp["weight_mismatch"]
    assert grasp["sensed_mass_kg"] == pytest.approx(mass, rel=0.03)
    assert env2.state_names[steps[1][0]] == f"{weight.name}/AT-OBJECT"
    s, r, term, _, info = steps[-1]
    assert (r, term, info["landed_box"], info["box"]) == (10.0, True, box, box)
    assert all(t[4]["motion_ok"] for t in steps)
    x, y, z = env2.scene.object_position()
    bx, by = env2.scene.box_centres[box]
    assert abs(x - bx) < 0.09 and abs(y - by) < 0.09 and z < 0.7


def test_near_threshold_three_boxes() -> None:
    """Ex.2-like: objects just either side of the threshold are told apart by the sensing."""
    with make_sorting_env("pybullet", n_boxes=3, correct_box={"LOW": 1, "HIGH": 3},
                          box_labels=["light", "medium", "heavy"], threshold_kg=0.6) as env:
        assert env.observation_space.n == 15
        for mass, weight in ((0.68, Weight.HIGH), (0.52, Weight.LOW)):
            steps = sort(env, SortObject(weight, filling="screws", mass_kg=mass))
            assert steps[1][4]["sensed_weight"] == weight.name
            assert steps[-1][1] == 10.0
            assert steps[-1][4]["landed_box"] == (3 if weight is Weight.HIGH else 1)


def test_wrong_box_lands_there(env2: PhysicsSortingEnv) -> None:
    env2.reset(options={"object": SortObject(Weight.HIGH)})
    for a in (GO_TO_OBJECT, GRASP, env2.go_to_box(2)):
        env2.step(a)
    _, r, term, _, info = env2.step(DROP)
    assert (r, term, info["landed_box"], info["correct"]) == (-10.0, True, 2, False)


def test_impossible_action_does_not_move(env2: PhysicsSortingEnv) -> None:
    env2.reset(options={"object": SortObject(Weight.LOW)})
    ee, steps = env2.scene.ee_position(), env2.scene.steps
    s, r, _, _, info = env2.step(GRASP)  # not at the object yet
    assert info["invalid_action"] and env2.state_names[s] == "EMPTY/AT-HOME"
    assert env2.scene.ee_position() == ee and env2.scene.steps == steps
    s, *_ = env2.step(env2.go_to_box(1))
    assert env2.state_names[s] == "EMPTY/AT-BOX-1"
    x, y, _ = env2.scene.ee_position()
    assert np.hypot(x - env2.scene.box_centres[1][0], y - env2.scene.box_centres[1][1]) < 0.01


def test_mass_must_match_weight(env2: PhysicsSortingEnv) -> None:
    with pytest.raises(ValueError, match="is not HIGH"):
        env2.reset(options={"object": SortObject(Weight.HIGH, mass_kg=0.3, name="odd")})


def test_camera_png(env2: PhysicsSortingEnv) -> None:
    env2.reset(options={"object": SortObject(Weight.LOW, colour="red")})
    home = read_png(env2.render_png())
    assert home.shape == (240, 320, 3) and home.std() > 10
    env2.step(GO_TO_OBJECT)
    env2.step(GRASP)
    lifted = read_png(env2.render_png())
    assert (np.abs(lifted - home).sum(axis=2) > 30).sum() > 100, "the arm moved"
    env2.reset(options={"object": SortObject(Weight.LOW, colour="green")})
    green = read_png(env2.render_png())
    diff = np.abs(green - home).sum(axis=2) > 30
    assert diff.sum() > 10, "the object's colour is visible"
    assert home[diff][:, 0].mean() > green[diff][:, 0].mean()
    assert green[diff][:, 1].mean() > home[diff][:, 1].mean()


def test_render_mode_and_check_env() -> None:
    env = gym.make("lunaa/PhysicsSorting-v0", render_mode="rgb_array").unwrapped
    check_env(env, skip_render_check=False)
    env.reset(options={"object": SortObject(Weight.HIGH)})
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (240, 320, 3)
    env.close()


def test_disconnects_cleanly() -> None:
    with SortingScene(2, image_size=(64, 48)) as scene:
        client = scene.p._client
        assert scene.connected and pybullet.isConnected(physicsClientId=client)
        scene.reset(SortObject(Weight.LOW))
        assert read_png(scene.render_png()).shape == (48, 64, 3)
    assert not scene.connected and not pybullet.isConnected(physicsClientId=client)
    scene.close()  # twice is fine
    with pytest.raises(ValueError, match="2..5 boxes"):
        SortingScene(6)
