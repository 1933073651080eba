"""Settings: defaults, LUNAA__ nested environment variables, command-line overrides."""

import pytest
from pydantic import ValidationError

from services.common.settings import DEFAULT_ROUTER_ENDPOINT, Settings, load_settings


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    import os

    for name in list(os.environ):
        if name.startswith("LUNAA__"):
            monkeypatch.delenv(name)


def test_defaults():
    s = Settings()
    assert s.zenoh.mode == "client" and s.zenoh.connect == [DEFAULT_ROUTER_ENDPOINT]
    assert s.zenoh.multicast_scouting is False
    assert s.robot_sim.sim == "pybullet" and s.cue_fusion.pool == "lop"
    assert s.instance and "/" not in s.instance


def test_nested_environment(monkeypatch):
    monkeypatch.setenv("LUNAA__ZENOH__MODE", "peer")
    monkeypatch.setenv("LUNAA__ZENOH__CONNECT", '["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]')
    monkeypatch.setenv("LUNAA__ZENOH__MULTICAST_SCOUTING", "true")
    monkeypatch.setenv("LUNAA__ROBOT_SIM__SIM", "logic")
    monkeypatch.setenv("LUNAA__CUE_FUSION__RT_MAX_MS", "4200")
    monkeypatch.setenv("LUNAA__PROTOCOL_DIR", "/labs/protocols")
    s = Settings()
    assert s.zenoh.mode == "peer"
    assert s.zenoh.connect == ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]
    assert s.zenoh.multicast_scouting is True
    assert s.robot_sim.sim == "logic" and s.cue_fusion.rt_max_ms == 4200
    assert str(s.protocol_dir) == "/labs/protocols"
    monkeypatch.setenv("LUNAA__ZENOH__CONNECT", "tcp/10.0.0.7:7447, tcp/10.0.0.8:7447")
    assert Settings().zenoh.connect == ["tcp/10.0.0.7:7447", "tcp/10.0.0.8:7447"]


def test_cli_overrides_merge_with_environment(monkeypatch):
    monkeypatch.setenv("LUNAA__ZENOH__LISTEN", '["tcp/127.0.0.1:9000"]')
    monkeypatch.setenv("LUNAA__ROBOT_SIM__CAMERA", "false")
    s = load_settings(connect="tcp/127.0.0.1:7448,tcp/127.0.0.1:7449", mode="peer",
                      robot_sim={"sim": "logic"})
    assert s.zenoh.connect == ["tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]
    assert s.zenoh.listen == ["tcp/127.0.0.1:9000"] and s.zenoh.mode == "peer"
    assert s.robot_sim.sim == "logic" and s.robot_sim.camera is False
    assert load_settings().zenoh.connect == [DEFAULT_ROUTER_ENDPOINT]


def test_bad_values_name_the_field(monkeypatch):
    monkeypatch.setenv("LUNAA__ZENOH__MODE", "satellite")
    with pytest.raises(ValidationError, match="zenoh.mode"):
        Settings()
    monkeypatch.delenv("LUNAA__ZENOH__MODE")
    with pytest.raises(ValidationError, match="robot_sim.sim"):
        load_settings(robot_sim={"sim": "unreal"})


def test_cue_fusion_settings_are_the_cue_thresholds_declared_once():
    from services.common.cue_thresholds import CueThresholds
    from services.common.settings import CueFusionSettings
    from services.cue_fusion import fusion

    assert fusion.CueThresholds is CueThresholds  # the cue maths uses the same model
    s = CueFusionSettings()
    assert s.thresholds() == CueThresholds()
    for name, field in CueThresholds.model_fields.items():
        assert CueFusionSettings.model_fields[name].default == field.default, name
    s = load_settings(cue_fusion={"rt_max_ms": 4200, "pool": "iop", "min_frames": 3}).cue_fusion
    assert s.thresholds() == CueThresholds(rt_max_ms=4200, pool="iop", min_frames=3)
    with pytest.raises(ValidationError, match="rt_max_ms .* is below rt_min_ms"):
        CueFusionSettings(rt_min_ms=2000, rt_max_ms=1000)


def test_the_learner_session_default_wait_is_the_settings_one():
    from services.common.settings import LearnerSettings
    from services.learner.session import SessionRules

    assert SessionRules().certainty_wait_ms == LearnerSettings().certainty_wait_ms == 250.0


def test_the_contract_layer_imports_no_service():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    modules = sorted(p.stem for p in (root / "services" / "common").glob("*.py")
                     if p.stem != "__init__")
    code = ("import sys\n"
            + "".join(f"import services.common.{m}\n" for m in modules)
            + "print(sorted({n.split('.')[1] for n in sys.modules if n.startswith('services.')"
              " and n.count('.') >= 1}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=root, check=True).stdout
    assert out.strip() == "['common']", out
