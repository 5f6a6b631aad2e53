"""A headless browser for the live view's tests and its benchmark (test support, not product).

Debian's chromium and chromium-driver (host/setup.sh), the driver's path given, selenium's own
driver manager told to stay offline: nothing is downloaded at run time.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import uvicorn

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


@contextmanager
def chromium(profile: Path) -> Iterator:
    """Headless chromium with its performance log on, at a device scale of 1."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # selenium's driver manager: fetch nothing
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,900", "--force-device-scale-factor=1",
                "--no-first-run", "--disable-extensions", "--disable-background-networking",
                f"--user-data-dir={profile}"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)),
                              options=options)
    driver.set_script_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


@contextmanager
def serving(app) -> Iterator[str]:
    """The app under uvicorn on 127.0.0.1, a free port; its base URL."""
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)


def wait_js(driver, expression: str, timeout_s: float = 30.0, what: str = ""):
    """Poll a JS expression until it is truthy; its value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = driver.execute_script(f"return ({expression});")
        if value:
            return value
        if time.monotonic() > deadline:
            logs = driver.get_log("browser")
            raise AssertionError(f"timed out waiting for {what or expression}; console: {logs}")
        time.sleep(0.1)


def sign_in(driver, url: str, token: str) -> None:
    """Open ``url`` signed out (the form, status 401), then sign in through the form."""
    from selenium.webdriver.common.by import By

    driver.get(url)
    assert driver.find_element(By.ID, "signin").is_displayed()
    assert token not in driver.page_source
    driver.find_element(By.ID, "token").send_keys(token)
    driver.find_element(By.ID, "signin-button").click()
    wait_js(driver, "window.runeView && window.runeView.ready", what="the view to load")


def performance_log(driver) -> list[dict]:
    """Every entry of the browser's performance log so far (reading it empties the browser's
    buffer: what was read is kept on the driver)."""
    seen = driver.__dict__.setdefault("performance_seen", [])
    seen += driver.get_log("performance")
    return seen


def requests_made(log: list[dict]) -> list[tuple[str, str]]:
    """(method, URL) of every request in the performance log."""
    out = []
    for entry in log:
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            request = message["params"]["request"]
            out.append((request["method"], request["url"]))
    return out
