"""`endo-drake sweep`: closed-loop runs over a grid or random samples of scenario fields.

Each point is a scenario override set plus a seed; each run is `simulate` (oracle-2d on the
ideal plant by default: fast) and gives one row of report metrics. Rows go to a CSV table as
they finish; a point that fails is recorded with its error; a sweep resumes from its table
(points already there are skipped). Runs go to a local process pool, or to a Dask distributed
cluster with `scheduler="tcp://HOST:PORT"`.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import yaml

__all__ = ["METRICS", "grid_points", "map_runs", "random_points", "run_point", "run_sweep"]

#: the report metrics of each row (besides the point's own columns)
METRICS = ("image_A", "image_B", "image_C", "depth_A", "depth_B", "depth_C",
           "median_correction_image_s", "median_correction_depth_s", "violations",
           "time_lost_s", "max_tip_speed_m_s", "max_rcm_deviation_m", "safety_violations",
           "precision", "recall", "real_time_factor", "wall_s", "error")
#: columns that depend on the machine, not on the point (left out when comparing tables)
TIMING = ("real_time_factor", "wall_s")


def parse_values(text: str) -> list:
    """'0.5,1,2' -> [0.5, 1, 2], each read as YAML; commas inside brackets belong to the
    value ('[0,0,0.08,0],[0.1,0,0.08,0]' is two lists).

    Raises:
        ValueError: a value that is not YAML, or unbalanced brackets (says which).
    """
    values, depth, start = [], 0, 0
    for i, ch in enumerate(text + ","):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise ValueError(f"{text!r}: a closing bracket without its opening one")
        elif ch == "," and depth == 0:
            piece = text[start:i]
            start = i + 1
            if not piece.strip():
                continue
            try:
                values.append(yaml.safe_load(piece))
            except yaml.YAMLError as e:
                raise ValueError(f"{piece.strip()!r} is not a YAML value: "
                                 f"{str(e).splitlines()[0]}") from None
    if depth != 0:
        raise ValueError(f"{text!r}: unbalanced brackets")
    return values


def grid_points(params: dict[str, Sequence], seeds: Iterable[int] = (0,)) -> list[dict]:
    """Every combination of the values (and seeds): [{"overrides": {...}, "seed": s}]."""
    keys = list(params)
    return [{"overrides": dict(zip(keys, combo, strict=True)), "seed": int(seed)}
            for combo in itertools.product(*(params[k] for k in keys)) for seed in seeds]


def random_points(ranges: dict[str, tuple[float, float]], n: int, seed: int = 0) -> list[dict]:
    """n points with each field uniform in its (low, high); seeds 0..n-1."""
    rng = np.random.default_rng(seed)
    return [{"overrides": {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()},
             "seed": i} for i in range(n)]


def point_id(point: dict, settings: dict) -> str:
    text = json.dumps({"p": point, "s": settings}, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def run_point(point: dict, settings: dict) -> dict:
    """One closed-loop run; never raises (a failure is the row's `error`)."""
    t0 = time.perf_counter()
    row: dict = {"id": point_id(point, settings), "seed": point["seed"],
                 **{f"set:{k}": v for k, v in point["overrides"].items()}}
    try:
        from endo_drake.scenario import load_scenario
        from endo_drake.simulate import simulate
        scenario = load_scenario(settings.get("scenario", "default"),
                                 overrides=point["overrides"])
        segment = None
        if settings.get("true_masks"):
            from endo_drake.systems.oracle import TrueMasks
            segment = TrueMasks()
        elif settings.get("weights"):
            from endo_drake.vision.segmentation import Segmenter
            segment = Segmenter.load(settings["weights"])
        report = simulate(scenario, settings["duration"], None, seed=point["seed"],
                          oracle=settings.get("oracle"), method=settings.get("method"),
                          progress=False, replay=False, plots=False,
                          plant=settings.get("plant", "ideal"), segment=segment)
        for group in ("image", "depth"):
            for zone in "ABC":
                row[f"{group}_{zone}"] = report["zone_presence"][group][zone]
            times = report["correction_times_s"][group]
            row[f"median_correction_{group}_s"] = float(np.median(times)) if times else None
        for key in ("violations", "time_lost_s", "max_tip_speed_m_s", "max_rcm_deviation_m",
                    "safety_violations", "real_time_factor"):
            row[key] = report[key]
        row["precision"] = report["localization"]["precision"]
        row["recall"] = report["localization"]["recall"]
        # what the loop believed against the truth (report.belief_report)
        for group in ("image", "depth"):
            row[f"false_corrections_{group}"] = report["false_corrections"][group]
        err = report["estimate_error"]
        row["depth_error_mm_median"] = err["depth_mm_median"]
        row["depth_error_mm_p95"] = err["depth_mm_p95"]
        row["unestimated_s"] = err.get("unestimated_s")
        row["scope_path_m"] = report["scope_path_m"]
        row["error"] = ""
    except Exception as e:  # a failed point is a row, not the end of the sweep
        row["error"] = f"{type(e).__name__}: {e}"
        row["traceback"] = traceback.format_exc(limit=3)
    row["wall_s"] = time.perf_counter() - t0
    return row


def _read_table(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_table(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for row in rows:
        for k in row:
            if k not in keys and k != "traceback":
                keys.append(k)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def map_runs(run: Callable[[dict, dict], dict], items: Sequence[dict], settings: dict,
             record: Callable[[dict], None], workers: int = 2, scheduler: str | None = None
             ) -> None:
    """`record(run(item, settings))` for every item, as the runs finish: on a Dask cluster
    (`scheduler` "tcp://HOST:PORT"), in `workers` local processes, or here (workers <= 1).
    `run` must be a module-level function that never raises (a failure is its row)."""
    if scheduler:
        from distributed import Client
        from distributed import as_completed as dask_completed
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler}: "
                                  f"{type(e).__name__}: {e}") from None
        with client:
            futures = client.map(run, list(items), settings=settings, pure=False)
            for future in dask_completed(futures):
                record(future.result())
    elif workers <= 1:
        for item in items:
            record(run(item, settings))
    else:
        # spawn, not fork: a forked child of a parent whose torch (the weights check) or
        # OpenMP threads already run can deadlock on their locks
        with ProcessPoolExecutor(max_workers=workers,
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run, item, settings) for item in items]
            for future in as_completed(futures):
                record(future.result())


def run_sweep(points: list[dict], out: str | Path, duration: float = 30.0,
              oracle: str | None = "oracle-2d", plant: str = "ideal",
              method: str | None = None, scenario: str = "default", workers: int = 2,
              scheduler: str | None = None, resume: bool = True,
              progress: bool = True, weights: str | Path | None = None,
              true_masks: bool = False) -> list[dict]:
    """Run the points (module docstring); returns all rows of the table (results.csv).
    weights: the full-vision loop's segmenter weights (None: the shipped file); true_masks:
    the renderer's tool masks instead (systems.oracle.TrueMasks)."""
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0 s, got {duration}")
    if true_masks and (weights is not None or oracle is not None):
        raise ValueError("true masks replace the segmenter of the vision loop: no weights, "
                         "no oracle (--true-masks with --oracle none and without --weights)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "results.csv"
    settings = {"duration": duration, "oracle": oracle, "plant": plant, "method": method,
                "scenario": scenario}
    if weights is not None:  # (only then: the points' ids of tables without it stay)
        from endo_drake.vision.segmentation import Segmenter
        Segmenter.load(weights)  # a missing or corrupt file fails here, once
        settings["weights"] = str(Path(weights).resolve())
    if true_masks:
        settings["true_masks"] = True
    # a resumed sweep keeps the points that ran and runs the failed ones again
    done = {r["id"]: r for r in _read_table(table) if not r.get("error")} if resume else {}
    todo = [p for p in points if point_id(p, settings) not in done]
    rows = list(done.values())
    t0 = time.perf_counter()

    def record(row: dict) -> None:
        rows.append(row)
        _write_table(table, rows)
        if progress:
            bad = sum(1 for r in rows if r.get("error"))
            print(f"\rsweep: {len(rows) - len(done)}/{len(todo)} new points "
                  f"({len(done)} from the table, {bad} failed), "
                  f"{time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    map_runs(run_point, todo, settings, record, workers, scheduler)
    if progress:
        print(file=sys.stderr)
    (out / "sweep.json").write_text(json.dumps({"settings": settings, "points": len(points),
                                                "seconds": time.perf_counter() - t0},
                                               indent=1) + "\n")
    return rows


def summary_plots(rows: list[dict], out: str | Path) -> Path | None:
    """sweep.png: image-plane zone A presence and median correction time against each swept
    field (one panel each)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fields = sorted({k for r in rows for k in r if k.startswith("set:")})
    good = [r for r in rows if not r.get("error")]
    if not fields or not good:
        return None
    fig, axes = plt.subplots(2, len(fields), figsize=(4 * len(fields), 6), squeeze=False)
    for j, field in enumerate(fields):
        values = [r[field] for r in good]
        try:
            x, names = [float(v) for v in values], None
        except (TypeError, ValueError):  # a field of names (servo.method=hybrid,pbvs): categories
            names = sorted({str(v) for v in values})
            x = [names.index(str(v)) for v in values]
        for i, (metric, label) in enumerate((("image_A", "image zone A presence"),
                                             ("median_correction_image_s",
                                              "median image correction (s)"))):
            y = [float(r[metric]) if r.get(metric) not in (None, "") else np.nan for r in good]
            axes[i, j].plot(x, y, "o")
            axes[i, j].set_xlabel(field[4:])
            axes[i, j].set_ylabel(label)
            if names is not None:
                axes[i, j].set_xticks(range(len(names)), names)
    fig.tight_layout()
    path = Path(out) / "sweep.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
