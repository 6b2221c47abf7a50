import pytest
from pydantic import ValidationError

from asmq.config import ConfigError, RunConfig, UAVSpec, build_config, describe_schedule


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


def test_a_piecewise_schedule_steps_and_interpolates_and_sets_its_ends():
    """The literal reading (ε = 0.9 random, then 0.1) as a schedule: exploit 0.1 up to
    episode 2,749, 0.9 from 2,750; a linear segment after a step; exploit_start and exploit
    are the schedule's ends, and the config survives its own JSON (a checkpoint's)."""
    literal = build_config("paper", overrides={
        "learner.exploit_schedule": [[0, 0.1], [2750, 0.9, "step"]]}).learner
    assert [literal.exploit_at(e) for e in (-1, 0, 2749, 2750, 10**6)] == [0.1, 0.1, 0.1, 0.9, 0.9]
    assert (literal.exploit_start, literal.exploit, literal.exploit_ramp) == (0.1, 0.9, 0)
    mixed = build_config("paper", overrides={"learner.exploit_schedule": [
        [0, 0.0], [100, 0.5], [200, 0.5, "step"], [300, 1.0, "step"], [400, 0.8]]}).learner
    assert [mixed.exploit_at(e) for e in (0, 50, 100, 250, 299, 300, 350, 400, 500)] == [
        0.0, 0.25, 0.5, 0.5, 0.5, 1.0, 0.9, 0.8, 0.8]
    assert mixed.exploit == 0.8 and mixed.exploit_start == 0.0
    one = build_config("paper", overrides={"learner.exploit_schedule": [[0, 0.7]]}).learner
    assert one.exploit_at(0) == one.exploit_at(10**6) == one.exploit == 0.7
    for learner in (literal, mixed, one):
        again = RunConfig.model_validate_json(RunConfig(learner=learner).model_dump_json())
        assert again.learner == learner and again.learner.exploit_points() == \
            learner.exploit_points()
    # the ends may be written out, if they agree
    assert build_config("paper", overrides={
        "learner.exploit_schedule": [[0, 0.1], [2750, 0.9, "step"]], "learner.exploit": 0.9,
        "learner.exploit_start": 0.1}).learner == literal


def test_a_schedule_reads_from_toml_tables_and_lists(tmp_path):
    path = tmp_path / "literal.toml"
    path.write_text('[learner]\nalgo = "asm-bootstrap"\nexploit_schedule = [\n'
                    '  [0, 0.1],\n  { episode = 2750, exploit = 0.9, segment = "step" },\n]\n')
    learner = build_config("paper", file=path).learner
    assert learner.exploit_points() == ((0, 0.1, "linear"), (2750, 0.9, "step"))
    assert describe_schedule(learner.exploit_points()) == "exploit 0.1, 0.9 from 2,750"
    ramp = build_config("paper", overrides={"learner.exploit_start": 0,
                                            "learner.exploit_ramp": 5300}).learner
    assert describe_schedule(ramp.exploit_points()) == "exploit 0 -> 0.9 over 5,300 episodes"


@pytest.mark.parametrize("pair, needle", [
    ("learner.exploit_ramp=-1", "learner.exploit_ramp"),
    ("learner.exploit_start=1.5", "learner.exploit_start"),
    ("learner.exploit_ramp=many", "learner.exploit_ramp"),
    ("learner.exploit_schedule=[[1, 0.1]]", "the first point must be at episode 0"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 0.5], [50, 0.9]]", "must rise strictly"),
    ("learner.exploit_schedule=[[0, 0.1], [40, 0.5], [20, 0.9]]", "must rise strictly"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 1.5, step]]",
     "learner.exploit_schedule.1.exploit: Input should be less than or equal to 1"),
    ("learner.exploit_schedule=[[0, -0.1]]", "learner.exploit_schedule.0.exploit"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 0.9, curve]]", "'linear' or 'step'"),
    ("learner.exploit_schedule=[[0]]", "a point is [episode, exploit]"),
    ("learner.exploit_schedule=[]", "at least one point"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 0.9, step]]&learner.exploit_ramp=10",
     "exploit_schedule replaces exploit_ramp"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 0.9, step]]&learner.exploit_start=0",
     "not the schedule's first exploit"),
    ("learner.exploit_schedule=[[0, 0.1], [50, 0.9, step]]&learner.exploit=0.5",
     "not the schedule's last exploit"),
])
def test_a_bad_schedule_is_one_line_and_exit_2(tmp_path, pair, needle):
    from tests.conftest import cli

    sets = [a for one in pair.split("&") for a in ("--set", one)]
    proc = cli("train", "--preset", "small", *sets, cwd=tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr


def test_the_literal_epsilon_example_is_a_step_at_2750():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "paper_literal_epsilon.toml"
    learner = build_config("paper", file=path, overrides={"learner.algo": "asm-bootstrap"}).learner
    assert [learner.exploit_at(e) for e in (0, 2749, 2750, 9999)] == [0.1, 0.1, 0.9, 0.9]
    assert 1 - learner.exploit_at(0) == pytest.approx(0.9)  # ε, the random share, of §5.3
