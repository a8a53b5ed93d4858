"""``python -m tests.hil.hmi_pages URL N SECONDS``: N windows of the HMI page open in
one headless Chromium for SECONDS; prints one JSON line with the status updates each
window received and redrew per second (for the A/B test of the scan's lost cycles)."""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from tests.hil.hmi_browser import Operator, open_page


def main() -> int:
    url, n, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    op = Operator(url, Path(tempfile.mkdtemp(prefix="hmi-pages-")))
    d = op.driver
    try:
        handles = []
        for i in range(n):
            if i:
                d.switch_to.new_window("window")
            op.until("page served", lambda: open_page(op), 30.0)
            op.until("live", lambda: op.text("link") == "live", 15.0)
            handles.append(d.current_window_handle)
        # each window's counts with its own clock: reading five windows takes a while
        counts = "return [window.hmi.received || 0, window.hmi.updates, performance.now()]"
        start = []
        for h in handles:
            d.switch_to.window(h)
            start.append(d.execute_script(counts))
        print(json.dumps({"open": n}), flush=True)
        t0 = time.monotonic()
        time.sleep(seconds)
        dt = time.monotonic() - t0
        rates = []
        for h, (r0, u0, ms0) in zip(handles, start, strict=True):
            d.switch_to.window(h)
            r1, u1, ms1 = d.execute_script(counts)
            span = (ms1 - ms0) / 1000.0
            rates.append(
                {"received_hz": round((r1 - r0) / span, 1), "redraw_hz": round((u1 - u0) / span, 1)}
            )
        print(json.dumps({"pages": rates, "seconds": round(dt, 2)}), flush=True)
    finally:
        op.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
