"""The numba PCG64 stream gives numpy's doubles, with jumps over the uniforms nobody reads."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.pcg64 import jump, jump_table, read, stream_states


@pytest.mark.parametrize("seed", [0, 7, 2026])
def test_reads_and_jumps_give_numpys_doubles(seed: int) -> None:
    seeds = np.random.SeedSequence(seed).spawn(3)
    expected = np.random.default_rng(seeds[2]).random(4000)
    table = jump_table(130)
    hi, lo, ih, il = stream_states(seeds)[2]
    rng = np.random.default_rng(seed)
    lengths = [0, 0, 1, len(table) - 1, *rng.integers(0, len(table), 200).tolist()]
    pos, got, at = 0, [], []
    for d in lengths:
        target = pos + d
        if target >= len(expected):
            break
        hi, lo, u = _u64(*read(hi, lo, ih, il, target - pos, table))
        got.append(u)
        at.append(target)
        pos = target + 1
    assert len(at) > 40
    np.testing.assert_array_equal(got, expected[at])
    # A jump then a draw is the draw after the skipped ones, whatever the jump's length.
    hi, lo = _u64(*jump(hi, lo, ih, il, len(table) - 1, table))
    _, _, u = read(hi, lo, ih, il, 0, table)
    rest = np.random.default_rng(seeds[2]).random(pos + len(table))
    assert u == rest[-1]


def _u64(*values: object) -> tuple:  # type: ignore[type-arg]
    """numba returns uint64 scalars as Python ints; give them back their type."""
    return tuple(np.uint64(v) if isinstance(v, int) else v for v in values)


def test_streams_are_default_rngs_states() -> None:
    seeds = np.random.SeedSequence(1).spawn(2)
    st = stream_states(seeds)
    assert st.dtype == np.uint64 and st.shape == (2, 4)
    for k, seed in enumerate(seeds):
        state = np.random.default_rng(seed).bit_generator.state["state"]
        assert int(st[k, 0]) << 64 | int(st[k, 1]) == state["state"]
        assert int(st[k, 2]) << 64 | int(st[k, 3]) == state["inc"]
