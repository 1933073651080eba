"""A long-running process's start-up objects, kept out of Python's cyclic garbage collector.

Everything a service imports and builds before its first message (modules, classes, pydantic
schemas, SQLAlchemy mappers, protocols, ...) lives as long as the process. Left in the
collector's oldest generation, every full collection walks all of it while holding the GIL:
measured on the 2-core development machine, a full collection right after the imports takes
25 ms in the learner, 32 ms in cue_fusion, 52 ms in robot_sim and 82 ms in the study server
(43k-105k objects), and during a 50-tablet bench one of them paused the study server 261 ms and
cue_fusion 140 ms: every message of every session waited that long. :func:`freeze_startup_heap`
collects once, then moves what is left to the permanent generation (:func:`gc.freeze`); later
full collections walk only what was made since. Frozen objects are still freed by their
reference counts; only a reference cycle among them would stay, and start-up objects are not
dropped. Called once per process, by its entry point (``lunaa service``, ``lunaa serve``),
when the service is built and before it takes its first message: never from a library call,
since a test process that runs services in threads would freeze its own garbage too.
"""

from __future__ import annotations

import gc


def freeze_startup_heap() -> int:
    """Collect, then freeze every object alive now; the number frozen in all (for a log line)."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


__all__ = ["freeze_startup_heap"]
