"""A headless Chromium driven by Selenium, from Debian's chromium and chromium-driver packages.

Never a downloaded browser build: the binary and the driver paths are given explicitly. Without
them the browser tests skip, except under CI=true, where they fail (.ci/run installs them).
"""

from __future__ import annotations

import os
import shutil
import time

import pytest

CHROMIUM = os.environ.get("ASSETBRIDGE_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("ASSETBRIDGE_CHROMEDRIVER", "/usr/bin/chromedriver")
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def available() -> bool:
    return bool(shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER))


def require() -> None:
    if available():
        return
    message = f"needs {CHROMIUM} and {CHROMEDRIVER} (apt-get install -y chromium chromium-driver)"
    if IN_CI:
        pytest.fail(message)
    pytest.skip(message)


def chromium(width: int = 1360, height: int = 1000):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        f"--window-size={width},{height}",
    ):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def wait_for(driver, condition, timeout: float = 10.0, what: str = "the page"):
    """Polls condition(driver) until it is truthy; returns its value."""
    deadline = time.monotonic() + timeout
    last_error = None
    while time.monotonic() < deadline:
        try:
            value = condition(driver)
            if value:
                return value
        except Exception as exc:  # the element is not there yet
            last_error = exc
        time.sleep(0.05)
    banner = driver.find_elements("id", "banner")
    shown = banner[0].text if banner and banner[0].is_displayed() else ""
    raise AssertionError(f"timed out waiting for {what} (banner: {shown!r}; last error: {last_error!r})")


def visit(driver, url: str, timeout: float = 10.0) -> None:
    """Opens a console URL and waits until the console has rendered that view (the console sets
    document.body.dataset.view to the hash it drew, after its last render)."""
    try:
        driver.execute_script("if (document.body) delete document.body.dataset.view")
    except Exception:  # no page yet
        pass
    if driver.current_url == url:  # the same hash draws nothing anew: reload
        driver.refresh()
    else:
        driver.get(url)
    fragment = url.partition("#")[2]
    wait_for(driver, lambda d: rendered(d) == "#" + fragment, timeout, f"{url} to render")


def rendered(driver) -> str | None:
    return driver.execute_script("return document.body && document.body.dataset.view")


def settle(driver, timeout: float = 10.0) -> str:
    """After a click that changes the hash: waits for the console to draw the new view."""
    wait_for(
        driver, lambda d: rendered(d) == d.execute_script("return location.hash || '#'"), timeout, "the view to render"
    )
    return rendered(driver)


def sign_in(driver, server_url: str, key: str) -> None:
    """Opens the console with no key kept, signs in with this one, and waits for the first page."""
    visit(driver, server_url + "/console/#/libraries")
    driver.execute_script("sessionStorage.clear()")
    driver.refresh()
    settle(driver)
    driver.find_element("id", "key").send_keys(key)
    driver.find_element("css selector", "#signin button").click()
    wait_for(driver, lambda d: d.find_elements("id", "signed-in"), what="sign-in")
    settle(driver)
