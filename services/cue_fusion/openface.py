"""OpenFace 2.0 CSV adapter: import a whole output file or tail one that is being written live."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from services.cue_fusion.fusion import AU_INTENSITY, AUFrame

__all__ = ["AUFrame", "OpenFaceParser", "OpenFaceTail", "ParseStats", "read_openface_csv"]

log = logging.getLogger(__name__)

#: Columns a row must have besides at least one ``AUxx_r``; ``face_id`` is optional.
REQUIRED = ("frame", "timestamp", "confidence", "success")
#: Reasons logged at WARNING per parser before they go to DEBUG, so a bad file cannot flood logs.
LOG_LIMIT = 10
#: A line longer than this (bytes) is not OpenFace output; the tailer drops it.
MAX_LINE = 1 << 20


@dataclass
class ParseStats:
    """Counters of one parser: rows parsed, headers seen, malformed rows by reason."""

    rows: int = 0
    headers: int = 0
    malformed: Counter[str] = field(default_factory=Counter)

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())


class OpenFaceParser:
    """Parses OpenFace 2.0 CSV lines one at a time; a line that is a header (re)sets the columns.

    OpenFace writes ``frame, face_id, timestamp, confidence, success, ..., AU01_r, ..., AU45_c``
    with a space after each comma; names and values are stripped. Malformed lines are counted in
    :attr:`stats` by reason and logged, never raised.
    """

    def __init__(self, source: str = "<openface>") -> None:
        self.source = source
        self.stats = ParseStats()
        self._cols: list[str] | None = None
        self._idx: dict[str, int] = {}
        self._au_idx: list[tuple[str, int]] = []

    @property
    def has_header(self) -> bool:
        return self._cols is not None

    def reset(self) -> None:
        """Forget the header (file truncated or replaced)."""
        self._cols = None

    def bad(self, reason: str, lineno: int, detail: str) -> None:
        self.stats.malformed[reason] += 1
        level = logging.WARNING if self.stats.malformed[reason] <= LOG_LIMIT else logging.DEBUG
        log.log(level, "%s line %d skipped (%s): %s", self.source, lineno, reason, detail)

    @staticmethod
    def is_header(fields: list[str]) -> bool:
        return bool(fields) and fields[0] == "frame" and "timestamp" in fields

    def feed(self, line: str, lineno: int = 0) -> AUFrame | None:
        """Parse one line (without its newline); a frame, or None for headers, blanks, bad rows."""
        text = line.strip().lstrip("\ufeff")
        if not text:
            return None
        fields = [f.strip() for f in text.split(",")]
        if self.is_header(fields):
            self._set_header(fields, lineno)
            return None
        if self._cols is None:
            self.bad("no_header", lineno, "row before a valid header")
            return None
        if len(fields) != len(self._cols):
            self.bad("field_count", lineno, f"{len(fields)} fields, header has {len(self._cols)}")
            return None
        try:
            frame = self._frame(fields)
        except ValueError as exc:
            self.bad("bad_value", lineno, str(exc))
            return None
        self.stats.rows += 1
        return frame

    def _set_header(self, fields: list[str], lineno: int) -> None:
        missing = [c for c in REQUIRED if c not in fields]
        aus = [(n, i) for i, n in enumerate(fields) if AU_INTENSITY.match(n)]
        if missing or not aus:
            what = ", ".join(missing) if missing else "AUxx_r columns"
            self._cols = None
            self.bad("bad_header", lineno, f"header lacks {what}")
            return
        self._cols = fields
        self._idx = {n: i for i, n in enumerate(fields)}
        self._au_idx = aus
        self.stats.headers += 1

    def _frame(self, fields: list[str]) -> AUFrame:
        idx = self._idx
        timestamp = _number(fields, idx, "timestamp")
        confidence = _number(fields, idx, "confidence")
        success = _number(fields, idx, "success")
        if success not in (0.0, 1.0):
            raise ValueError(f"success must be 0 or 1, got {fields[idx['success']]!r}")
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"confidence must be in [0, 1], got {confidence}")
        if timestamp < 0:
            raise ValueError(f"timestamp must be >= 0, got {timestamp}")
        face_id = int(_number(fields, idx, "face_id")) if "face_id" in idx else None
        aus = {n: _number(fields, idx, n, i) for n, i in self._au_idx}
        return AUFrame(
            timestamp=timestamp,
            frame=int(_number(fields, idx, "frame")),
            confidence=confidence,
            success=success == 1.0,
            aus=aus,
            face_id=face_id,
        )


def _number(fields: list[str], idx: dict[str, int], name: str, i: int | None = None) -> float:
    raw = fields[idx[name] if i is None else i]
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{name} is not a number: {raw!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} is not finite: {raw!r}")
    return value


def read_openface_csv(
    path: str | os.PathLike[str], stats: ParseStats | None = None
) -> list[AUFrame]:
    """All well-formed rows of an OpenFace 2.0 CSV file (success 0 and low confidence included).

    Malformed rows are skipped, counted and logged; a file without a valid header raises
    ``ValueError``. Pass ``stats`` to receive the counters.
    """
    parser = OpenFaceParser(str(path))
    frames: list[AUFrame] = []
    with open(path, encoding="utf-8", errors="replace", newline="") as fh:
        for lineno, line in enumerate(fh, start=1):
            fr = parser.feed(line, lineno)
            if fr is not None:
                frames.append(fr)
    if stats is not None:
        stats.rows, stats.headers = parser.stats.rows, parser.stats.headers
        stats.malformed.update(parser.stats.malformed)
    if parser.stats.headers == 0:
        raise ValueError(f"{path}: no OpenFace header (needs {', '.join(REQUIRED)}, AUxx_r)")
    return frames


class OpenFaceTail:
    """Follows a CSV file that OpenFace is writing and returns each new complete row once.

    Copes with the file not existing yet, the header arriving later, a half-written last line
    (kept until its newline arrives), truncation (read again from the start) and rotation (the
    rest of the old file is read, then the new one from its start). Truncation is seen by the
    size dropping below what was read, so a file truncated and regrown past that size between
    two polls is not noticed. Not thread-safe: one reader per instance. Parse counters are in
    :attr:`stats`; :attr:`truncations` and :attr:`rotations` count file events.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        poll_interval: float = 0.05,
        from_start: bool = True,
        chunk_size: int = 1 << 20,
    ) -> None:
        self.path = Path(path)
        self.poll_interval = poll_interval
        self.chunk_size = chunk_size
        self.parser = OpenFaceParser(str(self.path))
        self.truncations = 0
        self.rotations = 0
        self._fd: int | None = None
        self._ino: tuple[int, int] | None = None
        self._offset = 0
        self._buf = b""
        self._lineno = 0
        self._skip_existing = not from_start
        self._discard_partial = False

    @property
    def stats(self) -> ParseStats:
        return self.parser.stats

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
        self._fd = None
        self._ino = None

    def __enter__(self) -> OpenFaceTail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open(self) -> bool:
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        st = os.fstat(fd)
        self._fd, self._ino = fd, (st.st_dev, st.st_ino)
        self._offset, self._buf, self._lineno = 0, b"", 0
        self._discard_partial = False
        self.parser.reset()
        if self._skip_existing:
            self._skip_existing = False
            self._seek_end_keeping_header(st.st_size)
        return True

    def _seek_end_keeping_header(self, size: int) -> None:
        """Start at the end of the file, but parse its header line first."""
        assert self._fd is not None
        first = os.pread(self._fd, min(size, MAX_LINE), 0).split(b"\n", 1)
        if len(first) < 2:
            return  # no complete header yet: read from the start
        self.parser.feed(first[0].decode("utf-8", "replace"), 1)
        self._offset = size
        # Line numbers in logs count from here. A half-written row at the end is dropped.
        if os.pread(self._fd, 1, size - 1) != b"\n":
            self._discard_partial = True

    def _read_available(self) -> list[AUFrame]:
        assert self._fd is not None
        out: list[AUFrame] = []
        while True:
            data = os.pread(self._fd, self.chunk_size, self._offset)
            if not data:
                return out
            self._offset += len(data)
            self._buf += data
            *lines, self._buf = self._buf.split(b"\n")
            if lines and self._discard_partial:
                self._discard_partial = False
                lines = lines[1:]
            if len(self._buf) > MAX_LINE:
                self._lineno += 1
                self.parser.bad("line_too_long", self._lineno, f"no newline in {MAX_LINE} bytes")
                self._buf = b""
            for raw in lines:
                self._lineno += 1
                fr = self.parser.feed(raw.decode("utf-8", "replace"), self._lineno)
                if fr is not None:
                    out.append(fr)

    def poll(self, final: bool = False) -> list[AUFrame]:
        """New complete rows since the last call (never blocks, never raises on bad data).

        ``final=True`` also parses a last line without a newline (the writer has finished).
        """
        out: list[AUFrame] = []
        if self._fd is None and not self._open():
            return out
        assert self._fd is not None
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            st = None
        if st is not None and (st.st_dev, st.st_ino) != self._ino:
            out += self._read_available()  # the rest of the rotated-away file
            out += self._flush_partial()
            self.close()
            self.rotations += 1
            log.info("%s replaced (rotation); reading the new file", self.path)
            if self._open():
                out += self._read_available()
            return out
        if os.fstat(self._fd).st_size < self._offset:
            self.truncations += 1
            log.info("%s truncated; reading again from the start", self.path)
            self._offset, self._buf, self._lineno = 0, b"", 0
            self.parser.reset()
        out += self._read_available()
        if final:
            out += self._flush_partial()
        return out

    def _flush_partial(self) -> list[AUFrame]:
        """Parse a last line that has no newline (its writer is done with the file)."""
        if not self._buf:
            return []
        self._lineno += 1
        fr = self.parser.feed(self._buf.decode("utf-8", "replace"), self._lineno)
        self._buf = b""
        return [] if fr is None else [fr]

    def follow(
        self, stop: threading.Event | None = None, idle_timeout: float | None = None
    ) -> Iterator[AUFrame]:
        """Yield rows as they arrive, until ``stop`` is set or none came for ``idle_timeout`` s."""
        last = time.monotonic()
        while stop is None or not stop.is_set():
            frames = self.poll()
            if frames:
                last = time.monotonic()
                yield from frames
                continue
            if idle_timeout is not None and time.monotonic() - last >= idle_timeout:
                return
            if stop is not None:
                stop.wait(self.poll_interval)
            else:
                time.sleep(self.poll_interval)

    def __iter__(self) -> Iterator[AUFrame]:
        return self.follow()
