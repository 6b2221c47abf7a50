import pytest
from pydantic import ValidationError

from asmq.config import ConfigError, RunConfig, UAVSpec, build_config


def test_paper_defaults_are_derived_from_the_uav_figures():
    uav = UAVSpec()
    assert uav.move_length_m == 120.0
    assert uav.spray_area_m2 == 500.0
    assert uav.battery_actions == 180
    assert uav.reserve_actions == 8
    cfg = build_config("paper")
    assert cfg.farm.tasks == 80 and cfg.env.max_steps == 6000 and cfg.episodes == 10000
    assert cfg.learner.exploit == 0.9 and cfg.learner.alpha == 0.1


def test_derived_numbers_follow_the_figures():
    assert UAVSpec(flight_speed_m_s=6.0).move_length_m == 60.0
    assert UAVSpec(endurance_min=20.0).battery_actions == 120
    assert UAVSpec(return_reserve_s=61.0).reserve_actions == 7


def test_small_preset_and_overrides():
    cfg = build_config("small", overrides={"learner.algo": "q", "farm.tasks": 4})
    assert cfg.farm.tasks == 4 and cfg.learner.algo == "q" and cfg.env.max_steps == 2000


@pytest.mark.parametrize(
    "suffix, text",
    [
        (".yaml", "learner:\n  algo: asm-bootstrap\n  alpha: 0.25\nepisodes: 7\n"),
        (".toml", "episodes = 7\n[learner]\nalgo = 'asm-bootstrap'\nalpha = 0.25\n"),
    ],
)
def test_config_files(tmp_path, suffix, text):
    path = tmp_path / f"run{suffix}"
    path.write_text(text)
    cfg = build_config("small", path, {"seed": 3})
    assert (cfg.learner.algo, cfg.learner.alpha, cfg.episodes, cfg.seed) == (
        "asm-bootstrap",
        0.25,
        7,
        3,
    )


@pytest.mark.parametrize(
    "overrides, needle",
    [
        ({"learner.alpha": 2}, "learner.alpha"),
        ({"learner.algo": "sarsa"}, "learner.algo"),
        ({"farm.tasks": 0}, "farm.tasks"),
        ({"farm.colour": "green"}, "farm.colour"),
        ({"farm.area_min_m2": 900}, "area_min_m2 must not exceed"),
        ({"uav.endurance_min": 1.0}, "reserve"),
        ({"farm.distance_max_m": 20000.0}, "usable"),
        ({"farm.tasks": 5000}, "position index"),
    ],
)
def test_bad_fields_give_one_line_naming_the_field(overrides, needle):
    with pytest.raises(ConfigError) as err:
        build_config("small", overrides=overrides)
    message = str(err.value)
    assert needle in message and "\n" not in message and message.startswith("invalid config")


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        build_config("paper", tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("learner: [unclosed\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        build_config("paper", bad)
    other = tmp_path / "run.ini"
    other.write_text("x=1")
    with pytest.raises(ConfigError, match="must end in"):
        build_config("paper", other)
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config("huge")


def test_configs_are_frozen_and_round_trip():
    cfg = build_config("small")
    assert RunConfig.model_validate(cfg.model_dump()) == cfg
    with pytest.raises(ValidationError):
        cfg.episodes = 3


def test_exploit_schedule_rises_linearly_over_the_ramp_then_stays():
    learner = build_config("paper", overrides={"learner.exploit_start": 0.0,
                                               "learner.exploit_ramp": 4400}).learner
    assert learner.exploit_at(0) == 0.0
    assert learner.exploit_at(2200) == pytest.approx(0.45)
    assert learner.exploit_at(4399) == pytest.approx(0.9 * 4399 / 4400)
    assert learner.exploit_at(4400) == learner.exploit_at(10**6) == 0.9
    # no ramp: the constant exploit, whatever the start says; no start: the exploit
    assert build_config("paper", overrides={"learner.exploit_start": 0.2}).learner.exploit_at(0) \
        == 0.9
    plain = build_config("paper", overrides={"learner.exploit": 0.7}).learner
    assert plain.exploit_start == 0.7 and plain.exploit_ramp == 0 and plain.exploit_at(0) == 0.7


@pytest.mark.parametrize("pair, needle", [
    ("learner.exploit_ramp=-1", "learner.exploit_ramp"),
    ("learner.exploit_start=1.5", "learner.exploit_start"),
    ("learner.exploit_ramp=many", "learner.exploit_ramp"),
])
def test_a_bad_schedule_is_one_line_and_exit_2(tmp_path, pair, needle):
    from tests.conftest import cli

    proc = cli("train", "--preset", "small", "--set", pair, cwd=tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
