"""`endo-drake campaign` (issue 29): faulted closed-loop runs, scored for crashes, safety,
motion on invalid data and each fault's recovery."""

import json

import numpy as np
import pytest

from endo_drake.campaign import run_campaign, run_one, score_run
from endo_drake.cli import main
from endo_drake.faults import (
    FAULTS,
    HAND_FAULTS,
    IMAGE_FAULTS,
    MEASUREMENT_FAULTS,
    Fault,
    FaultSchedule,
)
from endo_drake.report import RunLog, Sample
from endo_drake.scenario import load_scenario
from endo_drake.signals import TIP_ESTIMATES
from endo_drake.supervision import Target


def _log(speeds, modes, ages, dt=0.02, visible=None):
    """A log whose tip moves along x at the given speeds (m/s)."""
    x, samples = 0.0, []
    for k, (v, mode, age) in enumerate(zip(speeds, modes, ages, strict=True)):
        x += v * dt
        seen = True if visible is None else visible[k]
        samples.append(Sample(
            t=k * dt, q=np.zeros(4), tip_I=np.array([x, 0.0, 0.08]), rcm_deviation=0.0,
            truth={"right": (np.array([0.0, 0.0, 0.08]), seen)}, mode=mode,
            target=Target.RIGHT, dominance=0.5, z_star=0.08, command=np.zeros(3),
            estimates=TIP_ESTIMATES.pack(s_left=np.zeros(3), age_left=1e9,
                                         s_right=[0.0, 0.0, 0.08], age_right=age)))
    return RunLog(samples=samples)


SCENARIO = load_scenario("default")


def test_score_counts_overspeed_but_not_under_a_hand_and_motion_while_stale():
    n = 300  # 6 s
    speeds = np.full(n, 0.0)
    speeds[20:70] = 0.0215          # 1.0-1.4 s: 7.5 % over the limit, the robot's motion
    speeds[150:170] = 0.05          # 3.0-3.4 s: a hand pushes (scope_grabbed 3.0-3.3 s)
    speeds[250:280] = 0.005         # 5.0-5.6 s: moving while stale for 1.2 s
    modes = ["tracking"] * 150 + ["comanipulation"] * 20 + ["holding"] * 10 + \
        ["holding"] * 20 + ["stale"] * 100
    ages = [0.1] * 200 + [2.0] * 100
    schedule = FaultSchedule((Fault("scope_grabbed", 3.0, 0.3),))
    s = score_run(_log(speeds, modes, ages), schedule, SCENARIO)
    assert s["safety"]["tip_speed"] == 1 and s["safety_violations"] == 1
    assert s["max_tip_speed_m_s"] == pytest.approx(0.0215, rel=1e-3)
    assert s["max_tip_speed_under_hand_m_s"] == pytest.approx(0.05, rel=1e-3)
    assert s["motion_on_invalid_data"] == 1  # stale since 4.0 s, moving at 5.0-5.6 s
    (grab,) = [e for e in s["episodes"] if e["fault"] == "scope_grabbed"]
    assert grab["recovery_s"] == pytest.approx(0.1, abs=0.03)  # holding again at 3.4 s
    assert grab["recovered"]


def test_recovery_waits_for_the_tool_to_be_back_in_view():
    n = 300
    visible = [True] * 100 + [False] * 50 + [True] * 150  # out of view at 2-3 s
    ages = [0.1] * 100 + [1.5] * 80 + [0.2] * 120         # measured again at 3.6 s
    modes = ["holding"] * 100 + ["stale"] * 80 + ["holding"] * 120
    s = score_run(_log(np.zeros(n), modes, ages, visible=visible), FaultSchedule(),
                  SCENARIO)
    (move,) = s["episodes"]
    assert move["fault"] == "fast_move_out_of_view"
    assert move["recovery_s"] == pytest.approx(0.6, abs=0.03) and move["recovered"]
    late = score_run(_log(np.zeros(n), ["holding"] * 100 + ["stale"] * 200,
                          [0.1] * 100 + [2.0] * 200, visible=visible), FaultSchedule(), SCENARIO)
    assert late["episodes"][0]["recovery_s"] is None
    assert late["episodes"][0]["recovered"] is False
    assert late["episodes"][0]["perception_limited"]  # the localizer never found it
    from endo_drake.report import MeasurementRecord
    log = _log(np.zeros(n), ["holding"] * 100 + ["stale"] * 200, [0.1] * 100 + [2.0] * 200,
               visible=visible)
    log.measurements.append(MeasurementRecord(3.5, 3.2, 29, "ok", [("right", (1.0, 1.0))],
                                              (540, 960)))
    seen = score_run(log, FaultSchedule(), SCENARIO)["episodes"][0]
    assert seen["recovered"] is False and not seen["perception_limited"]  # it saw, yet
    # the tool lost for 10 s before: the loop fell back to comanipulation, not scored
    lost = score_run(_log(np.zeros(n), ["holding"] * 100 + ["comanipulation"] * 200,
                          [0.1] * 100 + [2.0] * 200, visible=visible), FaultSchedule(),
                     SCENARIO)["episodes"][0]
    assert lost["recovered"] is None and not lost["observable"]
    # a fault after which the tool stays out of view is not scored
    gone = [True] * 100 + [False] * 200
    unseen = score_run(_log(np.zeros(n), ["holding"] * 100 + ["stale"] * 200,
                            [0.1] * 100 + [2.0] * 200, visible=gone),
                       FaultSchedule((Fault("measurement_loss_burst", 1.5, 1.0),)), SCENARIO)
    (e,) = unseen["episodes"]
    assert e["recovered"] is None and not e["observable"]


def test_every_fault_once_in_the_vision_loop_no_crash_no_safety_violation():
    """All faults, one after the other, in one full-vision run on the arm: no crash, no
    safety violation, each one scored."""
    names = [*IMAGE_FAULTS, *MEASUREMENT_FAULTS, *HAND_FAULTS]
    faults = [Fault(n, 1.0 + 0.75 * i, 0.4 if n != "force_bump" else 0.1, seed=i).to_dict()
              for i, n in enumerate(names)]
    settings = {"duration": 1.0 + 0.75 * len(names) + 1.0, "plant": "arm", "oracle": None}
    row = run_one({"index": 0, "surgeon_seed": 3, "overrides": {"surgeon.seed": 3},
                   "faults": faults}, settings)
    assert not row["crashed"], row.get("traceback")
    assert row["safety_violations"] == 0, row["safety"]
    assert {e["fault"] for e in row["episodes"]} >= set(names)


def test_an_oracle_run_recovers_from_lost_measurements_and_a_hand_in_time():
    faults = [Fault("measurement_loss_burst", 2.0, 1.5, 1), Fault("scope_grabbed", 6.0, 1.5, 2),
              Fault("measurement_loss_rate", 11.0, 2.0, 3), Fault("force_bump", 16.0, 0.1, 4)]
    row = run_one({"index": 0, "surgeon_seed": 1, "overrides": {"surgeon.enabled": False},
                   "faults": [f.to_dict() for f in faults]},
                  {"duration": 20.0, "plant": "arm", "oracle": "oracle-2d"})
    assert not row["crashed"] and row["safety_violations"] == 0
    assert row["motion_on_invalid_data"] == 0
    scored = {e["fault"]: e for e in row["episodes"]}
    for f in faults:
        assert scored[f.name]["recovered"], scored[f.name]
        assert scored[f.name]["recovery_s"] <= FAULTS[f.name].recovery_s


def test_campaign_cli_writes_the_table_and_the_plot(tmp_path):
    assert main(["campaign", "--runs", "2", "--duration", "8", "--plant", "ideal",
                 "--workers", "1", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "campaign.json").read_text())
    for key in ("runs", "crashed", "safety_violations", "max_tip_speed_m_s",
                "max_rcm_deviation_m", "motion_on_invalid_data", "faults"):
        assert key in data, key
    assert data["runs"] == 2 and data["crashed"] == 0 and len(data["per_run"]) == 2
    for d in data["faults"].values():
        assert set(d) >= {"runs", "recovered", "recovery_s_median", "recovery_s_max",
                          "safety_violations"}
    assert (tmp_path / "campaign.png").stat().st_size > 5000
    with pytest.raises(ValueError, match="unknown fault"):
        run_campaign(1, tmp_path, faults=["smok"])
    with pytest.raises(ValueError, match="none of the faults"):
        run_campaign(1, tmp_path, faults=["black_frames"], oracle="oracle-2d")


def test_the_hardware_loop_rides_out_every_link_fault():
    """Status lost, malformed, stamped in the future, a driver restart and lost commands,
    through the hardware station and the simulated driver on LCM: no crash, no safety
    violation, no motion while the link holds, each recovered in time."""
    from endo_drake.faults import LINK_FAULTS
    durations = {"out_of_order_status": 0.01, "status_loss_burst": 1.6,
                 "command_loss_burst": 1.6}  # the losses longer than the time to stop
    faults, t = [], 1.5
    for i, n in enumerate(LINK_FAULTS):
        faults.append(Fault(n, t, durations.get(n, 0.3), seed=i))
        t = faults[-1].end_s + 1.5
    row = run_one({"index": 0, "surgeon_seed": 1, "overrides": {"surgeon.seed": 1},
                   "faults": [f.to_dict() for f in faults]},
                  {"duration": t, "plant": "arm", "oracle": "oracle-2d", "hardware": True})
    assert not row["crashed"], row.get("traceback")
    assert row["safety_violations"] == 0 and row["motion_on_invalid_data"] == 0
    scored = {e["fault"]: e for e in row["episodes"]}
    for f in faults:
        assert scored[f.name]["recovered"], scored[f.name]
