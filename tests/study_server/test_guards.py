"""Failure limits per client address and the one tablet seat per session (pure, clock passed)."""

from __future__ import annotations

from services.study_server.guards import FailureLimiter, TabletSeats


def test_an_address_over_the_limit_waits_until_its_failures_age_out() -> None:
    now = [100.0]
    lim = FailureLimiter(3, 60.0, clock=lambda: now[0])
    for _ in range(3):
        assert lim.retry_after("10.0.0.7") is None
        lim.fail("10.0.0.7")
    assert lim.retry_after("10.0.0.7") == 60
    assert lim.retry_after("10.0.0.8") is None  # per address
    now[0] += 59.5
    assert lim.retry_after("10.0.0.7") == 1
    now[0] += 0.5  # the oldest failure has aged out
    assert lim.retry_after("10.0.0.7") is None


def test_one_device_holds_a_session_until_it_is_released() -> None:
    seats = TabletSeats()
    assert seats.take("s-1", "device-a") and seats.take("s-1", "device-a")  # a reconnect
    assert not seats.take("s-1", "device-b")
    assert seats.take("s-2", "device-b")  # another session
    assert seats.release("s-1") == "device-a"
    assert seats.take("s-1", "device-b") and not seats.take("s-1", "device-a")
