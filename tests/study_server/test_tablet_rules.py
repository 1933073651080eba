"""The tablet's share of its ``hello`` (api/routes/tablet.py ``tablet_rules``): made once per
protocol and version of its file, not again at every join (200 tablets joining at once each
made them, and the first imported the task's env while the other joins waited)."""

from __future__ import annotations

import os
from pathlib import Path

from services.protocols import load_protocol_cached
from services.study_server.api.routes import tablet


def test_the_rules_are_made_once_per_version_of_the_protocol_file(tmp_path: Path) -> None:
    built_in = Path(tablet.__file__).parents[3] / "protocols" / "ex2.yaml"
    lab = tmp_path / "ex2.yaml"  # a lab's own ex2 replaces the built-in one
    lab.write_text(built_in.read_text())
    first = tablet.tablet_rules("ex2", tmp_path)
    assert first["boxes"] and first["labels"]["actions"] and first["runs"]
    made = tablet._RULES[("ex2", str(tmp_path))]
    again = tablet.tablet_rules("ex2", tmp_path)
    assert again == first and tablet._RULES[("ex2", str(tmp_path))] is made  # not made again
    again["instructions"] = "changed by a caller"
    assert tablet.tablet_rules("ex2", tmp_path)["instructions"] == first["instructions"]

    text = lab.read_text().replace("instructions: |", "instructions: |\n  The lab's words.", 1)
    lab.write_text(text)
    st = lab.stat()
    os.utime(lab, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a new version of the file
    edited = tablet.tablet_rules("ex2", tmp_path)
    assert edited["instructions"].startswith("The lab's words.")
    assert edited["instructions"] == load_protocol_cached("ex2", tmp_path).instructions
    assert tablet._RULES[("ex2", str(tmp_path))] is not made


def test_warm_makes_every_protocols_rules_and_skips_a_broken_file(tmp_path: Path) -> None:
    (tmp_path / "broken.yaml").write_text("name: broken\nthis is: [not a protocol\n")
    tablet.warm_tablet_rules(tmp_path)
    made = {name for name, where in tablet._RULES if where == str(tmp_path)}
    assert {"ex1a", "ex1b", "ex2"} <= made and "broken" not in made
