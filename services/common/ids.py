"""The id types of the whole system, one set: names of stations, instances, requests and
producers, and session ids (the Zenoh key chunk, :mod:`services.common.keys`).

A *name* is letters, digits and ``_ . -`` (nothing a key, a URL or a file name must escape).
A *session id* may also hold ``%XX`` escapes (:func:`services.common.keys.encode_session_id`
makes them from any text), at most ``MAX_ID_LENGTH`` characters.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

NAME_PATTERN = r"^[A-Za-z0-9_.\-]+$"
"""Letters, digits, ``_``, ``.``, ``-``: a station, an instance, a request id, a producer."""
MAX_ID_LENGTH = 128
"""Longest session id (and instance name)."""
MAX_PRODUCER_LENGTH = 160
"""Longest producer id (``<service>.<instance>.<boot>``, services/common/outbox.py)."""
SESSION_ID_PATTERN = r"^(?:[A-Za-z0-9_.\-]|%[0-9A-F]{2})+$"
"""A session id's characters (its length is checked apart: at most :data:`MAX_ID_LENGTH`):
what :func:`services.common.keys.encode_session_id` makes."""

ShortName = Annotated[str, Field(min_length=1, max_length=64, pattern=NAME_PATTERN)]
"""A station (booth), a request id, a protocol's object or box id."""
InstanceName = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH,
                                    pattern=NAME_PATTERN)]
"""A service instance (a learner of the pool): its liveliness token's last chunk."""
ProducerName = Annotated[str, Field(min_length=1, max_length=MAX_PRODUCER_LENGTH,
                                    pattern=NAME_PATTERN)]
"""``<service>.<instance>`` that stamps a message (services/common/outbox.py)."""
