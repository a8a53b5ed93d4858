"""What really happened on the belt, recorded in real time for scoring afterwards.

``python -m sim_hw --truth-log FILE`` appends, every millisecond tick of the plant, the
true belt travel and, of every tool station, the actual tool position (machine frame M)
and whether its water jet valve and spindle were on, and writes them at exit as ``FILE``
(NumPy ``.npz``: ``tools`` n x stations x 3, ``jets`` and ``spindles`` n x stations;
``tool``, ``jet`` and ``spindle`` are the first station's) with each object's placement
(``d_mm``: the belt travel at which its leading edge reached the light barrier) and the
objects the diverter pushed off. These are the columns a lockstep run scores its
treatments with (``harness.scoring.CycleLog``, one per station); the harness scores a
real-time run from this file. Nothing of it reaches the controller.
"""

from __future__ import annotations

from array import array
from pathlib import Path

import numpy as np

from drivers.units import NS_PER_S
from sim_hw.plant import SimPlant


class TruthLog:
    """Per-tick truth of a real-time run (see the module docstring)."""

    def __init__(self, plant: SimPlant) -> None:
        self.plant = plant
        self.stations = len(plant.stations)
        self._t = array("d")
        self._s = array("d")
        self._xyz = array("d")
        """Per tick, every station's x, y, z."""
        self._jet = array("b")
        self._spindle = array("b")
        """Per tick, every station's head bits."""

    def tick(self) -> None:
        """Append the plant's state now (called by the real-time loop every tick)."""
        p = self.plant
        self._t.append(p.t_ns / NS_PER_S)
        self._s.append(p.travel_mm)
        for k in range(self.stations):
            self._xyz.extend(p.station_tool_m(k))
            jet, spindle = p.station_heads(k)
            self._jet.append(jet)
            self._spindle.append(spindle)

    @property
    def rows(self) -> int:
        return len(self._t)

    def save(self, path: str | Path) -> None:
        """Write the columns, the placements and the diverted objects to ``path``."""
        p = self.plant
        k = self.stations
        tools = np.frombuffer(self._xyz, dtype=np.float64).reshape(-1, k, 3)
        jets = np.frombuffer(self._jet, dtype=np.int8).astype(bool).reshape(-1, k)
        spindles = np.frombuffer(self._spindle, dtype=np.int8).astype(bool).reshape(-1, k)
        np.savez_compressed(
            Path(path),
            t_s=np.frombuffer(self._t, dtype=np.float64),
            s_true=np.frombuffer(self._s, dtype=np.float64),
            tools=tools,
            jets=jets,
            spindles=spindles,
            tool=tools[:, 0, :],
            jet=jets[:, 0],
            spindle=spindles[:, 0],
            d_mm=np.array([o.d_mm for o in p.placed], dtype=np.float64),
            diverted=np.array(sorted(p.diverted), dtype=np.int64),
            travel_mm=np.float64(p.travel_mm),
        )
