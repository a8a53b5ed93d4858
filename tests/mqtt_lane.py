"""A lockstep lane for the MQTT tests: a production run of the potato cell in lockstep
(``harness.simulate.LockstepRun``, oracle vision) whose committed records go to a
broker through the MQTT publisher and its queue, as the daemon's do.

    python -m tests.mqtt_lane --port 1883 --lane lane-b --prefix plant/line1 \\
        --objects 20 --seed 12 --out DIR --lot LB-3

Prints one JSON line at the end: the lane, the records' run id, the objects and the
messages the broker acknowledged; exits 1 when the queue did not empty in time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.ops.mqtt import MqttPublisher, MqttSettings, Outbox
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--lane", required=True)
    p.add_argument("--prefix", default="cells")
    p.add_argument("--objects", type=int, default=20)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--out", required=True)
    p.add_argument("--lot", default="")
    p.add_argument("--timeout", type=float, default=60.0)
    args = p.parse_args()
    out = Path(args.out)
    cell = load_cell(ROOT / "config" / "cell.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    settings = MqttSettings(args.host, args.port, f"cell-{args.lane}", args.lane, args.prefix)
    outbox = Outbox(out / "mqtt-outbox.sqlite")
    runs: list[LockstepRun] = []

    def run_id() -> int:
        w = runs[0].writer
        return w.run_id if w is not None else 0

    pub = MqttPublisher(settings, outbox, run_id)
    run = LockstepRun(
        cell, recipe, args.objects, args.seed, out, vision="oracle", on_commit=pub.on_commit
    )
    runs.append(run)
    if run.bridge is not None and args.lot:
        run.bridge.set_context("lot", args.lot)
    pub.start()
    run.run()
    deadline = time.monotonic() + args.timeout
    while pub.stats().queued and time.monotonic() < deadline:
        time.sleep(0.05)
    st = pub.stats()
    pub.stop(flush_s=1.0)
    print(
        json.dumps(
            {
                "lane": args.lane,
                "run": run_id(),
                "objects": args.objects,
                "published": st.published,
                "queued": st.queued,
            }
        ),
        flush=True,
    )
    return 0 if st.queued == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
