"""The delay/stiffness analysis: the linearized loop against a known case, the delay's states,
the prediction against simulation, and the study's contract."""

import dataclasses
import json

import numpy as np
import pytest

from endo_drake.cli import main
from endo_drake.scenario import load_scenario
from endo_drake.stability import (
    AnalysisModel,
    LoopPoint,
    MakeAnalysisLoop,
    delay_steps,
    linearize,
    max_stable_gain,
    spectral_radius,
    step_response,
)


@pytest.fixture(scope="module")
def model():
    return AnalysisModel.from_scenario(load_scenario("default"))


def test_ideal_plant_pbvs_without_delay_has_the_analytic_eigenvalues(model):
    # x[k+1] = x[k] + T lambda (x_goal - x[k]), the velocity state follows the command:
    # eigenvalues 1 - lambda T (x3) and 0 (x3).
    for gain, rate in ((1.0, 9.0), (4.0, 30.0)):
        point = LoopPoint(delay_s=0.0, rate_hz=rate, gain_per_s=gain, method="pbvs",
                          plant="ideal", estimator="none")
        eig = np.sort(np.abs(np.linalg.eigvals(linearize(*MakeAnalysisLoop(model, point)))))
        assert np.allclose(eig, [0, 0, 0] + [1 - gain / rate] * 3, atol=1e-6)


def test_the_delay_adds_its_states(model):
    base = LoopPoint(delay_s=1 / 9, plant="ideal", estimator="none")  # no delay line
    assert delay_steps(base.delay_s, base.rate_hz) == 0
    n0 = linearize(*MakeAnalysisLoop(model, base)).shape[0]
    for delay in (0.34, 0.6):
        steps = delay_steps(delay, 9.0)
        A = linearize(*MakeAnalysisLoop(model, dataclasses.replace(base, delay_s=delay)))
        # Drake's DiscreteTimeDelay keeps steps + 1 samples of the 3-vector z.
        assert A.shape[0] - n0 == 3 * (steps + 1)
    assert delay_steps(0.34, 9.0) == 2 and delay_steps(1 / 60, 60.0) == 0


def test_stability_prediction_agrees_with_simulation(model):
    point = LoopPoint()  # the paper's: 340 ms, 9 Hz, 0.3 N/mm, EKF, 3D IBVS, no speed limit
    g = max_stable_gain(model, point)
    assert 1.0 < g < 10.0
    for factor, stable in ((0.7, True), (1.4, False)):
        p = dataclasses.replace(point, gain_per_s=factor * g)
        rho = spectral_radius(linearize(*MakeAnalysisLoop(model, p)))
        assert (rho < 1.0) is stable
        r = step_response(model, p, offset_m=(0.002, 0.0, 0.0), duration=25.0)
        err = np.asarray(r["error_m"])
        if stable:
            assert r["converged"] and err[-1] < 0.05 * err[0]
        else:  # oscillates with a growing amplitude
            assert not r["converged"] and err[len(err) // 2:].max() > err[0]


def test_a_step_that_puts_the_point_behind_the_camera_is_a_divergence(model, monkeypatch):
    # A step of 7 cm towards the lens puts the target 1 cm in front of it; the EKF's estimate
    # jumps behind the camera and the servo refuses it (PointBehindCameraError): the
    # response reports a divergence instead of raising.
    q = LoopPoint(gain_per_s=3.0)
    r = step_response(model, q, offset_m=(0.0, 0.0, -0.07), duration=25.0)
    assert r["diverged"] and not r["converged"]
    assert r["t"][-1] < 25.0  # stopped when it diverged
    # any other error of the servo is a fault, not a divergence: it propagates
    import endo_drake.stability as stability

    def broken(*args, **kwargs):
        raise ValueError("a bug in the servo law")
    monkeypatch.setattr(stability, "servo_command", broken)
    with pytest.raises(ValueError, match="a bug in the servo law"):
        step_response(model, q, offset_m=(0.002, 0.0, 0.0), duration=1.0)


def test_fixture_plant_is_slower_than_the_ideal_one(model):
    soft = LoopPoint(stiffness_n_per_mm=0.05)
    ideal = dataclasses.replace(soft, plant="ideal")
    assert max_stable_gain(model, soft) <= max_stable_gain(model, ideal) * 1.02


def test_stability_study_writes_the_contract(tmp_path):
    out = tmp_path / "s.json"
    assert main(["analyze", "stability", "--quick", "--out", str(tmp_path),
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    op = data["operating_point"]
    assert set(op) == {"delay_s", "rate_hz", "stiffness_n_per_mm", "gain", "spectral_radius",
                       "stable"}
    assert op["stable"] is (op["spectral_radius"] < 1.0)
    points = {(round(r["delay_s"], 4), r["rate_hz"], r["stiffness_n_per_mm"])
              for r in data["max_stable_gain"]}
    assert (0.34, 9.0, 0.3) in points and (round(1 / 60, 4), 60.0, 0.3) in points
    assert all(set(r) == {"delay_s", "rate_hz", "stiffness_n_per_mm", "gain"}
               for r in data["max_stable_gain"])
    for name in ("stability_region.png", "step_responses.png", "stability.md"):
        assert (tmp_path / name).stat().st_size > 100


def test_autodiff_apply_chains_a_float_function():
    from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

    from endo_drake.systems.analysis_loop import autodiff_apply
    x = np.array([0.3, -1.2])
    y = autodiff_apply(lambda v: np.array([np.sin(v[0]) * v[1], v[1] ** 2]),
                       InitializeAutoDiff(x)[:, 0])
    J = ExtractGradient(y)
    assert np.allclose(J, [[np.cos(0.3) * -1.2, np.sin(0.3)], [0.0, -2.4]], atol=1e-6)
    assert np.allclose(autodiff_apply(np.cos, x), np.cos(x))


def test_delay_compensation_raises_the_stable_gain_and_simulation_agrees():
    """estimation.compensate_delay in the analysis: the EKF corrects the state of the
    capture and carries it to now through the camera inputs of the delay line's periods
    (none at one period of latency: then it is the same filter). At the paper's operating
    point the largest stable gain rises (measured: 3.0 -> 4.0 1/s), and the linearization's
    verdict is what the simulated step response does."""
    plain = AnalysisModel.from_scenario(load_scenario("default"))
    compensated = AnalysisModel.from_scenario(load_scenario(
        "default", overrides={"estimation.compensate_delay": True}))
    point = LoopPoint()
    d, p = MakeAnalysisLoop(compensated, point)
    assert type(p["estimator"]).__name__.startswith("DelayCompensatedEKF")
    ctx = d.CreateDefaultContext()  # at the equilibrium the estimate is the goal
    est = p["estimator"].GetOutputPort("estimate").Eval(
        p["estimator"].GetMyContextFromRoot(ctx))
    assert np.allclose(est, np.concatenate([plain.s_star, np.zeros(3)]))
    g_plain, g = max_stable_gain(plain, point), max_stable_gain(compensated, point)
    assert g > 1.2 * g_plain
    one_period = LoopPoint(delay_s=1 / 9)  # no delay line: the same loop
    np.testing.assert_allclose(linearize(*MakeAnalysisLoop(compensated, one_period)),
                               linearize(*MakeAnalysisLoop(plain, one_period)), atol=1e-9)
    for factor, stable in ((0.7, True), (1.4, False)):
        q = dataclasses.replace(point, gain_per_s=factor * g)
        assert (spectral_radius(linearize(*MakeAnalysisLoop(compensated, q))) < 1.0) is stable
        r = step_response(compensated, q, offset_m=(0.002, 0.0, 0.0), duration=25.0)
        err = np.asarray(r["error_m"])
        if stable:
            assert r["converged"] and err[-1] < 0.05 * err[0]
        else:
            assert not r["converged"] and err[len(err) // 2:].max() > err[0]
