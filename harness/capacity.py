"""``controller capacity``: how much of what the line brings the cell can treat.

A model of the cell's tool stations as deadline-bound servers in series, cheap enough
to sweep belt speeds and station counts in a second:

* **Defects** (the defect-rate assumption): a sample of objects from sim_hw's object
  generator with the recipe's product range and the given gaps (``--objects``,
  ``--seed``, ``--gap-mm``: the same objects ``controller simulate`` puts on the belt
  with the same arguments), each defect of a class the recipe treats and of at least
  its minimum diameter, at its place on its object.
* **Service time** of a defect at a station: its treatment time from the recipe
  (:func:`controller.cell.treating.treatment_duration_s`: the jet's spiral or the
  mill's plunge) plus an approach time :func:`approach_s` from the station's axis
  limits (up to the clearance height, across, down again: three jerk-limited moves
  from rest to rest, as the planner's corners are followed) and the cell's selection
  and planning overhead.
* **Windows**: a defect can be treated by station k while it is inside k's window
  (less the recipe's exit margin), if the approach (x the cell's approach factor),
  the treatment and the recipe's margin fit before it leaves; each station takes
  the earliest deadline first, as the cell does, and what it cannot do goes on to
  the next station; what the last cannot do is missed.

The prediction is the share of those defects treated (``treatable_removed_pct`` of
``controller simulate``, whose removed defects are the treated ones when the
tracking holds). ``--stations N`` takes the first N stations of the cell, or repeats
its last window pitch beyond them; ``--belt-speed`` replaces the recipe's. With
``--target PCT`` it also says which belt speed (with the cell's stations) and how many
stations (at the belt speed) reach the target.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from controller.cell.capacity import Defect, StationWindow, approach_s, serve
from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import Recipe, load_recipe
from controller.configuration.schema import ConfigError
from controller.goals import Treatment
from controller.motion.treatment import jet_duration_s, mill_duration_s
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import place_objects


def windows(cell: CellConfig, recipe: Recipe, stations: int | None) -> list[StationWindow]:
    """The stations' usable windows (the recipe's margins off), ``stations`` of them."""
    sc = recipe.scheduling
    base = [
        StationWindow(
            st.window_start_x_mm + sc.window_entry_margin_mm,
            st.window_end_x_mm - sc.window_exit_margin_mm,
            approach_s(cell, k),
        )
        for k, st in enumerate(cell.tool_stations)
    ]
    n = len(base) if stations is None else stations
    out = base[:n]
    if n > len(base):
        last = cell.tool_stations[-1]
        pitch = (
            last.window_start_x_mm - cell.tool_stations[-2].window_start_x_mm
            if len(base) > 1
            else (last.window_end_x_mm - last.window_start_x_mm) + 100.0
        )
        while len(out) < n:
            w = out[-1]
            out.append(StationWindow(w.start_mm + pitch, w.end_mm + pitch, w.approach_s))
    return out


def sample_defects(
    cell: CellConfig, recipe: Recipe, objects: int, seed: int, gap_mm: tuple[float, float]
) -> list[Defect]:
    """The treatable defects of the objects ``controller simulate`` would put on the
    belt with the same arguments, at their places (M at belt travel 0)."""
    rng = np.random.default_rng(seed)
    ps = recipe.product_size
    specs = generate_objects(
        rng, objects, ProductRange(ps.length_mm, ps.width_mm, ps.height_mm), DefectMix(), gap_mm
    )
    beam = cell.layout.light_barrier_height_mm
    tr = recipe.treatment
    out: list[Defect] = []
    for p in place_objects(specs, beam):
        for dfc, pos, _n in p.spec.defects_in_b(beam):
            if 2.0 * dfc.radius_mm < recipe.vision.min_defect_diameter_mm:
                continue
            kind = recipe.treatment_of(dfc.defect_class)
            if kind is Treatment.IGNORE:
                continue
            if kind is Treatment.WATER_JET:
                t = jet_duration_s(
                    dfc.radius_mm + tr.water_jet.coverage_margin_mm,
                    tr.water_jet.pitch_mm,
                    tr.water_jet.feed_mm_s,
                )
            else:
                t = mill_duration_s(
                    tr.l_offset_mm, tr.mill.depth_mm, tr.mill.feed_mm_s, tr.mill.dwell_s
                )
            out.append(Defect(float(pos[0]) - p.d_mm, t))
    return out


def predict(
    defects: list[Defect], wins: list[StationWindow], v_mm_s: float, margin_s: float
) -> dict[str, Any]:
    """Stations in series, each EDF with what the one upstream could not do
    (:func:`controller.cell.capacity.serve`)."""
    res = serve(defects, wins, v_mm_s, margin_s)
    total = len(defects)
    treated = res.count
    return {
        "defects": total,
        "treated": treated,
        "removed_pct": round(100.0 * treated / total, 2) if total else None,
        "stations": [
            {"treated": len(t), "busy_s": round(b, 3)}
            for t, b in zip(res.treated, res.busy_s, strict=True)
        ],
    }


def run_model(
    cell: CellConfig,
    recipe: Recipe,
    *,
    objects: int,
    seed: int,
    gap_mm: tuple[float, float],
    belt_speed: float | None = None,
    stations: int | None = None,
) -> dict[str, Any]:
    """The predicted removal (``removed_pct``) and what it rests on."""
    v = recipe.belt.speed_mm_s if belt_speed is None else belt_speed
    defects = sample_defects(cell, recipe, objects, seed, gap_mm)
    wins = windows(cell, recipe, stations)
    res = predict(defects, wins, v, recipe.scheduling.margin_s)
    mean_treat = float(np.mean([d.treat_s for d in defects])) if defects else 0.0
    span_s = (max(d.x0_mm for d in defects) - min(d.x0_mm for d in defects)) / v if defects else 0.0
    res.update(
        {
            "belt_speed_mm_s": v,
            "station_count": len(wins),
            "windows_mm": [[w.start_mm, w.end_mm] for w in wins],
            "approach_s": [round(w.approach_s, 4) for w in wins],
            "mean_treatment_s": round(mean_treat, 4),
            "defects_per_s": round(len(defects) / span_s, 3) if span_s > 0 else None,
            "objects": objects,
            "seed": seed,
            "gap_mm": list(gap_mm),
        }
    )
    return res


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file")
    parser.add_argument("--recipe", default="config/recipes/potato.yaml", help="recipe")
    parser.add_argument("--belt-speed", type=float, default=None, help="mm/s (default: recipe)")
    parser.add_argument("--stations", type=int, default=None, help="default: the cell's")
    parser.add_argument("--objects", type=int, default=400, help="objects in the sample")
    parser.add_argument("--seed", type=int, default=1, help="seed of the sample")
    parser.add_argument(
        "--gap-mm", type=float, nargs=2, default=(150.0, 350.0), metavar=("MIN", "MAX")
    )
    parser.add_argument(
        "--target", type=float, default=None, help="a removal rate (%%) to reach: which speed,"
        " how many stations"
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    try:
        cell = load_cell(args.cell)
        recipe = load_recipe(args.recipe)
    except ConfigError as exc:
        print(f"capacity: {exc}", file=sys.stderr)
        return 2
    if args.stations is not None and not 1 <= args.stations <= 32:
        print("capacity: --stations must be 1..32", file=sys.stderr)
        return 2
    if args.belt_speed is not None and not 0 < args.belt_speed <= cell.belt.max_speed_mm_s:
        print(f"capacity: --belt-speed must be in (0, {cell.belt.max_speed_mm_s}]", file=sys.stderr)
        return 2
    gap = (float(args.gap_mm[0]), float(args.gap_mm[1]))
    kw: dict[str, Any] = {"objects": args.objects, "seed": args.seed, "gap_mm": gap}
    res = run_model(cell, recipe, belt_speed=args.belt_speed, stations=args.stations, **kw)
    if args.target is not None:
        target = float(args.target)
        speed = None
        v = 25.0
        while v <= cell.belt.max_speed_mm_s:
            r = run_model(cell, recipe, belt_speed=v, stations=args.stations, **kw)
            if r["removed_pct"] is not None and r["removed_pct"] >= target:
                speed = v
            else:
                break
            v += 25.0
        count = None
        for n in range(1, 17):
            r = run_model(cell, recipe, belt_speed=args.belt_speed, stations=n, **kw)
            if r["removed_pct"] is not None and r["removed_pct"] >= target:
                count = n
                break
        res["target"] = {
            "removed_pct": target,
            "max_belt_speed_mm_s": speed,
            "stations_needed": count,
        }
    print(json.dumps(res, indent=2, sort_keys=True))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="controller capacity", description=__doc__)
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
