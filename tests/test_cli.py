"""The `endo-drake` command line."""

import json
import shutil
import subprocess
import sys

import pytest

from endo_drake.cli import main


def test_console_script_help_lists_the_subcommands():
    exe = shutil.which("endo-drake") or str(__import__("pathlib").Path(sys.executable).parent
                                              / "endo-drake")
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, check=True).stdout
    assert "analyze" in out and "scenario" in out


@pytest.mark.parametrize("argv", [["analyze"], ["analyze", "vs-methods"], ["analyze", "ekf"],
                                  ["instruct"], ["scenario"],
                                  ["scenario", "show"], ["scenario", "list"]])
def test_each_subcommand_has_help(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    assert "usage: endo-drake" in capsys.readouterr().out


def test_scenario_show_applies_overrides(capsys):
    assert main(["scenario", "show", "--set", "servo.method=pbvs"]) == 0
    out = capsys.readouterr().out
    assert "method: pbvs" in out and "oblique_angle_deg: 30.0" in out


def test_bad_override_is_a_clear_error(capsys):
    assert main(["scenario", "show", "--set", "servo.gain_per_s=-3"]) == 2
    err = capsys.readouterr().err
    assert "servo.gain_per_s" in err and "out of range" in err


def test_scenario_list(capsys):
    assert main(["scenario", "list"]) == 0
    assert "default" in capsys.readouterr().out.split()


def test_vs_methods_writes_figure_and_table(tmp_path, capsys):
    out = tmp_path / "vs"
    assert main(["analyze", "vs-methods", "--out", str(out), "--duration", "3", "--dt",
                 "0.05", "--v-max", "none"]) == 0
    printed = capsys.readouterr()
    assert "| case | method |" in printed.out and str(out / "vs_methods.png") in printed.out
    assert "converged" in printed.err  # progress
    assert (out / "vs_methods.png").is_file() and (out / "vs_methods.md").is_file()
    assert len(json.loads((out / "vs_methods.json").read_text())["results"]) == 10


@pytest.mark.parametrize("value", ["-1", "0", "inf", "nan"])
def test_bad_numeric_option_is_rejected(value, capsys):
    # A duration of inf would run forever; --shaft-diameter-mm inf would refuse every
    # disparity: a "positive" option takes finite numbers only.
    with pytest.raises(SystemExit) as info:
        main(["analyze", "vs-methods", "--dt", value])
    assert info.value.code == 2
    assert "must be a finite number > 0" in capsys.readouterr().err


def test_instruct_parses_and_rejects(capsys):
    assert main(["instruct", "zoom", "to", "6", "cm"]) == 0
    assert "SetZoom(depth_m=0.06)" in capsys.readouterr().out
    assert main(["instruct", "make", "coffee"]) == 2
    assert "accepted phrases" in capsys.readouterr().err
    assert main(["instruct", "--list"]) == 0
    assert "go home" in capsys.readouterr().out


def test_analyze_ekf_writes_tables(tmp_path, capsys):
    out = tmp_path / "ekf"
    assert main(["analyze", "ekf", "--out", str(out), "--seeds", "1", "--duration", "10"]) == 0
    printed = capsys.readouterr().out
    assert "depth RMS raw (mm)" in printed and "error after a 1 s gap" in printed
    data = json.loads((out / "ekf_accuracy.json").read_text())
    assert len(data["motions"]) == 6 and len(data["gaps"]) == 3
    assert (out / "ekf_accuracy.png").stat().st_size > 10_000


def test_output_folders_are_checked_before_the_job_runs(tmp_path, capsys):
    """`--out FILE` or a folder that cannot be written is refused at once (exit 2, the flag
    and path named), not after a whole run whose results are then lost."""
    import time

    a_file = tmp_path / "report.json"
    a_file.write_text("{}")
    t0 = time.perf_counter()
    assert main(["simulate", "--duration", "60", "--out", str(a_file)]) == 2
    assert time.perf_counter() - t0 < 5.0  # nothing was simulated
    assert f"--out {a_file}: exists and is not a folder" in capsys.readouterr().err
    assert main(["hardware", "--sim-driver", "--record", str(a_file / "session"),
                     "--out", str(tmp_path / "hw")]) == 2
    assert f"--record {a_file / 'session'}: cannot write there" in capsys.readouterr().err
    assert main(["dataset", "--out", str(a_file), "--frames", "1"]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert a_file.read_text() == "{}"


def test_diagram_draws_the_closed_loop(tmp_path, capsys):
    from endo_drake.graphviz import DotNotFoundError, dot_program
    dot = tmp_path / "loop.dot"
    assert main(["diagram", "--out", str(dot)]) == 0
    text = dot.read_text()
    assert text.startswith("digraph") and "controller" in text and "station" in text
    assert main(["diagram", "--oracle", "--system", "controller", "--depth", "1", "--out",
                 str(tmp_path / "oracle.dot")]) == 0
    oracle = (tmp_path / "oracle.dot").read_text()
    assert "OracleTips" in oracle and "ToolSegmenter" not in oracle
    assert main(["diagram", "--system", "nothing", "--out", str(dot)]) == 2
    assert "no such system" in capsys.readouterr().err
    assert main(["diagram", "--out", str(tmp_path / "loop.pdf")]) == 2
    assert ".svg" in capsys.readouterr().err
    try:
        dot_program()
    except DotNotFoundError:
        pytest.skip("no dot program to draw SVG")
    svg = tmp_path / "loop.svg"
    assert main(["diagram", "--system", "controller", "--out", str(svg)]) == 0
    assert "<svg" in svg.read_text() and "supervisor" in svg.read_text()


def test_the_seed_is_given_once(tmp_path, capsys):
    argv = ["simulate", "--oracle", "--plant", "ideal", "--duration", "0.2", "--quiet",
            "--no-replay", "--out", str(tmp_path)]
    assert main([*argv, "--seed", "3", "--set", "surgeon.seed=5"]) == 2
    assert "the seed is given twice" in capsys.readouterr().err
    assert main([*argv, "--set", "surgeon.seed=5"]) == 0  # the scenario's seed is the run's
    assert json.loads((tmp_path / "report.json").read_text())["seed"] == 5
    assert main([*argv, "--seed", "7"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["seed"] == 7 and report["scenario"]["surgeon"]["seed"] == 7
