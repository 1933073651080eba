"""Fixtures shared by every test folder: a real Zenoh router on a free loopback port."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from services.common import bus


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """An embedded Zenoh router (multicast scouting off) for one test module; its endpoint.

    Folders that need another shape (tests/integration: the router session itself) override it.
    """
    endpoint = bus.free_tcp_endpoint()
    r = bus.open_router(endpoint)
    yield endpoint
    r.close()
