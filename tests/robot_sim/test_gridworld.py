"""The Sec. IV-A gridworld: Gymnasium API, rewards, truncation, layouts, optimal actions."""

from __future__ import annotations

import warnings
from collections import deque
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from services.robot_sim.gridworld import (
    MAX_STEPS,
    Action,
    GridWorldEnv,
    Layout,
    LayoutError,
    optimal_actions,
)

UP, DOWN, LEFT, RIGHT = Action.UP, Action.DOWN, Action.LEFT, Action.RIGHT
# Default layout (4 x 5):      ....G     cells  0  1  2  3  4
#                              .F...            5  6  7  8  9
#                              .P.F.           10 11 12 13 14
#                              .....           15 16 17 18 19
GOAL, FIRES, P = 4, {6, 13}, 11


def test_default_layout_is_the_papers_grid() -> None:
    layout = Layout.load()
    assert layout.shape == (4, 5)
    assert layout.cells("G") == [GOAL] and set(layout.cells("F")) == FIRES
    assert layout.unreliable_state == P


def test_check_env_passes_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Built directly there is no spec to remake it per render mode; the registered env below
        # covers the render check.
        check_env(GridWorldEnv(), skip_render_check=True)


def test_registered_env_passes_check_env() -> None:
    env = gym.make("lunaa/GridWorld-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)  # has a spec: render modes checked
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs) and info == {}
    assert env.observation_space.n == 20 and env.action_space.n == 4  # type: ignore[attr-defined]
    custom = gym.make("lunaa/GridWorld-v0", layout=Layout.parse("G..\n.P."))
    assert custom.observation_space.n == 6  # type: ignore[attr-defined]
    env.close()
    custom.close()


def step_from(env: GridWorldEnv, s: int, a: int) -> tuple[int, float, bool, bool]:
    env.reset(options={"state": s})
    s2, r, term, trunc, _ = env.step(a)
    return s2, r, term, trunc


def test_rewards_goal_fire_step() -> None:
    env = GridWorldEnv()
    assert step_from(env, 3, RIGHT) == (GOAL, 100.0, True, False)
    assert step_from(env, 9, UP) == (GOAL, 100.0, True, False)
    assert step_from(env, 5, RIGHT) == (6, -100.0, True, False)
    assert step_from(env, P, UP) == (6, -100.0, True, False)  # the wrong advice 'up' at P burns
    assert step_from(env, 12, RIGHT) == (13, -100.0, True, False)
    assert step_from(env, P, RIGHT) == (12, -1.0, False, False)
    assert step_from(env, 0, DOWN) == (5, -1.0, False, False)


def test_borders_and_walls_keep_the_agent_in_place() -> None:
    env = GridWorldEnv()
    assert step_from(env, 0, UP) == (0, -1.0, False, False)
    assert step_from(env, 0, LEFT) == (0, -1.0, False, False)
    assert step_from(env, 19, DOWN) == (19, -1.0, False, False)
    assert step_from(env, 19, RIGHT) == (19, -1.0, False, False)
    walled = GridWorldEnv(Layout.parse("G#.\n.P.\n#.."))
    #                                    0 1 2 / 3 4 5 / 6 7 8
    assert step_from(walled, 2, LEFT) == (2, -1.0, False, False)
    assert step_from(walled, 4, UP) == (4, -1.0, False, False)
    assert step_from(walled, 3, DOWN) == (3, -1.0, False, False)
    assert step_from(walled, 7, LEFT) == (7, -1.0, False, False)
    assert step_from(walled, 3, UP) == (0, 100.0, True, False)


def test_step_matches_the_tables_everywhere() -> None:
    env = GridWorldEnv()
    t = env.tables
    for s in t.start_states:
        for a in range(4):
            s2, r, term, _ = step_from(env, int(s), a)
            assert (s2, r, term) == (t.next_state[s, a], t.reward[s, a], t.terminal[s, a])
    assert t.max_steps == MAX_STEPS == 15 and t.valid.all()


def test_truncation_at_fifteen_steps_with_reward_zero() -> None:
    env = GridWorldEnv()
    env.reset(options={"state": 15})
    rewards = []
    for i in range(1, 16):
        s, r, term, trunc, _ = env.step(DOWN)  # bumps into the bottom border
        rewards.append(r)
        assert s == 15 and not term
        assert trunc == (i == 15)
    assert rewards == [-1.0] * 14 + [0.0]


def test_goal_on_the_fifteenth_step_is_a_goal() -> None:
    env = GridWorldEnv()
    env.reset(options={"state": 15})
    moves = [DOWN] * 8 + [UP, UP, UP, RIGHT, RIGHT, RIGHT, RIGHT]
    assert len(moves) == 15
    out = [env.step(a) for a in moves]
    assert out[-1][:4] == (GOAL, 100.0, True, False)
    assert not any(o[2] or o[3] for o in out[:-1])


def test_reset_restarts_the_step_counter() -> None:
    env = GridWorldEnv()
    env.reset(options={"state": 15})
    for _ in range(10):
        env.step(DOWN)
    env.reset(options={"state": 15})
    for _ in range(14):
        assert not env.step(DOWN)[3]
    assert env.step(DOWN)[3]


def test_start_states_exclude_goal_fire_walls() -> None:
    env = GridWorldEnv()
    expected = set(range(20)) - {GOAL} - FIRES
    assert set(env.tables.start_states.tolist()) == expected
    seen = [env.reset(seed=seed)[0] for seed in range(1500)]
    counts = np.bincount(seen, minlength=20)
    assert set(np.flatnonzero(counts)) == expected
    assert counts[list(expected)].min() > 50  # roughly uniform (1500 / 17 ~ 88 each)
    walled = GridWorldEnv(Layout.parse("G#.\n.P.\nF.."))
    assert walled.layout.start_states == [2, 3, 4, 5, 7, 8]
    for bad in (0, 1, 6, 99):
        with pytest.raises(ValueError, match="not a start state"):
            walled.reset(options={"state": bad})


def test_reset_seed_is_reproducible_and_bad_action_rejected() -> None:
    env = GridWorldEnv()
    assert [env.reset(seed=7)[0] for _ in range(3)] == [env.reset(seed=7)[0]] * 3
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        env.step(4)


def test_render_marks_the_agent() -> None:
    env = GridWorldEnv(render_mode="ansi")
    env.reset(options={"state": P})
    assert env.render() == "....G\n.F...\n.A.F.\n....."


# --- layout files ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("....G\n.F.x.\n.P...\n", ":2:4:", "unknown cell 'x'"),
        ("....G\n.F.\n.P...\n", ":2:4:", "row has 3 cells, the first row has 5"),
        ("...G\n.P...\n", ":2:5:", "row has 5 cells"),
        ("....G\n\n.P...\n", ":2:1:", "row has 0 cells"),
        ("..G \n.P..\n", ":1:4:", "unknown cell ' '"),
        ("G.P\nP..\n", ":2:1:", "a second 'P'"),
    ],
)
def test_layout_errors_name_line_and_column(text: str, where: str, what: str) -> None:
    with pytest.raises(LayoutError) as exc:
        Layout.parse(text, "lab.txt")
    msg = str(exc.value)
    assert msg.startswith("lab.txt" + where) and what in msg


@pytest.mark.parametrize(("text", "what"), [("....\n.P..\n", "no goal 'G'"),
                                            ("...G\n....\n", "no unreliable-advice state 'P'"),
                                            ("\n  \n", "empty")])
def test_layout_errors_for_missing_cells_name_the_file(text: str, what: str) -> None:
    with pytest.raises(LayoutError, match=what) as exc:
        Layout.parse(text, "lab.txt")
    assert str(exc.value).startswith("lab.txt:")


def test_layout_files(tmp_path: Path) -> None:
    good = tmp_path / "good.txt"
    good.write_text("G..\r\n.P.\r\n\r\n")  # CRLF and trailing blank lines are fine
    layout = Layout.load(good)
    assert layout.rows == ("G..", ".P.") and layout.source == str(good)
    bad = tmp_path / "bad.txt"
    bad.write_text("G..\n.P?\n")
    with pytest.raises(LayoutError, match=rf"^{bad}:2:3: unknown cell '\?'"):
        Layout.load(bad)
    missing = tmp_path / "nope.txt"
    with pytest.raises(LayoutError, match=rf"^{missing}: cannot read the layout"):
        Layout.load(missing)
    with pytest.raises(LayoutError, match="cannot read"):
        Layout.load(tmp_path)  # a directory
    assert issubclass(LayoutError, ValueError)


# --- optimal actions ------------------------------------------------------------------------------
def shortest_path_optimal(layout: Layout) -> dict[int, set[int]]:
    """Independent check: optimal moves are those that step along a shortest path to G."""
    env = GridWorldEnv(layout)
    t = env.tables
    n = layout.n_cells
    dist = np.full(n, np.inf)
    queue: deque[int] = deque()
    for g in layout.cells("G"):
        dist[g] = 0
        queue.append(g)
    while queue:  # BFS backwards over non-terminal predecessors
        s2 = queue.popleft()
        for s in layout.start_states:
            for a in range(4):
                if t.next_state[s, a] == s2 and dist[s] == np.inf and layout.cell(s2) != "F":
                    dist[s] = dist[s2] + 1
                    queue.append(s)
    out = {}
    for s in layout.start_states:
        out[s] = {a for a in range(4) if layout.cell(int(t.next_state[s, a])) != "F"
                  and dist[t.next_state[s, a]] == dist[s] - 1}
    return out


def test_optimal_actions_default_layout() -> None:
    env = GridWorldEnv()
    opt = optimal_actions(env.tables)
    assert opt[P] == [RIGHT]  # so the wrong actions at P are up, down, left, as in the paper
    assert sorted(set(range(4)) - set(opt[P])) == [UP, DOWN, LEFT]
    assert opt[3] == [RIGHT] and opt[9] == [UP] and opt[0] == [RIGHT]
    assert opt[14] == [UP]  # right column straight up: 14 -> 9 -> 4
    assert set(opt[8]) == {UP, RIGHT}  # two equally short ways: ties are kept
    for terminal in (GOAL, *FIRES):
        assert opt[terminal] == []
    expected = shortest_path_optimal(env.layout)
    assert {s: set(opt[s]) for s in env.layout.start_states} == expected


def test_optimal_actions_with_walls_match_shortest_paths() -> None:
    layout = Layout.parse("..#.G\n.##F.\n..P..\n#....")
    opt = optimal_actions(GridWorldEnv(layout).tables)
    expected = shortest_path_optimal(layout)
    assert {s: set(opt[s]) for s in layout.start_states} == expected
    assert all(expected[s] for s in layout.start_states)
