"""A real browser for dashboard tests: Debian's Chromium, headless, driven by Playwright.

``playwright install`` cannot download browsers here, so the system Chromium is
launched by path (NOTES: "Viser in a real browser"). Without it the fixtures *fail*
with the command that installs it — a dashboard test that silently skips tests nothing.

Fixtures: ``chromium`` (one browser per test module), ``new_page`` (a factory of pages
closed after the test). Helpers: :func:`open_dashboard`, :func:`slider_value`,
:func:`set_number`, :func:`poll`, :func:`pixel_variance`.
"""

from __future__ import annotations

import io
import os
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
VIEWPORT = {"width": 1600, "height": 1000}

T = TypeVar("T")


def chromium_path() -> str:
    """The Chromium executable, or a failed test that says how to install it."""
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        found = shutil.which("chromium") if CHROMIUM == "/usr/bin/chromium" else None
        if found is None:
            pytest.fail(INSTALL_HINT.format(path=CHROMIUM), pytrace=False)
        return found
    return CHROMIUM


def _low_priority(path: str, directory: Path) -> str:
    """A launcher running Chromium as SCHED_IDLE (and nice 19), unable to raise it again.

    A user's browser runs on their own machine; here it shares the bench's two cores and
    draws WebGL in software (~60 % of a core per browser at 20 Hz). A SCHED_IDLE task
    yields the CPU the moment a normal task wakes, so the browsers only get what the
    loops leave — a stand-in for remote browsers. (Measured: at nice 19 alone the
    scheduler still let a browser run out its slice, ~1-3 ms, in front of a woken loop.)
    Run as root, Chromium would also raise some of its threads to nice -8; without
    CAP_SYS_NICE (dropped from the bounding set) it can do neither. The dashboard process
    itself keeps its normal priority: it runs on the bench host in real use too.
    """
    prefix = ""
    if shutil.which("chrt"):
        prefix += "chrt --idle 0 "
    if os.geteuid() == 0 and shutil.which("setpriv"):
        prefix = "setpriv --bounding-set -sys_nice --inh-caps -sys_nice " + prefix
    wrapper = directory / "chromium-low-priority"
    wrapper.write_text(f'#!/bin/sh\nexec {prefix}nice -n 19 "{path}" "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


@pytest.fixture(scope="module")
def chromium(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A headless Chromium (at low priority, see :func:`_low_priority`), shared by a module's tests."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is needed for the browser tests: pip install playwright "
                    "(the browser itself comes from apt: apt-get install -y chromium)", pytrace=False)
    path = _low_priority(chromium_path(), tmp_path_factory.mktemp("chromium"))
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=path, headless=True, args=list(CHROMIUM_ARGS))
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def new_page(chromium: Any) -> Iterator[Callable[..., Any]]:
    """``new_page()`` -> a fresh page in its own context; every one is closed after the test."""
    contexts: list[Any] = []

    def make(**options: Any) -> Any:
        context = chromium.new_context(viewport=VIEWPORT, **options)
        contexts.append(context)
        return context.new_page()

    yield make
    for context in contexts:
        context.close()


def open_dashboard(page: Any, url: str, *, timeout_s: float = 30.0) -> Any:
    """Load ``url`` and wait until the controls are drawn.

    The controls only exist once viser's websocket has delivered the GUI (the panel
    title shows the app's label, not "Connected", when the app sets one).
    """
    page.goto(url)
    page.locator("label", has_text="Friction kc").first.wait_for(timeout=timeout_s * 1000)
    return page


def control_id(page: Any, label: str) -> str:
    """The id of the input a ``<label>`` names (Mantine: ``<label for=ID>``)."""
    target = page.locator("label", has_text=label).first.get_attribute("for")
    if not target:
        raise AssertionError(f"no label {label!r} with a for= attribute on the page")
    return target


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


def pixel_variance(png: bytes) -> float:
    """Variance of the grey levels of a PNG (0 for a blank page)."""
    import numpy as np
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    return float(image.var())
