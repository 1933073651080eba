"""Tests for the sorting task env (logic only)."""

from __future__ import annotations

import io
import struct
import zlib

import gymnasium as gym
import matplotlib.image
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from services.robot_sim.factory import make_sorting_env
from services.robot_sim.gridworld import optimal_actions
from services.robot_sim.render import OBJECT_PLACE, box_layout, encode_png, rgb_for
from services.robot_sim.sorting import (
    DROP,
    GO_TO_OBJECT,
    GRASP,
    SortingEnv,
    SortObject,
    Weight,
    sensed_weight,
    weight_from_mass,
)

HEAVY = SortObject(Weight.HIGH, colour="blue", name="heavy blue")
LIGHT = SortObject(Weight.LOW, colour="blue", name="light blue")


def read_png(data: bytes) -> np.ndarray:
    """A minimal PNG decoder (8-bit RGB/RGBA, filter 0) that checks every chunk's CRC."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == crc, kind
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    assert header is not None
    w, h, depth, colour_type = header[:4]
    assert depth == 8
    c = {2: 3, 6: 4}[colour_type]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * c)
    assert not rows[:, 0].any()
    return rows[:, 1:].reshape(h, w, c)


def run(env: SortingEnv, obj: SortObject, actions: list[int]) -> list[tuple]:
    s, info = env.reset(options={"object": obj})
    out = [(s, 0.0, False, False, info)]
    for a in actions:
        out.append(env.step(a))
    return out


@pytest.mark.parametrize("k", [2, 3])
def test_check_env(k: int) -> None:
    check_env(gym.make("lunaa/Sorting-v0", n_boxes=k).unwrapped, skip_render_check=False)
    for mode in ("rgb_array", "ansi"):
        env = gym.make("lunaa/Sorting-v0", n_boxes=k, render_mode=mode).unwrapped
        check_env(env, skip_render_check=False)


def test_registered_and_factory() -> None:
    env = gym.make("lunaa/Sorting-v0", n_boxes=3)
    assert env.observation_space.n == 15
    assert isinstance(make_sorting_env("logic", n_boxes=2, threshold_kg=0.5), SortingEnv)
    with pytest.raises(ValueError, match="sim 'mujoco'"):
        make_sorting_env("mujoco")


@pytest.mark.parametrize(("k", "n_states"), [(2, 12), (3, 15)])
def test_state_enumeration(k: int, n_states: int) -> None:
    env = SortingEnv(k)
    assert env.observation_space.n == len(env.state_names) == n_states
    assert env.action_space.n == k + 3
    positions = ["AT-HOME", "AT-OBJECT", *(f"AT-BOX-{j}" for j in range(1, k + 1))]
    for w in Weight:
        for p, pname in enumerate(positions):
            s = w * (k + 2) + p
            assert env.state_id(w, p) == env.state_id(w.name, pname) == s
            assert env.state_names[s] == f"{w.name}/{pname}"
            assert env.decode(s) == (w, p)
            assert env.state_by_name(f"{w.name}/{pname}") == s
    assert env.state_names[0] == "EMPTY/AT-HOME"
    with pytest.raises(ValueError):
        env.decode(n_states)
    with pytest.raises(ValueError, match="unknown state"):
        env.state_by_name("FULL/AT-HOME")


def test_action_names() -> None:
    env = SortingEnv(3, box_labels=["light", "medium", "heavy"])
    assert env.action_names == ("GO-TO-OBJECT", "GRASP", "DROP",
                                "GO-TO-BOX-1", "GO-TO-BOX-2", "GO-TO-BOX-3")
    assert env.Action.GO_TO_BOX_3 == 5 == env.go_to_box(3) == env.action_by_name("GO-TO-BOX-3")
    assert env.box_of(5) == 3 and env.box_of(GRASP) is None
    assert env.box_labels == ("light", "medium", "heavy")
    assert env.box_by_label("Heavy") == 3
    with pytest.raises(ValueError, match="no box labelled 'blue'"):
        env.box_by_label("blue")
    with pytest.raises(ValueError, match="unknown action"):
        env.action_by_name("GO-TO-BOX-4")
    with pytest.raises(ValueError, match="3 box labels for 2 boxes"):
        SortingEnv(2, box_labels=["a", "b", "c"])


def test_labels_name_the_boxes_by_their_labels() -> None:
    """The words the tablet's buttons and the dashboard show (the pages parse no name)."""
    env = SortingEnv(3, box_labels=["light", "medium", "heavy"])
    assert [env.action_label(a) for a in range(6)] == [
        "Go to object", "Grasp", "Drop", "Go to the light box", "Go to the medium box",
        "Go to the heavy box"]
    named = {env.state_names[s]: env.state_label(s) for s in range(len(env.state_names))}
    assert (named["HIGH/AT-BOX-1"], named["LOW/AT-BOX-3"], named["EMPTY/AT-HOME"],
            named["LOW/AT-OBJECT"]) == ("HIGH, at the light box", "LOW, at the heavy box",
                                        "EMPTY, at home", "LOW, at object")
    plain = SortingEnv(2)  # no labels: the boxes by number
    assert (plain.action_label(4), plain.state_label(plain.state_by_name("EMPTY/AT-BOX-2"))) \
        == ("Go to box 2", "EMPTY, at box 2")


def test_valid_mask_rules() -> None:
    env = SortingEnv(2)
    v = env.tables.valid
    names = env.action_names

    def allowed(state: str) -> set[str]:
        return {names[a] for a in np.flatnonzero(v[env.state_by_name(state)])}
    assert allowed("EMPTY/AT-HOME") == {"GO-TO-OBJECT", "GO-TO-BOX-1", "GO-TO-BOX-2"}
    assert allowed("EMPTY/AT-OBJECT") == {"GRASP", "GO-TO-BOX-1", "GO-TO-BOX-2"}
    assert allowed("EMPTY/AT-BOX-1") == {"GO-TO-OBJECT", "GO-TO-BOX-2"}
    assert allowed("HIGH/AT-OBJECT") == {"GO-TO-BOX-1", "GO-TO-BOX-2"}
    assert allowed("LOW/AT-BOX-2") == {"DROP", "GO-TO-BOX-1"}
    assert allowed("HIGH/AT-HOME") == {"GO-TO-BOX-1", "GO-TO-BOX-2"}
    assert v.any(axis=1).all(), "every state has a possible action"
    assert v[:, GRASP].sum() == 1, "GRASP only with an empty gripper at the object"
    s, info = env.reset(options={"object": HEAVY})
    assert info["action_mask"].dtype == np.int8
    assert (info["action_mask"] == v[s]).all()


@pytest.mark.parametrize("obj", [HEAVY, LIGHT])
def test_optimal_episode_rewards(obj: SortObject) -> None:
    env = SortingEnv(2, correct_box={"HIGH": 2, "LOW": 1})
    s, _ = env.reset(options={"object": obj})
    rewards, steps = [], 0
    while True:
        s, r, term, trunc, info = env.step(env.optimal_action(s))
        rewards.append(r)
        steps += 1
        if term or trunc:
            break
    assert term and not trunc and steps == 4
    assert rewards == [0.0, 0.0, 0.0, 10.0]
    assert info["correct"] and info["box"] == (2 if obj is HEAVY else 1) == info["correct_box"]
    assert env.state_names[s] == f"EMPTY/AT-BOX-{info['box']}"


def test_wrong_box_ends_with_minus_ten() -> None:
    env = SortingEnv(2)  # HIGH -> box 1
    traj = run(env, HEAVY, [GO_TO_OBJECT, GRASP, env.go_to_box(2), DROP])
    s, r, term, trunc, info = traj[-1]
    assert (r, term, trunc, info["correct"], info["box"]) == (-10.0, True, False, False, 2)
    assert [t[1] for t in traj[1:-1]] == [0.0, 0.0, 0.0]


def test_weight_hidden_until_grasp() -> None:
    env = SortingEnv(2)
    acts = [env.go_to_box(1), GO_TO_OBJECT, GRASP]
    heavy, light = run(env, HEAVY, acts), run(env, LIGHT, acts)
    for h, lo in zip(heavy[:-1], light[:-1], strict=True):
        assert h[0] == lo[0] and env.decode(h[0])[0] == Weight.EMPTY
        assert h[4]["state_name"] == lo[4]["state_name"]
        assert "correct_box" not in h[4]
    assert env.state_names[heavy[-1][0]] == "HIGH/AT-OBJECT"
    assert env.state_names[light[-1][0]] == "LOW/AT-OBJECT"


def test_invalid_action_keeps_state_and_bad_action_raises() -> None:
    env = SortingEnv(2)
    s, _ = env.reset(options={"object": HEAVY})
    s2, r, term, trunc, info = env.step(DROP)
    assert (s2, r, term, trunc) == (s, 0.0, False, False) and info["invalid_action"]
    with pytest.raises(ValueError, match="action 7"):
        env.step(7)


def test_truncation_at_max_steps() -> None:
    env = SortingEnv(2, max_steps=3)
    env.reset(options={"object": LIGHT})
    results = [env.step(a) for a in (env.go_to_box(1), env.go_to_box(2), env.go_to_box(1))]
    assert [t[3] for t in results] == [False, False, True]
    assert not any(t[2] for t in results) and all(t[1] == 0.0 for t in results)


@pytest.mark.parametrize("k", [2, 3])
def test_optimal_action_matches_value_iteration(k: int) -> None:
    env = SortingEnv(k, correct_box={Weight.HIGH: k, Weight.LOW: 1})
    for w in (Weight.HIGH, Weight.LOW):
        best = optimal_actions(env.mdp_tables(w))
        for s, acts in enumerate(best):
            if acts:  # states after a drop are absorbing and have none
                assert acts == [env.optimal_action(s)], env.state_names[s]
        assert sum(1 for a in best if not a) == k


def test_objects_cycle_and_random_objects() -> None:
    env = SortingEnv(2, objects=[HEAVY, LIGHT])
    names = [env.reset()[1]["object"] for _ in range(3)]
    assert names == ["heavy blue", "light blue", "heavy blue"]
    env = SortingEnv(2)
    weights = {env.reset(seed=i) and env.object.weight for i in range(20)}
    assert weights == {Weight.HIGH, Weight.LOW}
    with pytest.raises(TypeError, match="SortObject"):
        env.reset(options={"object": "heavy"})


def test_mapping_and_object_validation() -> None:
    with pytest.raises(ValueError, match="not one of 1..2"):
        SortingEnv(2, correct_box={"HIGH": 3, "LOW": 1})
    with pytest.raises(ValueError, match="no box for \\['LOW'\\]"):
        SortingEnv(2, correct_box={"HIGH": 1})
    with pytest.raises(ValueError, match="not EMPTY"):
        SortObject(Weight.EMPTY)
    with pytest.raises(ValueError, match="positive"):
        SortObject(Weight.LOW, mass_kg=0.0)
    assert SortObject("low").weight is Weight.LOW
    assert SortObject(Weight.HIGH).mass == 1.0 and SortObject(Weight.LOW, mass_kg=0.3).mass == 0.3


def test_ex2_three_classes_on_two_sensed_weights() -> None:
    assert sensed_weight("heavy") is Weight.HIGH and sensed_weight("Light") is Weight.LOW
    assert sensed_weight("medium") is Weight.LOW
    assert sensed_weight("medium", high_classes=("heavy", "medium")) is Weight.HIGH
    with pytest.raises(ValueError):
        sensed_weight("empty")
    assert weight_from_mass(0.61, 0.6) is Weight.HIGH and weight_from_mass(0.6, 0.6) is Weight.LOW
    env = SortingEnv(3, correct_box={"LOW": 1, "HIGH": 3}, box_labels=["light", "medium", "heavy"])
    for obj in (HEAVY, LIGHT):
        r = run(env, obj, [GO_TO_OBJECT, GRASP, env.go_to_box(2), DROP])[-1][1]
        assert r == -10.0, "no sensed weight belongs in the medium box"


def test_png_encoding_round_trip() -> None:
    rng = np.random.default_rng(0)
    for c in (3, 4):
        img = rng.integers(0, 256, (7, 5, c), dtype=np.uint8)
        data = encode_png(img)
        assert (read_png(data) == img).all()
        decoded = matplotlib.image.imread(io.BytesIO(data), format="png")
        assert decoded.shape == img.shape
        assert np.allclose(decoded * 255, img, atol=0.5)
    with pytest.raises(ValueError, match="not \\(H, W, 3|4\\)"):
        encode_png(np.zeros((4, 4)))


def test_schematic_png_shows_the_state() -> None:
    env = SortingEnv(2, box_labels=["blue", "orange"], render_mode="rgb_array")
    env.reset(options={"object": SortObject(Weight.LOW, colour="red")})
    before = read_png(env.render_png())
    assert before.shape == (480, 640, 3)
    env.step(GO_TO_OBJECT)
    env.step(GRASP)
    env.step(env.go_to_box(2))
    after = env.render()
    assert isinstance(after, np.ndarray) and after.shape == (480, 640, 3)
    red = np.round(np.array(rgb_for("red")) * 255).astype(np.uint8)
    where_red = np.argwhere((after == red).all(axis=2))
    assert where_red.size and where_red[:, 0].max() < 160, "the object is up at the boxes"
    assert (before != after).any()
    assert SortingEnv(2, render_mode="ansi").render().startswith("EMPTY/AT-HOME")


def test_schematic_shows_contents_as_layers() -> None:
    env = SortingEnv(3, box_labels=["light", "medium", "heavy"])
    env.reset(options={"object": SortObject(Weight.HIGH, colour="clear",
                                            contents=(("stones", 0.5), ("feathers", 0.5)))})
    img = env.schematic(320, 240)
    x, y = OBJECT_PLACE
    stones = np.round(np.array(rgb_for("stones")) * 255)
    feathers = np.round(np.array(rgb_for("feathers")) * 255)
    assert (img[y + 6, x] == stones).all() and (img[y - 6, x] == feathers).all()
    with pytest.raises(ValueError, match="sum to at most 1"):
        SortObject(Weight.LOW, contents=(("stones", 0.7), ("screws", 0.5)))


@pytest.mark.parametrize(("labels", "colours"), [(["blue", "orange"], ["blue", "orange"]),
                                                 (["light", "medium", "heavy"], None)])
def test_schematic_fills_the_picture_and_names_the_boxes(labels: list[str],
                                                         colours: list[str] | None) -> None:
    """The whole picture, in every state (it sat small at the top once the gripper and the
    object were at a box), with each box's protocol label on the physics scene's sign."""
    from services.robot_sim.textures import sign_image

    env = SortingEnv(len(labels), box_labels=labels, box_colours=colours)
    env.reset(options={"object": SortObject(Weight.HIGH, colour="red")})
    pictures = [env.schematic()]
    for action in (GO_TO_OBJECT, GRASP, env.go_to_box(1), DROP):
        env.step(action)
        pictures.append(env.schematic())
    for img in pictures:
        content = np.argwhere((img != 235).any(axis=2))
        (top, left), (bottom, right) = content.min(axis=0), content.max(axis=0)
        assert (bottom - top) / img.shape[0] > 0.8 and (right - left) / img.shape[1] > 0.8, \
            (top, left, bottom, right)
    k = 2  # 640x480 is the 320x240 layout scaled by 2
    for (bx, by, half), label, colour in zip(box_layout(len(labels)), labels,
                                             colours or [None] * len(labels), strict=True):
        sw, sh = round((2 * half + 8) * k), round((2 * half + 8) * 0.4 * k)
        x0, y0 = round(bx * k - sw / 2), round((by + half + 4) * k)
        sign = np.asarray(sign_image(label, rgb_for(colour) if colour else None, (sw, sh)))
        assert (pictures[0][y0:y0 + sh, x0:x0 + sw] == sign).all(), label


def test_schematic_frames_are_drawn_once_and_show_the_state() -> None:
    """The logic sim's camera frame comes from cached layers and a cache of encoded pictures:
    the same pixels as drawing the state's schematic anew, in every state, and a picture
    shown before is not drawn again."""
    from services.robot_sim.render import schematic_frame

    env = SortingEnv(3, box_labels=["light", "medium", "heavy"], image_size=(400, 300))
    obj = SortObject(Weight.HIGH, colour="clear", contents=(("stones", 0.3),))
    episodes = []
    for _ in range(2):
        env.reset(options={"object": obj})
        shown = [env.render_frame("png")]
        assert (read_png(shown[-1]) == env.schematic()).all()
        for action in (GO_TO_OBJECT, GRASP, env.go_to_box(3), DROP):
            env.step(action)
            shown.append(env.render_frame("png"))
            assert (read_png(shown[-1]) == env.schematic()).all(), env.state_names[env.state]
        episodes.append(shown)
    assert episodes[0] == episodes[1]
    # every state its own picture: hovering over the object and holding it differ (the
    # gripper's jaws), and so do carrying it at a box and having dropped it there
    assert len(set(episodes[0])) == 5
    hits = schematic_frame.cache_info().hits
    env.reset(options={"object": obj})
    env.render_frame("png")
    assert schematic_frame.cache_info().hits == hits + 1
