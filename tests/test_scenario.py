"""Scenario files: the paper's defaults, round trips, and errors that name the field."""

import dataclasses

import numpy as np
import pytest

from endo_drake.scenario import (
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    available_scenarios,
    load_scenario,
    parse_override,
    scenario_to_yaml,
)


def test_default_file_holds_the_dataclass_defaults_and_the_papers_numbers():
    s = load_scenario("default")
    assert s == Scenario()
    assert s.endoscope.oblique_angle_deg == 30.0
    assert s.endoscope.stereo_baseline_mm == 1.6 and s.endoscope.shaft_diameter_mm == 4.0
    assert (s.camera.width_px, s.camera.height_px, s.camera.frame_rate_hz) == (1920, 1080, 60.0)
    assert s.camera.localization_size_px == 256 and s.robot.peak_force_n == 35.0
    assert s.measurement.delay_s == 0.34 and s.measurement.rate_hz == 9.0
    assert s.servo.method == "hybrid" and s.servo.blend == (0.6, 0.3)
    np.testing.assert_array_equal(s.servo.s_star, [0.0, 0.0, 0.08])
    assert s.servo.tip_speed_limit_m_per_s == 0.02 and s.fixture.stiffness_n_per_mm == 0.3
    assert (s.hysteresis.image_target_fraction, s.hysteresis.image_transition_fraction) == (0.4,
                                                                                          0.2)
    assert (s.hysteresis.depth_zone_a_half_width_m, s.hysteresis.depth_violation_m) == (0.03, 0.05)
    assert s.estimation.max_gap_s == 1.0 and s.supervision.instruments_lost_timeout_s == 10.0
    model = s.endoscope.model()
    assert np.isclose(model.oblique_angle, np.deg2rad(30.0))


def test_round_trip_through_yaml(tmp_path):
    s = load_scenario("default", overrides={"servo.method": "pbvs",
                                            "endoscope.camera_offset_m": [0.0, 0.001, 0.002]})
    path = tmp_path / "mine.yaml"
    path.write_text(scenario_to_yaml(s))
    assert load_scenario(path) == s
    assert load_scenario(str(path)) == s


def test_every_shipped_scenario_loads():
    assert "default" in available_scenarios()
    for name in available_scenarios():
        assert isinstance(load_scenario(name), Scenario)
        assert (SCENARIO_DIR / f"{name}.yaml").is_file()


def test_partial_file_keeps_defaults(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text("name: fast\nmeasurement:\n  rate_hz: 30\n  delay_s: 5.0e-2\n")
    s = load_scenario(path)
    assert s.name == "fast" and s.measurement.rate_hz == 30.0 and s.measurement.delay_s == 0.05
    assert s.servo == Scenario().servo


@pytest.mark.parametrize(("text", "field", "problem"), [
    ("servo:\n  gian: 2.0\n", "servo.gian", "unknown field"),
    ("sevro:\n  gain_per_s: 2.0\n", "sevro", "unknown field"),
    ("servo:\n  gain_per_s: fast\n", "servo.gain_per_s", "expected a number"),
    ("servo:\n  gain_per_s: -1.0\n", "servo.gain_per_s", "out of range"),
    ("servo:\n  gain_per_s: .nan\n", "servo.gain_per_s", "must be finite"),
    ("servo:\n  method: magic\n", "servo.method", "not one of"),
    ("servo: 3\n", "servo", "expected a mapping"),
    ("camera:\n  width_px: 19.5\n", "camera.width_px", "expected an integer"),
    ("station:\n  render_cameras: 1\n", "station.render_cameras", "true or false"),
    ("endoscope:\n  camera_offset_m: [0, 0]\n", "endoscope.camera_offset_m", "expected 3"),
    ("endoscope:\n  camera_offset_m: [0, x, 0]\n", "endoscope.camera_offset_m[1]", "number"),
    ("endoscope:\n  camera_offset_m: [0, 0, 5.0]\n", "endoscope.camera_offset_m[2]", "range"),
    ("servo:\n  blend_start: 0.2\n", "servo.blend_start", "greater than"),
    ("hysteresis:\n  image_target_fraction: 0.9\n", "hysteresis", "must not exceed 1"),
    ("hysteresis:\n  depth_violation_m: 0.01\n", "hysteresis.depth_violation_m", "must be >="),
    ("hysteresis:\n  depth_target_m: 0.03\n", "hysteresis.depth_target_m",
     "renamed hysteresis.depth_zone_a_half_width_m"),
    ("camera:\n  content_crop_px: 495\n", "camera.content_crop_px", "removed"),
    ("robot:\n  continuous_force_n: 10\n", "robot.continuous_force_n", "removed"),
    ("servo: [1, 2\n", "", "not valid YAML"),
])
def test_bad_files_name_the_file_and_the_field(tmp_path, text, field, problem):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and field in message and problem in message


def test_overrides_apply_after_the_file_and_are_checked():
    s = load_scenario("default", overrides={"servo.gain_per_s": 2, "measurement.rate_hz": "30"})
    assert s.servo.gain_per_s == 2.0 and s.measurement.rate_hz == 30.0
    with pytest.raises(ScenarioError, match=r"\(overrides\): servo\.gian: unknown field"):
        load_scenario("default", overrides={"servo.gian": 2})
    with pytest.raises(ScenarioError, match=r"servo\.tip_speed_limit_m_per_s: .*out of range"):
        load_scenario("default", overrides={"servo.tip_speed_limit_m_per_s": 0.0})
    with pytest.raises(ScenarioError, match="empty field name"):
        load_scenario("default", overrides={"servo..gain_per_s": 2})


def test_unknown_scenario_name_lists_the_shipped_ones():
    with pytest.raises(ScenarioError, match=r"no such scenario.*default"):
        load_scenario("does-not-exist")


def test_parse_override_reads_values_as_yaml():
    assert parse_override("servo.gain_per_s=2.5") == ("servo.gain_per_s", 2.5)
    assert parse_override("endoscope.camera_offset_m=[0, 0, 0.01]") == (
        "endoscope.camera_offset_m", [0, 0, 0.01])
    assert parse_override("servo.method=pbvs") == ("servo.method", "pbvs")
    with pytest.raises(ScenarioError, match=r"expected dotted\.key=value"):
        parse_override("servo.gain_per_s")


def test_every_field_has_a_default():
    def walk(cls):
        for f in dataclasses.fields(cls):
            assert f.default is not dataclasses.MISSING or f.default_factory is not \
                dataclasses.MISSING, f"{cls.__name__}.{f.name}"
    walk(Scenario)


def test_scenario_configures_the_supervisor_and_the_ekf():
    from endo_drake.supervision import Target
    s = load_scenario("default", overrides={"supervision.initial_target": "between",
                                            "servo.depth_target_m": 0.06})
    cfg = s.supervisor_config()
    assert cfg.target is Target.BETWEEN and cfg.z_star_m == 0.06
    assert np.isclose(cfg.image_radius, np.tan(np.deg2rad(60.0)))
    assert (cfg.max_gap_s, cfg.lost_timeout_s) == (1.0, 10.0)
    assert (cfg.image_target_fraction, cfg.depth_violation_m) == (0.4, 0.05)
    noise = s.estimation.noise()
    assert noise.disparity_px == s.estimation.disparity_noise_px


@pytest.mark.parametrize(("overrides", "field"), [
    ({"servo.depth_target_m": 0.5}, "servo.depth_target_m"),
    ({"estimation.max_gap_s": 20.0}, "estimation.max_gap_s"),
    ({"supervision.release_force_n": 5.0}, "supervision.release_force_n"),
    ({"supervision.initial_target": "middle"}, "supervision.initial_target"),
    ({"supervision.horizon_up_in_incision": [0.0, 0.0, 0.0]},
     "supervision.horizon_up_in_incision"),
])
def test_cross_section_checks_name_the_field(overrides, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        load_scenario("default", overrides=overrides)


@pytest.mark.parametrize("url", [
    "udpm://239.255.76.67:7667?ttl=05",  # ttl 5: leaves the machine
    "udpm://239.255.76.67:7667?ttl=1&x=ttl=0",  # ttl 1, "ttl=0" only inside another value
    "udpm://239.255.76.67:7667?ttl=0&ttl=1",  # two ttls
    "udpm://239.255.76.67:7667",  # no ttl: LCM's default is 0, but say it
    "udpm://239.255.76.67:7667?ttl=0&colour=red",  # an option LCM does not have
    "udpm://10.0.0.5:7667?ttl=0",  # not a multicast group
    "udpm://239.255.76.67:99999?ttl=0",  # no such port
    "udpm://239.255.76.67?ttl=0",  # no port
    "udpmx://239.255.76.67:7667?ttl=0",
    "memq://other",
    "tcpq://127.0.0.1:7700",
])
def test_an_lcm_url_that_could_leave_the_machine_is_refused_when_loaded(url):
    """The URL is parsed, not searched for "ttl=0": a bad one is an error of the scenario
    (`endo-drake scenario show --set hardware.lcm_url=...`), before anything opens it."""
    with pytest.raises(ScenarioError, match=r"hardware\.lcm_url"):
        load_scenario("default", overrides={"hardware.lcm_url": url})


@pytest.mark.parametrize("url", ["memq://", "udpm://239.255.76.67:7667?ttl=0",
                                 "udpm://239.255.76.67:7667?ttl=0&recv_buf_size=2097152"])
def test_lcm_urls_that_stay_on_the_machine_load(url):
    assert load_scenario("default", overrides={"hardware.lcm_url": url}).hardware.lcm_url == url


def test_a_scenario_built_in_code_cannot_open_a_bad_lcm_url():
    from endo_drake.stations.hardware import make_lcm
    s = Scenario()
    s.hardware.lcm_url = "udpm://239.255.76.67:7667?ttl=05"
    with pytest.raises(ValueError, match=r"ttl=05 is not 0"):
        make_lcm(s)
    s.hardware.lcm_url = "memq://"
    assert make_lcm(s) is not None


@pytest.mark.parametrize("text", ["", "# all defaults\n", "\n\n# nothing\n"])
def test_an_empty_or_comment_only_file_means_all_defaults(tmp_path, text):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    assert load_scenario(path) == Scenario()
    assert load_scenario(path, {"servo.gain_per_s": 2.0}).servo.gain_per_s == 2.0


@pytest.mark.parametrize("text, key, lines", [
    ("servo:\n  gain_per_s: 1.0\n  gain_per_s: 3.0\n", "gain_per_s", (3, 2)),
    ("name: a\nservo: {}\nname: b\n", "name", (3, 1)),
])
def test_a_key_given_twice_is_an_error_not_last_wins(tmp_path, text, key, lines):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=rf"s.yaml: line {lines[0]}: key '{key}' is given "
                                            rf"twice \(first on line {lines[1]}\)"):
        load_scenario(path)


def test_the_supervisor_is_configured_from_one_field_each_with_one_default():
    """Every SupervisorConfig field but image_radius (the field of view's) is read from one
    scenario field, whose default is the supervisor's: the two cannot drift apart."""
    import dataclasses

    from endo_drake.scenario import SUPERVISOR_FIELDS
    from endo_drake.supervision import SupervisorConfig
    names = {f.name for f in dataclasses.fields(SupervisorConfig)} - {"image_radius"}
    assert set(SUPERVISOR_FIELDS) == names
    assert Scenario().supervisor_config() == SupervisorConfig()
    s = load_scenario("default", overrides={"hysteresis.zone_c_sigma": 1.5,
                                            "supervision.dominance": 0.25})
    assert (s.supervisor_config().zone_c_sigma, s.supervisor_config().dominance) == (1.5, 0.25)
