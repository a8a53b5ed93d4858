"""The operator at the web HMI, in a real headless Chromium (Selenium and Debian's
chromium-driver), run inside the HIL namespace where the page is served.

``python -m tests.hil.hmi_browser URL OUTDIR USER PASSWORD`` walks the steps below
and prints one JSON line per step (``{"step", "ok", ...}``); each step leaves a
screenshot ``OUTDIR/NN_step.png``. It stops at the first step that fails.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from selenium import webdriver
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select

EXECUTE = ("WAIT", "APPROACH", "PROCESS", "NEXT")


class StepError(Exception):
    pass


class Operator:
    def __init__(self, url: str, out: Path) -> None:
        self.url = url
        self.out = out
        self.n = 0
        opts = webdriver.ChromeOptions()
        opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
        self.profile = tempfile.mkdtemp(prefix="hmi-chromium-")
        for arg in (
            "--headless=new",
            "--no-sandbox",
            "--disable-dev-shm-usage",
            "--disable-gpu",
            "--window-size=1400,1250",
            "--hide-scrollbars",
            f"--user-data-dir={self.profile}",
        ):
            opts.add_argument(arg)
        service = Service(executable_path=shutil.which("chromedriver") or "/usr/bin/chromedriver")
        self.driver = webdriver.Chrome(options=opts, service=service)
        self.driver.set_page_load_timeout(20)

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self.profile, ignore_errors=True)

    def text(self, element_id: str) -> str:
        return str(self.driver.find_element(By.ID, element_id).text)

    def js(self, script: str) -> Any:
        return self.driver.execute_script(script)

    def until(self, what: str, cond: Callable[[], Any], timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        last: Any = None
        while time.monotonic() < deadline:
            try:
                last = cond()
            except WebDriverException as exc:
                last = f"{type(exc).__name__}"
            if last:
                return last
            time.sleep(0.1)
        raise StepError(f"{what}: not within {timeout_s} s (last {last!r})")

    def click(self, element_id: str) -> None:
        self.driver.find_element(By.ID, element_id).click()

    def shot(self, name: str) -> str:
        self.n += 1
        path = self.out / f"{self.n:02d}_{name}.png"
        self.driver.save_screenshot(str(path))
        return str(path)

    def state(self) -> str:
        return self.text("packml-state")

    def substate(self) -> str:
        return str((self.js("return window.hmi.last") or {}).get("state", ""))


def report(step: str, ok: bool, **fields: Any) -> None:
    print(json.dumps({"step": step, "ok": ok, **fields}), flush=True)


def walk(op: Operator, user: str, password: str) -> None:
    d = op.driver
    # 1. the page loads (the HMI may still be starting) and shows the live status
    op.until("page served", lambda: open_page(op), 30.0)
    op.until("live status", lambda: op.text("link") == "live" and op.state() != "-", 15.0)
    report("loaded", True, state=op.state(), shot=op.shot("loaded"))
    # 2. a write without login is refused by the server, the cell does not move
    op.click("cmd-reset")
    msg = op.until(
        "refusal shown",
        lambda: "log in" in op.text("command-message") and op.text("command-message"),
        10.0,
    )
    time.sleep(0.5)
    report("refused_without_login", True, message=msg, state=op.state(), shot=op.shot("refused"))
    # 3. log in
    d.find_element(By.ID, "login-user").send_keys(user)
    d.find_element(By.ID, "login-password").send_keys(password)
    op.click("login-button")
    op.until("logged in", lambda: user in op.text("user-name"), 10.0)
    report("logged_in", True, user=op.text("user-name"), shot=op.shot("logged_in"))

    # 4. Reset and Start from the page; the state changes on the page
    def start() -> None:
        op.click("cmd-reset")
        op.until("Idle", lambda: op.state() == "IDLE", 15.0)
        idle_shot = op.shot("idle")
        op.click("cmd-start")
        op.until("Execute", lambda: op.state() == "EXECUTE", 20.0)
        report(
            "started",
            True,
            state=op.state(),
            substate=op.substate(),
            idle_shot=idle_shot,
            shot=op.shot("started"),
        )

    retry_on_abort(op, start)

    # 5. live values change as objects pass; updates arrive at 10 Hz or more
    def live() -> None:
        stream_hz = stream_rate(op.url + "api/events", 2.0)
        counts = "return [window.hmi.received, window.hmi.updates]"
        (r0, u0), t0 = op.js(counts), time.monotonic()
        time.sleep(2.0)
        (r1, u1), dt = op.js(counts), time.monotonic() - t0
        rate, drawn = (r1 - r0) / dt, (u1 - u0) / dt
        belt0 = op.text("c-belt")
        n0 = int(op.text("c-objects") or 0)
        seen = op.until(
            "objects passing on the belt view",
            lambda: (
                int(op.text("c-objects") or 0) >= n0 + 2
                and len(d.find_elements(By.CSS_SELECTOR, "#belt ellipse.object")) >= 1
                and int(op.text("c-objects"))
            ),
            60.0,
        )
        treated = op.until(
            "a defect removed",
            lambda: int(op.text("c-treated") or 0) >= 1 and op.text("c-treated"),
            60.0,
        )
        if op.state() != "EXECUTE":
            raise StepError(f"the cell left Execute: {op.state()}")
        report(
            "live",
            True,
            stream_hz=round(stream_hz, 1),
            rate_hz=round(rate, 1),
            redraw_hz=round(drawn, 1),
            objects_before=n0,
            objects=seen,
            treated=treated,
            defects_drawn=len(d.find_elements(By.CSS_SELECTOR, "#belt circle.defect")),
            belt_before=belt0,
            belt_after=op.text("c-belt"),
            lateness=op.text("s-lateness"),
            lost=op.text("s-lost"),
            segments=len(d.find_elements(By.CSS_SELECTOR, "#timeline rect.segment")),
            shot=op.shot("objects"),
        )

    retry_on_abort(op, live)
    # 6. a bad recipe shows its errors next to the field
    field = d.find_element(By.ID, "recipe-input")
    field.clear()
    field.send_keys("bad")
    op.click("recipe-button")
    errors = op.until(
        "recipe errors",
        lambda: [e.text for e in d.find_elements(By.CSS_SELECTOR, "#recipe-errors li")],
        45.0,
    )
    report(
        "bad_recipe",
        True,
        errors=errors,
        message=op.text("command-message"),
        state=op.state(),
        recipe=op.text("recipe"),
        shot=op.shot("bad_recipe"),
    )

    # 7. Hold and Unhold, then Stop.
    def hold() -> None:
        op.click("cmd-hold")
        op.until("Held", lambda: op.state() == "HELD", 20.0)
        report("held", True, state=op.state(), shot=op.shot("held"))
        op.click("cmd-unhold")
        op.until("Execute again", lambda: op.state() == "EXECUTE", 20.0)
        op.click("cmd-stop")
        op.until("Stopped", lambda: op.state() == "STOPPED", 20.0)
        report("stopped", True, state=op.state(), shot=op.shot("stopped"))

    retry_on_abort(op, hold)
    # 8. the unit mode, while Stopped
    Select(d.find_element(By.ID, "mode-select")).select_by_visible_text("maintenance")
    op.click("mode-button")
    op.until("Maintenance", lambda: op.text("unit-mode").lower() == "maintenance", 15.0)
    report("mode", True, mode=op.text("unit-mode"), shot=op.shot("maintenance"))


def retry_on_abort(op: Operator, segment: Callable[[], None], tries: int = 3) -> None:
    """Run ``segment``; a loaded machine may abort the cell meanwhile (a following
    error, the bus silent for a moment): the operator clears, resets and starts again
    from the page, and the segment runs once more."""
    for attempt in range(tries):
        if op.state() == "ABORTED":
            fault = op.text("fault-bar")
            report("aborted", True, fault=fault, attempt=attempt, shot=op.shot("aborted"))
            op.click("cmd-clear")
            op.until("Stopped after the clear", lambda: op.state() == "STOPPED", 20.0)
            if segment.__name__ != "start":
                op.click("cmd-reset")
                op.until("Idle", lambda: op.state() == "IDLE", 15.0)
                op.click("cmd-start")
                op.until("Execute", lambda: op.state() == "EXECUTE", 20.0)
        try:
            segment()
            return
        except StepError:
            if attempt == tries - 1 or op.state() != "ABORTED":
                raise


def stream_rate(url: str, seconds: float) -> float:
    """Status messages per second on the page's event stream, read without a browser."""
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=5)
    conn.request("GET", parts.path)
    resp = conn.getresponse()
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        line = resp.fp.readline()
        if not line:
            break
        n += line.startswith(b"data: ")
    dt = time.monotonic() - t0
    conn.close()
    return n / dt


def open_page(op: Operator) -> bool:
    try:
        op.driver.get(op.url)
    except WebDriverException:
        return False
    return "HMI" in op.driver.title


def main() -> int:
    url, out, user, password = sys.argv[1:5]
    Path(out).mkdir(parents=True, exist_ok=True)
    op = Operator(url, Path(out))
    try:
        walk(op, user, password)
    except (StepError, WebDriverException) as exc:
        shot = ""
        with contextlib.suppress(WebDriverException):
            shot = op.shot("failed")
        report("failed", False, error=str(exc)[:2000], shot=shot)
        return 1
    finally:
        op.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
