"""A real browser for dashboard tests: Debian's Chromium, headless, driven by Playwright.

``playwright install`` cannot download browsers here, so the system Chromium is
launched by path (NOTES: "Viser in a real browser"). Without it the fixtures *fail*
with the command that installs it — a dashboard test that silently skips tests nothing.

Fixtures: ``chromium`` (one browser per test module), ``new_page`` (a factory of pages
closed after the test). :func:`idle_priority` lowers the browsers' CPU priority for a
block, for tests that measure the bench's loops while browsers are open. Helpers: :func:`open_dashboard`, :func:`slider_value`,
:func:`set_number`, :func:`poll`, :func:`pixel_variance`.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

CHROMIUM = os.environ.get("AFCBENCH_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",  # software WebGL (SwiftShader) still works; viser needs WebGL
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
)
INSTALL_HINT = (
    "Chromium is needed for the dashboard's browser tests and was not found at {path}. "
    "Install it with `sudo apt-get install -y chromium` (Debian/Ubuntu; CI does this), "
    "or point AFCBENCH_CHROMIUM at a Chromium binary."
)
VIEWPORT = {"width": 1280, "height": 800}
TEST_DPR = 0.5
"""Pages are opened with viser's ``?fixedDpr=0.5``: the 3-D canvas (only) renders at half
resolution, so the software renderer draws ~3x the frames and Playwright's actionability
checks, which wait for animation frames, do not crawl. Screenshots that are looked at
use the full resolution."""

T = TypeVar("T")


def chromium_path() -> str:
    """The Chromium executable, or a failed test that says how to install it."""
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        found = shutil.which("chromium") if CHROMIUM == "/usr/bin/chromium" else None
        if found is None:
            pytest.fail(INSTALL_HINT.format(path=CHROMIUM), pytrace=False)
        return found
    return CHROMIUM


def _launcher(path: str, directory: Path) -> str:
    """A shell launcher for Chromium without CAP_SYS_NICE.

    Run as root, Chromium raises some of its threads to nice -8, above the bench's loops;
    without CAP_SYS_NICE (dropped from the bounding set) it cannot, nor can it undo
    :func:`idle_priority`.
    """
    prefix = ""
    if os.geteuid() == 0 and shutil.which("setpriv"):
        prefix = "setpriv --bounding-set -sys_nice --inh-caps -sys_nice "
    wrapper = directory / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec {prefix}"{path}" "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def _descendants(root: int) -> list[int]:
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    found, frontier = [], [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent]
        found += children
        frontier += children
    return found


def _chromium_threads() -> list[int]:
    threads = []
    for pid in _descendants(os.getpid()):
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() != "chromium":
                continue
            threads += [int(task.name) for task in Path(f"/proc/{pid}/task").iterdir()]
        except OSError:
            continue
    return threads


@contextlib.contextmanager
def idle_priority() -> Iterator[int]:
    """Run this test's Chromium threads as SCHED_IDLE inside the block (yields how many).

    A browser here draws WebGL in software, over a core's worth of CPU at the
    dashboard's 20 Hz, on the bench's own two cores. A SCHED_IDLE thread yields the CPU
    the moment a normal task wakes, so inside the block the browsers (still connected,
    still served) only get what the loops leave: stand-ins for browsers on other
    machines. (At nice 19 the scheduler still let a browser run out its slice, 1-3 ms,
    in front of a woken loop.) Pages are loaded before, at normal priority: an idle
    browser can take minutes to load one on a busy machine.
    """
    changed = []
    for tid in _chromium_threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            changed.append(tid)
        except OSError:  # the thread ended, or we may not (not root)
            continue
    try:
        yield len(changed)
    finally:
        for tid in _chromium_threads():
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                continue


@pytest.fixture(scope="module")
def playwright_driver() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is needed for the browser tests: pip install playwright "
                    "(the browser itself comes from apt: apt-get install -y chromium)", pytrace=False)
    with sync_playwright() as playwright:
        yield playwright


def _launch(playwright: Any, directory: Path) -> Any:
    executable = _launcher(chromium_path(), directory)
    return playwright.chromium.launch(executable_path=executable, headless=True, args=list(CHROMIUM_ARGS))


@pytest.fixture(scope="module")
def chromium(playwright_driver: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A headless Chromium, shared by the tests of one module."""
    browser = _launch(playwright_driver, tmp_path_factory.mktemp("chromium"))
    yield browser
    browser.close()


def _page_factory(browser: Any) -> Iterator[Callable[..., Any]]:
    contexts: list[Any] = []

    def make(**options: Any) -> Any:
        options.setdefault("viewport", VIEWPORT)
        context = browser.new_context(**options)
        contexts.append(context)
        return context.new_page()

    yield make
    for context in contexts:
        context.close()


@pytest.fixture
def new_page(chromium: Any) -> Iterator[Callable[..., Any]]:
    """``new_page()`` -> a fresh page in its own context; every one is closed after the test."""
    yield from _page_factory(chromium)


def open_dashboard(page: Any, url: str, *, timeout_s: float = 30.0, dpr: float | None = TEST_DPR) -> Any:
    """Load ``url`` and wait until the controls are drawn.

    The controls only exist once viser's websocket has delivered the GUI (the panel
    title shows the app's label, not "Connected", when the app sets one).
    """
    page.goto(url if dpr is None else f"{url}/?fixedDpr={dpr:g}")
    page.locator("label", has_text="Friction kc").first.wait_for(timeout=timeout_s * 1000)
    return page


def control_id(page: Any, label: str) -> str:
    """The id of the input a ``<label>`` names (Mantine: ``<label for=ID>``)."""
    exact = re.compile(rf"^\s*{re.escape(label)}\s*$")
    target = page.locator("label").filter(has_text=exact).first.get_attribute("for")
    if not target:
        raise AssertionError(f"no label {label!r} with a for= attribute on the page")
    return target


def row_input(page: Any, label: str) -> Any:
    """The ``<input>`` in the row of ``label`` (viser's text input has no id to point at)."""
    exact = re.compile(rf"^\s*{re.escape(label)}\s*$")
    row = page.locator("label").filter(has_text=exact).first.locator("xpath=ancestor::div[.//input][1]")
    return row.locator("input").first


def slider(page: Any, label: str) -> Any:
    """The slider thumb of the row labelled ``label``."""
    return page.locator(f'[id="{control_id(page, label)}"]').get_by_role("slider")


def slider_value(page: Any, label: str) -> float:
    return float(slider(page, label).get_attribute("aria-valuenow"))


def set_number(page: Any, label: str, value: str) -> None:
    """Type ``value`` into the number box of the row ``label`` (a number input, or the box
    beside a slider) and press Enter."""
    box = page.locator(f'[id="{control_id(page, label)}"]')
    if box.evaluate("e => e.tagName") != "INPUT":  # a slider: its box is in the same row
        box = box.locator("xpath=..").locator("input.mantine-NumberInput-input")
    box.fill(value)
    box.press("Enter")


def choose(page: Any, label: str, option: str) -> None:
    """Pick ``option`` in the dropdown (a Mantine Select) of the row ``label``."""
    page.locator(f'[id="{control_id(page, label)}"]').click()
    page.get_by_role("option", name=option, exact=True).click()


def dropdown_value(page: Any, label: str) -> str:
    return str(page.locator(f'[id="{control_id(page, label)}"]').input_value())


def poll(check: Callable[[], T | None], *, timeout_s: float, interval_s: float = 0.05, what: str) -> T:
    """Call ``check`` until it returns something truthy; fail after ``timeout_s`` naming ``what``."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = check()
        if last:
            return last
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {last!r})")


def pixels(png: bytes) -> Any:
    """The RGB pixels of a PNG as an (h, w, 3) uint8 array."""
    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def scene_clip(page: Any) -> dict[str, float]:
    """The part of the viewport where the 3-D view shows, between the docked panels."""
    size = page.viewport_size
    return {"x": 580, "y": 60, "width": size["width"] - 580 - 440, "height": size["height"] - 120}


def pixel_variance(png: bytes) -> float:
    """Variance of the grey levels of a PNG (0 for a blank page)."""
    import numpy as np
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    return float(image.var())
