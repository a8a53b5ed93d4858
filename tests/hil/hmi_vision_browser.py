"""The operator at the web HMI of a cell with its vision pipeline and sim_hw's cameras,
in a real headless Chromium (see :mod:`tests.hil.hmi_browser`).

``python -m tests.hil.hmi_vision_browser URL OUTDIR USER PASSWORD CTL_SOCK SIM_SOCK``
walks the steps below and prints one JSON line per step (``{"step", "ok", ...}``),
each with a screenshot ``OUTDIR/NN_step.png``; it stops at the first that fails:

1. the tool's position moves on the belt view while it treats;
2. the last inspected object's four LED images appear with a detection drawn;
3. the plant's guard door opens: its alarm appears; Acknowledge without a login is
   refused, after the login it is acknowledged; the door closes, Clear from the page;
4. Abort from the page raises its alarm, "Acknowledge all" acknowledges it.

After the page loaded the cell is started, and until step 3 kept producing through the
control socket (``CTL_SOCK``) as an operator at the panel would, should the machine's
load abort it; the guard door is sim_hw's (its control socket ``SIM_SOCK``).
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path
from typing import Any

from selenium.common.exceptions import WebDriverException
from selenium.webdriver.common.by import By

from controller.ops.control import ControlClientError, request
from sim_hw.control import send_command
from tests.hil.hmi_browser import EXECUTE, Operator, StepError, open_page, report

TOOL_JS = """
const g = document.querySelector('#belt g.tool[data-station="0"]');
if (!g) return null;
const ring = g.querySelector('circle');
return [Number(g.dataset.x), Number(g.dataset.y), g.classList.contains('treating'),
        Number(ring.getAttribute('cx'))];
"""
IMAGES_JS = """
const imgs = [...document.querySelectorAll('#inspection-images img.inspection')];
return {inspection: window.hmi.inspection || null,
        loaded: imgs.filter((i) => i.complete && i.naturalWidth > 0).length,
        drawn: imgs.map((i) => Number(i.dataset.drawn)),
        title: document.getElementById('inspection-title').textContent,
        defects: [...document.querySelectorAll('#inspection-defects li')]
          .map((e) => e.textContent)};
"""
MIN_TRAVEL_MM = 5.0
"""The tool's X seen while treating must span at least this (it follows the belt)."""


class Producer:
    """Keeps the cell in Execute through the control socket (Clear, Reset, Start), as
    an operator would after the machine's load aborted it."""

    def __init__(self, sock: str) -> None:
        self.sock = sock
        self.restarts = 0
        self._last = 0.0

    def status(self) -> dict[str, Any]:
        try:
            return request(self.sock, {"cmd": "status"}, timeout_s=5.0)
        except ControlClientError:
            return {}  # a loaded machine: the operations process answers late

    def command(self, cmd: str) -> None:
        with contextlib.suppress(ControlClientError):
            request(self.sock, {"cmd": cmd}, timeout_s=5.0)

    def tick(self) -> str:
        now = time.monotonic()
        if now - self._last < 0.5:
            return ""
        self._last = now
        state = str(self.status().get("state"))
        step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(state)
        if step is not None:
            self.restarts += step == "clear"
            self.command(step)
        return state

    def until_execute(self, timeout_s: float) -> None:
        """Until the cell produces: Execute, or Suspended once every object has passed
        (starved; the drives still enabled)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.tick() in (*EXECUTE, "SUSPENDED"):
                return
            time.sleep(0.1)
        raise StepError(f"the cell did not reach Execute: {self.status().get('state')}")


def scroll_to(op: Operator, element_id: str) -> None:
    op.js(f"document.getElementById('{element_id}').scrollIntoView({{block: 'start'}})")
    time.sleep(0.3)


def alarm_row(op: Operator, alarm_id: int) -> str:
    """The state of alarm ``alarm_id``'s row on the page ("" when it is not shown)."""
    rows = op.driver.find_elements(By.CSS_SELECTOR, f'#alarms tr.alarm[data-alarm="{alarm_id}"]')
    return str(rows[0].get_attribute("data-state")) if rows else ""


def click_css(op: Operator, css: str, what: str) -> None:
    """Click the element ``css`` (the page may redraw it meanwhile: found again)."""

    def click() -> bool:
        op.driver.find_element(By.CSS_SELECTOR, css).click()
        return True

    op.until(what, click, 10.0)


def acknowledge(op: Operator, css: str, what: str) -> None:
    """Click an Acknowledge button until the page says it sent it (a click while the
    page was busy redrawing may not arrive)."""
    for _ in range(3):
        op.js("document.getElementById('alarm-message').textContent = ''")
        click_css(op, css, what)
        with contextlib.suppress(StepError):
            op.until(f"{what} sent", lambda: op.text("alarm-message"), 5.0)
            return
    raise StepError(f"{what}: the page did not send it")


def command_until(op: Operator, button: str, state: str, timeout_s: float) -> None:
    """Click ``button`` until the page shows ``state`` (a command the cell refuses
    while its cause is still there is given again, as an operator would)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        op.click(button)
        with contextlib.suppress(StepError):
            op.until(state, lambda: op.state() == state, 3.0)
            return
    raise StepError(f"{button}: not {state} within {timeout_s} s (at {op.state()})")


def walk(op: Operator, user: str, password: str, ctl: str, sim: str) -> None:
    d = op.driver
    producer = Producer(ctl)
    # The page first, while the cell is still stopped: once objects come, the vision
    # workers take the CPUs (at nice -10) and a browser starting then waits long.
    op.driver.set_page_load_timeout(60)
    op.until("page served", lambda: open_page(op), 120.0)
    op.until("live status", lambda: op.text("link") == "live" and op.state() != "-", 30.0)
    report("loaded", True, state=op.state(), user=op.text("user-name"), shot=op.shot("loaded"))
    producer.until_execute(60.0)

    # 1. the tool moves on the page while it treats
    samples: list[list[Any]] = []
    shot = ""
    deadline = time.monotonic() + 240.0
    while time.monotonic() < deadline:
        producer.tick()
        s = op.js(TOOL_JS)
        if s is not None:
            samples.append(s)
        xs = [x for x, _y, treating, _cx in samples if treating]
        if s is not None and s[2] and len(xs) >= 5 and max(xs) - min(xs) >= MIN_TRAVEL_MM:
            # a screenshot taken while it treats (still treating once it is taken)
            if shot:
                op.driver.save_screenshot(shot)  # the same file again
            else:
                shot = op.shot("tool_treating")
            after = op.js(TOOL_JS)
            if after is not None and after[2]:
                break
            if time.monotonic() > deadline - 60.0:
                break  # the moving tool is shown; treating between two of its frames
        time.sleep(0.05)
    treating = [x for x, _y, t, _cx in samples if t]
    if not shot:
        raise StepError(
            f"the tool did not move while treating: {len(samples)} samples,"
            f" {len(treating)} treating, x {min(treating, default=0)}-{max(treating, default=0)}"
        )
    report(
        "tool_moves",
        True,
        samples=len(samples),
        treating_samples=len(treating),
        treating_x_mm=[min(treating), max(treating)],
        x_mm=[min(s[0] for s in samples), max(s[0] for s in samples)],
        ring_cx_px=[min(s[3] for s in samples), max(s[3] for s in samples)],
        stations=op.text("stations"),
        restarts=producer.restarts,
        shot=shot,
    )

    # 2. the last inspected object's images, with a detection drawn
    def images() -> Any:
        producer.tick()
        got = op.js(IMAGES_JS)
        insp = got["inspection"]
        ok = insp and insp["defects"] >= 1 and got["loaded"] == 4 and max(got["drawn"]) >= 1
        return got if ok else None

    got = op.until("the last object's images with a detection", images, 180.0)
    scroll_to(op, "inspection-panel")
    report(
        "images",
        True,
        object_id=got["inspection"]["object_id"],
        drawn=got["drawn"],
        defects=got["defects"],
        title=got["title"],
        shot=op.shot("last_object_images"),
    )

    # 3. an alarm from the plant: refused without a login, acknowledged after it
    producer.until_execute(60.0)
    send_command(sim, "guard open")
    op.until("the guard door alarm on the page", lambda: alarm_row(op, 1002), 20.0)
    scroll_to(op, "alarms-panel")
    report(
        "alarm",
        True,
        row=alarm_row(op, 1002),
        summary=op.text("alarm-summary"),
        state=op.state(),
        shot=op.shot("alarm"),
    )
    acknowledge(op, 'button.ack[data-alarm="1002"]', "Acknowledge 1002")
    refused = op.until(
        "ack refused", lambda: "log in" in op.text("alarm-message") and op.text("alarm-message"), 10
    )
    time.sleep(0.5)
    report(
        "ack_refused",
        True,
        message=refused,
        row=alarm_row(op, 1002),
        shot=op.shot("ack_refused"),
    )
    scroll_to(op, "login-box")
    d.find_element(By.ID, "login-user").send_keys(user)
    d.find_element(By.ID, "login-password").send_keys(password)
    op.click("login-button")
    op.until("logged in", lambda: user in op.text("user-name"), 10.0)
    acknowledge(op, 'button.ack[data-alarm="1002"]', "Acknowledge 1002")
    op.until("acknowledged", lambda: alarm_row(op, 1002) == "ack_active", 10.0)
    scroll_to(op, "alarms-panel")
    report(
        "acked",
        True,
        message=op.text("alarm-message"),
        row=alarm_row(op, 1002),
        shot=op.shot("acked"),
    )
    send_command(sim, "guard close")
    time.sleep(0.5)
    command_until(op, "cmd-clear", "STOPPED", 30.0)
    op.until("the guard alarm gone", lambda: alarm_row(op, 1002) == "", 10.0)
    report("cleared", True, state=op.state(), row=alarm_row(op, 1002), shot=op.shot("cleared"))

    # 4. Abort from the page, "Acknowledge all"
    command_until(op, "cmd-reset", "IDLE", 30.0)
    op.click("cmd-abort")
    op.until("the abort alarm", lambda: alarm_row(op, 1009) == "unack_active", 20.0)
    acknowledge(op, "#ack-all", "Acknowledge all")
    op.until(
        "all acknowledged",
        lambda: not d.find_elements(By.CSS_SELECTOR, "#alarms button.ack:not([hidden])"),
        10.0,
    )
    scroll_to(op, "alarms-panel")
    report(
        "acked_all",
        True,
        message=op.text("alarm-message"),
        row=alarm_row(op, 1009),
        shot=op.shot("acked_all"),
    )
    command_until(op, "cmd-clear", "STOPPED", 30.0)
    report("done", True, state=op.state(), shot=op.shot("done"))


def main() -> int:
    url, out, user, password, ctl, sim = sys.argv[1:7]
    Path(out).mkdir(parents=True, exist_ok=True)
    op = Operator(url, Path(out))
    try:
        walk(op, user, password, ctl, sim)
    except Exception as exc:  # any failure is a step that failed, with its screenshot
        shot = ""
        with contextlib.suppress(WebDriverException):
            shot = op.shot("failed")
        report("failed", False, error=f"{type(exc).__name__}: {exc}"[:2000], shot=shot)
        return 1
    finally:
        op.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
