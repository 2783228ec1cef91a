"""How to run the closed loop: the variants (ORACLES, PLANTS) and one run's options
(`LoopOptions`, what `simulate` takes). Cheap to import (no Drake, no torch): the command line
reads its choices from here.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

__all__ = ["ORACLES", "PLANTS", "LoopOptions"]

#: the oracle variants of the controller: the simulator's truth instead of the vision stages
#: ("oracle-2d": projected tips with noise, dropout and the same delay; "oracle-3d": exact
#: (u, v, d)); None is full vision
ORACLES = ("oracle-2d", "oracle-3d")
#: the simulated plants: "arm" (the Virtuose arm, MultibodyPlant) or "ideal" (the ideal RCM
#: plant of stations.ideal: oracle loops only, much faster)
PLANTS = ("arm", "ideal")


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """One run of the closed loop (`simulate.simulate`).

    Attributes:
        duration_s: simulated time, s.
        oracle: None (full vision), "oracle-2d" or "oracle-3d".
        method: the servo law (None: the scenario's servo.method).
        plant: "arm" or "ideal".
        seed: the surgeon's plan and the oracle's noise (None: the scenario's surgeon.seed;
            given, it replaces it for this run).
        hardware: through the hardware station (with the simulated driver when sim_driver,
            else in real time against the robot's driver).
        sim_driver: with hardware, the simulated robot driver on the same LCM.
        record: with hardware, a folder to record the session in.
        replay: record the run in Meshcat and save replay.html (arm plant, with an output
            folder).
        plots: the plots, the view video and index.html (with an output folder).
        progress: the progress bar on stderr.
        chunk_s: simulated seconds per AdvanceTo (the progress bar's and Ctrl-C's grain).
    """

    duration_s: float
    oracle: str | None = None
    method: str | None = None
    plant: str = "arm"
    seed: int | None = None
    hardware: bool = False
    sim_driver: bool = True
    record: str | Path | None = None
    replay: bool = True
    plots: bool = True
    progress: bool = True
    chunk_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if self.oracle not in (None, *ORACLES):
            raise ValueError(f"oracle must be one of {', '.join(ORACLES)} or None, got "
                             f"{self.oracle!r}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not (math.isfinite(self.chunk_s) and self.chunk_s > 0.0):
            raise ValueError(f"chunk_s must be > 0 s, got {self.chunk_s}")
