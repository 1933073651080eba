"""services/common/heap.py: what a process's entry point freezes is out of the collector's reach."""

from __future__ import annotations

import gc
import weakref

from services.common.heap import freeze_startup_heap


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycle() -> weakref.ref[_Node]:
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def test_a_cycle_alive_at_the_freeze_is_skipped_by_full_collections_and_garbage_made_after_is_not(
) -> None:
    gc.collect()
    gc.disable()  # no collection of ours in between
    try:
        frozen = _Node()
        frozen.other = frozen  # a cycle, still referenced at the freeze
        before_ref = weakref.ref(frozen)
        count = freeze_startup_heap()
        assert count == gc.get_freeze_count() > 0
        del frozen  # now garbage, but frozen: a full collection does not walk it
        gc.collect()
        assert before_ref() is not None
        made_after = _cycle()  # garbage made after the freeze is collected as ever
        gc.collect()
        assert made_after() is None
    finally:
        gc.unfreeze()  # this test process's objects back where they were
        gc.enable()
    gc.collect()
    assert before_ref() is None
