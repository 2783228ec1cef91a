"""Sweeps: grid and random points, failures recorded, resume, and the Dask path."""

import csv

import pytest

from endo_drake import sweep
from endo_drake.cli import main

SHORT = {"surgeon.enabled": False, "station.initial_q": [-0.45, 0.0, 0.08, 0.0]}


def _rows(path):
    with open(path, newline="") as f:
        return {r["id"]: r for r in csv.DictReader(f)}


def _same(a, b):
    keys = [k for k in a if k not in sweep.TIMING]
    return all(a[k] == b[k] for k in keys)


def test_points():
    grid = sweep.grid_points({"servo.gain_per_s": [0.5, 1.0], "measurement.delay_s": [0.1]},
                             seeds=[0, 1])
    assert len(grid) == 4 and grid[0] == {"overrides": {"servo.gain_per_s": 0.5,
                                                        "measurement.delay_s": 0.1}, "seed": 0}
    rnd = sweep.random_points({"servo.gain_per_s": (0.5, 2.0)}, 5, seed=3)
    assert len(rnd) == 5 and all(0.5 <= p["overrides"]["servo.gain_per_s"] <= 2.0 for p in rnd)
    assert rnd == sweep.random_points({"servo.gain_per_s": (0.5, 2.0)}, 5, seed=3)
    assert sweep.parse_values("0.5, 1,true") == [0.5, 1, True]


def test_local_sweep_records_failures_and_resumes(tmp_path):
    points = [{"overrides": {**SHORT, "servo.gain_per_s": g}, "seed": 0} for g in (0.5, 2.0)]
    points.append({"overrides": {**SHORT, "servo.gain_per_s": -1.0}, "seed": 0})  # invalid
    rows = sweep.run_sweep(points, tmp_path, duration=2.0, workers=1, progress=False)
    assert len(rows) == 3
    failed = [r for r in rows if r["error"]]
    assert len(failed) == 1 and "servo.gain_per_s" in failed[0]["error"]
    good = [r for r in rows if not r["error"]]
    assert all(0.0 <= r["image_A"] <= 1.0 for r in good)
    table = _rows(tmp_path / "results.csv")
    assert len(table) == 3
    # Resume: nothing new to run, the table stays.
    again = sweep.run_sweep(points, tmp_path, duration=2.0, workers=1, progress=False)
    assert len(again) == 3 and _rows(tmp_path / "results.csv").keys() == table.keys()


def test_dask_cluster_gives_the_local_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    points = [{"overrides": {**SHORT, "servo.gain_per_s": g}, "seed": 1} for g in (0.7, 1.5)]
    local = tmp_path / "local"
    sweep.run_sweep(points, local, duration=2.0, workers=1, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = tmp_path / "dask"
        sweep.run_sweep(points, remote, duration=2.0, scheduler=cluster.scheduler_address,
                        progress=False)
    a, b = _rows(local / "results.csv"), _rows(remote / "results.csv")
    assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)


def test_sweep_cli(tmp_path, capsys):
    args = ["sweep", "--param", "servo.gain_per_s=0.5,2", "--duration", "1.5",
            "--workers", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    assert "2 points (0 failed)" in capsys.readouterr().out
    assert (tmp_path / "sweep.png").is_file()
    assert main(["sweep", "--out", str(tmp_path)]) == 2
    assert "nothing to sweep" in capsys.readouterr().err
    # --seeds alone: the scenario as it is, once per seed
    assert main(["sweep", "--seeds", "3,4", "--duration", "1.0", "--plant", "ideal",
                 "--workers", "1", "--out", str(tmp_path / "seeds")]) == 0
    assert "2 points (0 failed)" in capsys.readouterr().out
    assert sorted(r["seed"] for r in _rows(tmp_path / "seeds" / "results.csv").values()) \
        == ["3", "4"]
    assert main(["sweep", "--param", "servo.nope=1", "--out", str(tmp_path / "x")]) == 2
    assert main(["sweep", "--param", "servo.gain_per_s=1", "--weights",
                 str(tmp_path / "none.pt"), "--out", str(tmp_path / "y")]) == 2
    assert "no such weights file" in capsys.readouterr().err


def test_sweep_runs_the_vision_loop_with_other_weights(tmp_path):
    """weights: the full-vision runs load that file, also in a pool of processes started
    after the parent loaded torch (forked ones deadlocked there); the points' ids tell the
    tables apart."""
    from endo_drake.paths import MODELS_DIR
    weights = MODELS_DIR / "unet_compact_context.pt"
    points = [{"overrides": SHORT, "seed": s} for s in (0, 1)]
    rows = sweep.run_sweep(points, tmp_path, duration=1.0, oracle=None, plant="arm",
                           workers=2, progress=False, weights=weights)
    assert len(rows) == 2 and not any(r["error"] for r in rows)
    assert all(0.0 <= r["image_A"] <= 1.0 for r in rows)
    settings = {"duration": 1.0, "oracle": None, "plant": "arm", "method": None,
                "scenario": "default"}
    ids = {r["id"] for r in rows}
    assert ids == {sweep.point_id(p, {**settings, "weights": str(weights.resolve())})
                   for p in points}
    assert not ids & {sweep.point_id(p, settings) for p in points}


def test_summary_plot_of_a_field_of_names(tmp_path):
    """A swept field of names (servo.method=hybrid,pbvs) is plotted as categories."""
    rows = [{"set:servo.method": m, "image_A": a, "median_correction_image_s": c, "error": ""}
            for m, a, c in (("hybrid", 0.8, 1.0), ("pbvs", 0.7, ""), ("hybrid", 0.9, 2.0))]
    path = sweep.summary_plots(rows, tmp_path)
    assert path == tmp_path / "sweep.png" and path.stat().st_size > 1000


def test_list_values_and_bad_yaml(capsys):
    """Issue 29, item 8: list values could not be given (the commas split them), bad YAML
    gave a traceback."""
    assert sweep.parse_values("[-0.45,0,0.08,0],[0.1,0,0.08,0]") == [[-0.45, 0, 0.08, 0],
                                                                     [0.1, 0, 0.08, 0]]
    with pytest.raises(ValueError, match="unbalanced brackets"):
        sweep.parse_values("[1,2")
    with pytest.raises(ValueError, match="is not a YAML value"):
        sweep.parse_values("a: b: c")
    assert main(["sweep", "--param", "servo.gain_per_s=[1", "--out", "/tmp/never"]) == 2
    assert "--param servo.gain_per_s: '[1': unbalanced brackets" in capsys.readouterr().err


def test_resume_runs_the_failed_points_again(tmp_path):
    """Issue 29, item 8: error rows were never retried on resume."""
    points = [{"overrides": {**SHORT, "servo.gain_per_s": g}, "seed": 0} for g in (0.5, 1.0)]
    sweep.run_sweep(points, tmp_path, duration=1.0, workers=1, progress=False)
    table = tmp_path / "results.csv"
    rows = list(_rows(table).values())
    rows[0]["error"] = "RuntimeError: a worker died"  # as a crashed point leaves it
    with open(table, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    again = sweep.run_sweep(points, tmp_path, duration=1.0, workers=1, progress=False)
    assert len(again) == 2 and not any(r["error"] for r in again)
    assert not any(r["error"] for r in _rows(table).values())


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    pytest.importorskip("distributed")
    assert main(["sweep", "--param", "servo.gain_per_s=1", "--duration", "1",
                 "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path)]) == 2
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in capsys.readouterr().err
