"""The paper's comparison of the visual servoing methods (the paper, Fig. "vs_methods").

A 30 deg oblique endoscope with a 120 deg field of view sees a fixed target enter its view
from the side, and each servo law brings the target to s* = (0, 0, z*), for a small and a
large initial depth error. Kinematic simulation (endo_drake.kinematic_sim): no dynamics, no
delay, the scenario's gain and speed limit, an ideal horizon controller.

Writes vs_methods.png (tip trajectories in {i} with the initial and final endoscope poses, and
the target's path in the image), vs_methods_errors.png (errors over time), vs_methods.md (the
table) and vs_methods.json (the same numbers, machine-readable).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from endo_drake.kinematic_sim import Trajectory, convergence_time, path_ratio, simulate_servo
from endo_drake.kinematics import EndoscopeModel
from endo_drake.scenario import Scenario
from endo_drake.servo import METHODS

__all__ = ["Case", "MethodResult", "default_cases", "initial_state", "run_study", "write_outputs"]

#: convergence: ||e_n|| <= IMAGE_TOL and |z - z*| <= DEPTH_TOL_M, for good
IMAGE_TOL = 0.01
DEPTH_TOL_M = 0.001

COLORS = {"ibvs": "tab:red", "ibvs_dc": "tab:orange", "ibvs_3d": "tab:green",
          "pbvs": "tab:blue", "hybrid": "tab:purple"}
LABELS = {"ibvs": "IBVS", "ibvs_dc": "IBVS+DC", "ibvs_3d": "3D IBVS", "pbvs": "PBVS",
          "hybrid": "hybrid PBVS/3D IBVS"}


@dataclasses.dataclass(frozen=True)
class Case:
    """Initial condition: the target seen at `image_radius_fraction` of the field-of-view
    radius, on the image's +x side, at depth z* + depth_error_m; the endoscope at q0."""

    name: str
    depth_error_m: float
    image_radius_fraction: float = 0.85
    q0: tuple[float, float, float, float] = (0.0, 0.0, 0.10, 0.0)


def default_cases() -> list[Case]:
    """The paper's two rows: a small and a large initial depth error."""
    return [Case("small depth error", 0.01), Case("large depth error", 0.06)]


@dataclasses.dataclass
class MethodResult:
    """One method on one case: its trajectory and the table's numbers."""

    case: str
    method: str
    trajectory: Trajectory
    final_image_error: float
    final_depth_error_m: float
    path_ratio: float
    time_to_converge_s: float
    image_time_to_converge_s: float

    def row(self) -> dict[str, float | str]:
        """The JSON row (inf written as None)."""
        def finite(x: float) -> float | None:
            return None if math.isinf(x) else round(x, 6)
        return {"case": self.case, "method": self.method,
                "final_image_error": finite(self.final_image_error),
                "final_depth_error_m": finite(self.final_depth_error_m),
                "path_ratio": finite(self.path_ratio),
                "time_to_converge_s": finite(self.time_to_converge_s),
                "image_time_to_converge_s": finite(self.image_time_to_converge_s)}


def initial_state(case: Case, model: EndoscopeModel, scenario: Scenario
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(q0, p_target_I): the endoscope configuration and the target in {i} for `case`."""
    half_fov = np.deg2rad(scenario.endoscope.field_of_view_deg) / 2.0
    z0 = scenario.servo.depth_target_m + case.depth_error_m
    if z0 <= 0.0:
        raise ValueError(f"case {case.name!r}: initial depth {z0} m is not in front of the camera")
    s0 = np.array([case.image_radius_fraction * np.tan(half_fov) * z0, 0.0, z0])
    q0 = np.asarray(case.q0, dtype=float)
    p_I = (model.camera_pose(q0) @ np.append(s0, 1.0))[:3]
    return q0, p_I


def run_study(scenario: Scenario, cases: list[Case] | None = None,
              methods: tuple[str, ...] = METHODS, duration: float = 20.0, dt: float = 0.01,
              v_max: float | str | None = "scenario", progress=None) -> list[MethodResult]:
    """Simulate every method on every case. v_max "scenario" takes the scenario's limit."""
    cases = default_cases() if cases is None else cases
    model = scenario.endoscope.model()
    servo = scenario.servo
    limit = servo.tip_speed_limit_m_per_s if v_max == "scenario" else v_max
    results = []
    for case in cases:
        q0, p_I = initial_state(case, model, scenario)
        for method in methods:
            traj = simulate_servo(method, model, q0, p_I, servo.s_star, servo.gain_per_s,
                                  v_max=limit, blend=servo.blend, duration=duration, dt=dt)
            result = MethodResult(
                case=case.name, method=method, trajectory=traj,
                final_image_error=float(traj.image_error[-1]),
                final_depth_error_m=float(traj.depth_error[-1]),
                path_ratio=path_ratio(traj.tip_I),
                time_to_converge_s=convergence_time(traj, IMAGE_TOL, DEPTH_TOL_M),
                image_time_to_converge_s=convergence_time(traj, IMAGE_TOL, None))
            results.append(result)
            if progress is not None:
                progress(result)
    return results


def _fmt_time(t: float) -> str:
    return "never" if math.isinf(t) else f"{t:.2f}"


def table_markdown(results: list[MethodResult]) -> str:
    """The results table as Markdown."""
    lines = [
        "| case | method | final image error ‖e_n‖ | final depth error (mm) | "
        "path length / chord | time to converge (s) | image converged (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r.case} | {LABELS[r.method]} | {r.final_image_error:.1e} | "
            f"{1000 * r.final_depth_error_m:+.3f} | {r.path_ratio:.4f} | "
            f"{_fmt_time(r.time_to_converge_s)} | {_fmt_time(r.image_time_to_converge_s)} |")
    lines.append("")
    lines.append(f"Converged: ‖e_n‖ <= {IMAGE_TOL} and |z - z*| <= {1000 * DEPTH_TOL_M:g} mm "
                 "from then on; image converged: ‖e_n‖ only.")
    return "\n".join(lines)


def _draw_endoscope(ax, model: EndoscopeModel, q: np.ndarray, axes: tuple[int, int],
                    color: str, lw: float, view_len: float = 0.02) -> None:
    """Shaft from outside the body through the incision to the tip, and the view direction."""
    X_IT = model.tip_pose(q)
    X_IC = model.camera_pose(q)
    tip = X_IT[:3, 3]
    outside = tip - X_IT[:3, 2] * (q[2] + 0.04)
    a, b = axes
    ax.plot([outside[a], tip[a]], [outside[b], tip[b]], color=color, lw=lw, solid_capstyle="round")
    cam, view = X_IC[:3, 3], X_IC[:3, 2] * view_len
    ax.annotate("", xy=(cam[a] + view[a], cam[b] + view[b]), xytext=(cam[a], cam[b]),
                arrowprops={"arrowstyle": "->", "color": color, "lw": lw})


def plot_trajectories(results: list[MethodResult], scenario: Scenario, path: Path) -> None:
    """The paper's figure: tip paths in {i} (two views) and the target's path in the image."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = scenario.endoscope.model()
    case_names = list(dict.fromkeys(r.case for r in results))
    fig, axs = plt.subplots(len(case_names), 3, figsize=(15, 4.8 * len(case_names)),
                            squeeze=False)
    half_fov = np.deg2rad(scenario.endoscope.field_of_view_deg) / 2.0
    for row, case in zip(axs, case_names, strict=True):
        rows = [r for r in results if r.case == case]
        q0 = rows[0].trajectory.q[0]
        p_I = (model.camera_pose(q0) @ np.append(rows[0].trajectory.s[0], 1.0))[:3]
        for ax, (a, b), title in ((row[0], (0, 2), "x-z plane of {i}"),
                                  (row[1], (1, 2), "y-z plane of {i}")):
            ax.axhline(0.0, color="0.8", lw=0.8)
            ax.plot(0.0, 0.0, "kx", ms=8, label="incision")
            ax.plot(p_I[a], p_I[b], "k*", ms=12, label="target")
            _draw_endoscope(ax, model, q0, (a, b), "black", 2.0)
            for r in rows:
                _draw_endoscope(ax, model, r.trajectory.q[-1], (a, b), "0.6", 1.2)
                ax.plot(r.trajectory.tip_I[:, a], r.trajectory.tip_I[:, b],
                        color=COLORS[r.method], lw=1.8, label=LABELS[r.method])
            ax.set_xlabel(f"{'xyz'[a]} (m)")
            ax.set_ylabel(f"{'xyz'[b]} (m), into the body")
            ax.invert_yaxis()
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{case}: tip paths, {title}")
        ax = row[2]
        circle = np.linspace(0, 2 * np.pi, 200)
        ax.plot(np.tan(half_fov) * np.cos(circle), np.tan(half_fov) * np.sin(circle),
                color="0.6", lw=1, label="field of view")
        for r in rows:
            sn = r.trajectory.s[:, :2] / r.trajectory.s[:, 2:3]
            ax.plot(sn[:, 0], sn[:, 1], color=COLORS[r.method], lw=1.8, label=LABELS[r.method])
        ax.plot(0.0, 0.0, "k+", ms=12, label="s*")
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xlabel("x/z (right)")
        ax.set_ylabel("y/z (down)")
        ax.set_title(f"{case}: target in the normalized image")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    axs[0, 2].legend(handles, labels, loc="upper left", fontsize=8)
    fig.suptitle(f"Visual servoing methods: {scenario.endoscope.oblique_angle_deg:g} deg oblique "
                 f"endoscope, {scenario.endoscope.field_of_view_deg:g} deg FoV, "
                 f"z* = {100 * scenario.servo.depth_target_m:g} cm; initial pose black, "
                 "final poses grey")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_errors(results: list[MethodResult], path: Path) -> None:
    """||e_n|| and z - z* over time for each method and case."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case_names = list(dict.fromkeys(r.case for r in results))
    fig, axs = plt.subplots(len(case_names), 2, figsize=(12, 3.8 * len(case_names)),
                            squeeze=False)
    for row, case in zip(axs, case_names, strict=True):
        for r in (r for r in results if r.case == case):
            tr = r.trajectory
            row[0].semilogy(tr.t, np.maximum(tr.image_error, 1e-9), color=COLORS[r.method],
                            label=LABELS[r.method])
            row[1].plot(tr.t, 1000 * tr.depth_error, color=COLORS[r.method],
                        label=LABELS[r.method])
        row[0].axhline(IMAGE_TOL, color="0.5", ls="--", lw=0.8)
        row[0].set(title=f"{case}: image error", xlabel="t (s)", ylabel="||e_n||")
        row[1].axhline(0.0, color="0.5", lw=0.8)
        row[1].set(title=f"{case}: depth error", xlabel="t (s)", ylabel="z - z* (mm)")
    axs[0, 1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(results: list[MethodResult], scenario: Scenario, out_dir: Path
                  ) -> dict[str, Path]:
    """Write the figures, the Markdown table and the JSON; returns their paths by kind."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"figure": out_dir / "vs_methods.png", "errors": out_dir / "vs_methods_errors.png",
             "table": out_dir / "vs_methods.md", "json": out_dir / "vs_methods.json"}
    plot_trajectories(results, scenario, paths["figure"])
    plot_errors(results, paths["errors"])
    paths["table"].write_text(table_markdown(results) + "\n")
    paths["json"].write_text(json.dumps({
        "scenario": scenario.name,
        "convergence": {"image_tol": IMAGE_TOL, "depth_tol_m": DEPTH_TOL_M},
        "results": [r.row() for r in results]}, indent=2) + "\n")
    return paths


def main(scenario: Scenario, out_dir: Path, duration: float = 20.0, dt: float = 0.01,
         v_max: float | str | None = "scenario") -> dict[str, Path]:
    """Run the study, print progress and the table, write the outputs."""
    def progress(r: MethodResult) -> None:
        when = _fmt_time(r.time_to_converge_s)
        print(f"  {r.case:>18} | {LABELS[r.method]:<20} converged: "
              f"{when if math.isinf(r.time_to_converge_s) else when + ' s'}",
              file=sys.stderr, flush=True)

    print(f"vs-methods: {len(METHODS)} methods x {len(default_cases())} cases, "
          f"{duration:g} s at dt = {dt:g} s", file=sys.stderr)
    results = run_study(scenario, duration=duration, dt=dt, v_max=v_max, progress=progress)
    paths = write_outputs(results, scenario, out_dir)
    print(table_markdown(results))
    for kind, p in paths.items():
        print(f"{kind}: {p}")
    return paths
