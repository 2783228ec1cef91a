"""The loop's options: one dataclass with its checks (what `simulate` and the CLI take)."""

import pytest

from endo_drake.diagram import ORACLES as DIAGRAM_ORACLES
from endo_drake.diagram import PLANTS as DIAGRAM_PLANTS
from endo_drake.loop_options import ORACLES, PLANTS, LoopOptions


def test_the_variants_are_defined_once():
    assert DIAGRAM_ORACLES is ORACLES and DIAGRAM_PLANTS is PLANTS


@pytest.mark.parametrize(("kw", "problem"), [
    ({"duration_s": 0.0}, "duration must be > 0"),
    ({"duration_s": float("nan")}, "duration must be > 0"),
    ({"duration_s": 1.0, "oracle": "oracle-4d"}, "oracle must be one of"),
    ({"duration_s": 1.0, "plant": "robot"}, "plant must be one of"),
    ({"duration_s": 1.0, "seed": -1}, "seed must be >= 0"),
    ({"duration_s": 1.0, "chunk_s": 0.0}, "chunk_s must be > 0"),
])
def test_bad_options_say_what_is_wrong(kw, problem):
    with pytest.raises(ValueError, match=problem):
        LoopOptions(**kw)


def test_simulate_takes_the_options_or_keywords_not_both():
    from endo_drake.scenario import load_scenario
    from endo_drake.simulate import simulate
    with pytest.raises(TypeError, match="not both"):
        simulate(load_scenario("default"), LoopOptions(1.0), None, plant="ideal")
    report = simulate(load_scenario("default"), LoopOptions(0.3, oracle="oracle-3d",
                                                            plant="ideal", progress=False))
    assert report["loop"]["plant"] == "ideal" and report["sim_time_s"] == pytest.approx(0.3)
