"""OpenFace 2.0 CSV import and live tailing on real files, threads and subprocesses."""

from __future__ import annotations

import logging
import os
import random
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from services.cue_fusion.openface import OpenFaceTail, ParseStats, read_openface_csv

AU_R_NAMES = {
    "AU01_r", "AU02_r", "AU04_r", "AU05_r", "AU06_r", "AU07_r", "AU09_r", "AU10_r", "AU12_r",
    "AU14_r", "AU15_r", "AU17_r", "AU20_r", "AU23_r", "AU25_r", "AU26_r", "AU45_r",
}  # fmt: skip


def _expected(rows):
    return [(r.frame, r.timestamp, r.confidence, r.success == 1, r.aus) for r in rows]


def _got(frames):
    return [(f.frame, f.timestamp, f.confidence, f.success, dict(f.aus)) for f in frames]


def _with_malformed(text: str) -> tuple[str, int]:
    """Insert four broken rows after the third data row; returns the text and their count."""
    lines = text.splitlines(keepends=True)
    au12 = [c.strip() for c in lines[0].split(",")].index("AU12_r")
    good = lines[4]
    fields = good.rstrip("\n").split(", ")
    short = ", ".join(fields[:-3]) + "\n"
    word = ", ".join(fields[:au12] + ["abc"] + fields[au12 + 1 :]) + "\n"
    nan = ", ".join(fields[:3] + ["nan"] + fields[4:]) + "\n"
    success2 = ", ".join(fields[:4] + ["2"] + fields[5:]) + "\n"
    return "".join(lines[:4] + [short, word, nan, success2] + lines[4:]), 4


def test_whole_import_strips_names_and_keeps_only_intensities(tmp_path, synth, caplog):
    s = synth(seed=1).add(20).add(3, success=0, confidence=0.0).add(4, confidence=0.4).add(5)
    text, n_bad = _with_malformed(s.text())
    assert text.splitlines()[0].startswith("frame, face_id, timestamp, confidence, success")
    path = tmp_path / "webcam.csv"
    path.write_text(text)
    stats = ParseStats()
    with caplog.at_level(logging.WARNING, logger="services.cue_fusion.openface"):
        frames = read_openface_csv(path, stats)
    assert _got(frames) == _expected(s.rows)
    assert {f.face_id for f in frames} == {0}
    assert all(set(f.aus) == AU_R_NAMES for f in frames)
    assert [f.success for f in frames].count(False) == 3
    assert stats.rows == len(s.rows) == 32
    assert stats.malformed_total == n_bad
    assert stats.malformed == {"field_count": 1, "bad_value": 3}
    assert len(caplog.records) == n_bad
    assert "line 5" in caplog.records[0].getMessage()


def test_import_without_face_id_and_with_crlf(tmp_path, synth):
    s = synth(seed=2, face_id=False).add(6)
    path = tmp_path / "old.csv"
    path.write_bytes(s.text().replace("\n", "\r\n").encode())
    frames = read_openface_csv(path)
    assert _got(frames) == _expected(s.rows)
    assert all(f.face_id is None for f in frames)


def test_import_rejects_file_without_header(tmp_path, synth):
    s = synth(seed=3).add(3)
    path = tmp_path / "noheader.csv"
    path.write_text("".join(s.text().splitlines(keepends=True)[1:]))
    stats = ParseStats()
    with pytest.raises(ValueError, match="no OpenFace header"):
        read_openface_csv(path, stats)
    assert stats.malformed == {"no_header": 3}


def test_import_rejects_header_without_success(tmp_path, synth):
    s = synth(seed=3).add(2)
    path = tmp_path / "bad.csv"
    path.write_text(s.text().replace(" success,", " succes,", 1))
    stats = ParseStats()
    with pytest.raises(ValueError, match="no OpenFace header"):
        read_openface_csv(path, stats)
    assert stats.malformed == {"bad_header": 1, "no_header": 2}


def test_tail_waits_for_file_header_and_complete_lines(tmp_path, synth):
    s = synth(seed=4).add(3)
    text = s.text()
    head, r1, r2, r3 = text.splitlines(keepends=True)
    path = tmp_path / "live.csv"
    tail = OpenFaceTail(path)
    assert tail.poll() == []  # no file yet
    path.write_text("")
    assert tail.poll() == []
    with open(path, "a") as fh:
        fh.write(head[:30])
        fh.flush()
        assert tail.poll() == []  # half a header
        fh.write(head[30:] + r1[:17])
        fh.flush()
        assert tail.poll() == []  # header, half a row
        fh.write(r1[17:] + r2[:-1])
        fh.flush()
        assert _got(tail.poll()) == _expected(s.rows[:1])
        fh.write("\n" + r3[:-1])
        fh.flush()
        assert _got(tail.poll()) == _expected(s.rows[1:2])
    assert _got(tail.poll(final=True)) == _expected(s.rows[2:])
    assert tail.stats.malformed_total == 0
    tail.close()


def _chunks(data: bytes, rng: random.Random) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = rng.randint(1, 900)
        out.append(data[i : i + n])
        i += n
    return out


def test_tail_follows_a_thread_appending_chunks(tmp_path, synth):
    s = synth(seed=5).add(60).add(5, success=0, confidence=0.0).add(40)
    data = s.text().encode()
    path = tmp_path / "live.csv"
    rng = random.Random(5)
    chunks = _chunks(data, rng)
    assert any(not c.endswith(b"\n") for c in chunks)  # lines are split mid-way

    def writer() -> None:
        with open(path, "ab") as fh:
            for c in chunks:
                fh.write(c)
                fh.flush()
                time.sleep(rng.random() * 0.004)

    t = threading.Thread(target=writer)
    got = []
    with OpenFaceTail(path, poll_interval=0.002) as tail:
        t.start()
        while t.is_alive():
            got += tail.poll()
            time.sleep(0.001)
        got += tail.poll(final=True)
        t.join()
        assert tail.stats.malformed_total == 0
    assert _got(got) == _expected(s.rows)


def test_tail_follows_a_subprocess_writer(tmp_path, synth):
    s = synth(seed=6).add(80)
    text, n_bad = _with_malformed(s.text())
    src = tmp_path / "source.csv"
    src.write_text(text)
    path = tmp_path / "live.csv"
    script = textwrap.dedent(
        """
        import random, sys, time
        data = open(sys.argv[1], "rb").read()
        rng = random.Random(7)
        time.sleep(0.2)  # the tailer starts before the file exists
        with open(sys.argv[2], "ab") as fh:
            i = 0
            while i < len(data):
                n = rng.randint(1, 1500)
                fh.write(data[i:i + n]); fh.flush()
                i += n
                time.sleep(0.005)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(src), str(path)])
    tail = OpenFaceTail(path, poll_interval=0.005)
    stop = threading.Event()
    got = []
    try:
        for fr in tail.follow(stop=stop, idle_timeout=20.0):
            got.append(fr)
            if len(got) == len(s.rows):
                stop.set()
    finally:
        proc.wait(timeout=20)
        tail.close()
    assert proc.returncode == 0
    assert _got(got) == _expected(s.rows)
    assert tail.stats.malformed_total == n_bad


def test_tail_rereads_after_truncation(tmp_path, synth):
    first = synth(seed=8).add(6)
    second = synth(seed=9).add(3)
    path = tmp_path / "live.csv"
    path.write_text(first.text())
    with OpenFaceTail(path) as tail:
        assert _got(tail.poll()) == _expected(first.rows)
        with open(path, "w") as fh:  # OpenFace restarted on the same output file
            fh.write(second.text())
        assert _got(tail.poll()) == _expected(second.rows)
        assert tail.truncations == 1
        assert tail.stats.headers == 2


def test_tail_reads_rest_of_rotated_file_then_new_one(tmp_path, synth):
    old = synth(seed=10).add(8)
    new = synth(seed=11).add(4)
    old_lines = old.text().splitlines(keepends=True)
    path = tmp_path / "live.csv"
    path.write_text("".join(old_lines[:6]))  # header + 5 rows
    with OpenFaceTail(path) as tail, open(path, "a") as writer:
        assert _got(tail.poll()) == _expected(old.rows[:5])
        writer.write(old_lines[6])
        writer.flush()
        os.rename(path, tmp_path / "live.csv.1")
        assert _got(tail.poll()) == _expected(old.rows[5:6])  # path gone, old file still read
        writer.write("".join(old_lines[7:]).rstrip("\n"))  # still writing the renamed file
        writer.flush()
        path.write_text(new.text())
        assert _got(tail.poll()) == _expected(old.rows[6:] + new.rows)
        assert tail.rotations == 1
        assert tail.stats.headers == 2


def test_tail_from_end_keeps_header_and_skips_half_row(tmp_path, synth):
    s = synth(seed=12).add(10)
    lines = s.text().splitlines(keepends=True)
    path = tmp_path / "live.csv"
    path.write_text("".join(lines[:6]) + lines[6][:20])
    with OpenFaceTail(path, from_start=False) as tail:
        assert tail.poll() == []
        with open(path, "a") as fh:
            fh.write(lines[6][20:] + "".join(lines[7:]))
        assert _got(tail.poll()) == _expected(s.rows[6:])
        assert tail.stats.malformed_total == 0


def test_tail_survives_garbage(tmp_path, synth):
    s = synth(seed=13).add(3)
    lines = s.text().splitlines(keepends=True)
    path = tmp_path / "live.csv"
    path.write_bytes(
        b"\xff\xfe\x00garbage\n" + "".join(lines[:2]).encode() + b"1, 2, 3\n\n"
        + "".join(lines[2:]).encode()
    )  # fmt: skip
    with OpenFaceTail(path) as tail:
        assert _got(tail.poll()) == _expected(s.rows)
        assert tail.stats.malformed == {"no_header": 1, "field_count": 1}
