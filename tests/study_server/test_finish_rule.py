"""The finish rule's cheap half (services/study_server/sessions.may_finish), which the bridge
asks before it reads a session: an episode before the known last one cannot end it."""

from __future__ import annotations

from services.study_server.sessions import may_finish


def test_only_the_last_episode_or_an_unknown_session_may_finish() -> None:
    last: dict[str, int | None] = {"s": 19, "gone": None}
    assert [may_finish(last, "s", e) for e in (0, 18, 19, 20)] == [False, False, True, True]
    assert may_finish(last, "gone", 19) is False  # no episode planned: nothing to finish
    assert may_finish(last, "new", 0) is True  # not read yet: finish_if_done reads it
