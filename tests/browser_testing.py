"""A headless Chromium driven over the DevTools protocol (imported by name: pytest puts this folder on sys.path).

The browser talks on a pipe (`--remote-debugging-pipe`: it reads commands on fd 3 and writes answers and events on
fd 4, each message JSON ending in a NUL byte), so no port is opened and no client library is needed. WebGL runs
on SwiftShader, Chromium's CPU rasterizer, so pixels are the same on any machine with the same Chromium build.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless", "--no-sandbox", "--remote-debugging-pipe", "--use-angle=swiftshader", "--use-gl=angle",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--disable-dev-shm-usage", "--no-first-run",
         "--no-default-browser-check", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--disable-extensions", "--mute-audio", "--force-device-scale-factor=1",
         "--hide-scrollbars", "--font-render-hinting=none")


def find_chromium() -> str | None:
  for name in CHROMIUM_NAMES:
    path = shutil.which(name)
    if path:
      return path
  return None


class ProtocolError(RuntimeError):
  pass


class Chromium:
  """One browser process; `page()` opens a tab."""

  def __init__(self, executable: str, timeout: float = 60.0):
    self.timeout = timeout
    self._profile = tempfile.mkdtemp(prefix="chromium-profile.")
    to_browser_r, self._to_browser = os.pipe()
    self._from_browser, from_browser_w = os.pipe()

    def wire_fds():  # in the child: its fd 3 reads our commands, its fd 4 carries its answers
      low_r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD, 10)
      low_w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD, 10)
      os.dup2(low_r, 3)
      os.dup2(low_w, 4)
      os.set_inheritable(3, True)
      os.set_inheritable(4, True)

    self.process = subprocess.Popen([executable, *FLAGS, f"--user-data-dir={self._profile}", "about:blank"],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL, preexec_fn=wire_fds, close_fds=False)
    os.close(to_browser_r)
    os.close(from_browser_w)
    self._next_id = 0
    self._lock = threading.Lock()
    self._answers: dict[int, dict] = {}
    self._arrived = threading.Condition()
    self.events: list[dict] = []
    self._reader = threading.Thread(target=self._read, daemon=True)
    self._reader.start()
    self.send("Target.setDiscoverTargets", {"discover": False})

  def _read(self) -> None:
    buffer = b""
    while True:
      chunk = os.read(self._from_browser, 1 << 20)
      if not chunk:
        break
      buffer += chunk
      *messages, buffer = buffer.split(b"\0")
      with self._arrived:
        for raw in messages:
          message = json.loads(raw)
          if "id" in message:
            self._answers[message["id"]] = message
          else:
            self.events.append(message)
        self._arrived.notify_all()
    with self._arrived:
      self._arrived.notify_all()

  def send(self, method: str, params: dict | None = None, session: str | None = None,
           timeout: float | None = None) -> dict:
    with self._lock:
      self._next_id += 1
      msg_id = self._next_id
    message: dict[str, Any] = {"id": msg_id, "method": method, "params": params or {}}
    if session is not None:
      message["sessionId"] = session
    os.write(self._to_browser, json.dumps(message).encode() + b"\0")
    deadline = time.monotonic() + (timeout or self.timeout)
    with self._arrived:
      while msg_id not in self._answers:
        left = deadline - time.monotonic()
        if left <= 0 or not self._reader.is_alive():
          raise ProtocolError(f"{method}: no answer from the browser")
        self._arrived.wait(left)
      answer = self._answers.pop(msg_id)
    if "error" in answer:
      raise ProtocolError(f"{method}: {answer['error']}")
    return answer.get("result", {})

  def wait_event(self, method: str, session: str, since: int, timeout: float | None = None) -> dict:
    deadline = time.monotonic() + (timeout or self.timeout)
    with self._arrived:
      while True:
        for event in self.events[since:]:
          if event.get("method") == method and event.get("sessionId") == session:
            return event
        left = deadline - time.monotonic()
        if left <= 0:
          raise ProtocolError(f"no {method} event within the time limit")
        self._arrived.wait(left)

  def page(self, width: int, height: int) -> "Page":
    target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
    return Page(self, session, width, height)

  def close(self) -> None:
    try:
      self.send("Browser.close", timeout=5)
    except ProtocolError:
      pass
    try:
      self.process.wait(timeout=10)
    except subprocess.TimeoutExpired:
      self.process.kill()
      self.process.wait()
    os.close(self._to_browser)
    os.close(self._from_browser)
    shutil.rmtree(self._profile, ignore_errors=True)


class Page:
  """One tab: navigation, script evaluation, screenshots, and what its console and network saw."""

  def __init__(self, browser: Chromium, session: str, width: int, height: int):
    self.browser, self.session = browser, session
    self._first_event = len(browser.events)
    for domain in ("Page", "Runtime", "Log", "Network"):
      self.send(f"{domain}.enable")
    self.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": height, "deviceScaleFactor": 1,
                                                     "mobile": False})

  def send(self, method: str, params: dict | None = None) -> dict:
    return self.browser.send(method, params, session=self.session)

  def _events(self, method: str) -> list[dict]:
    return [e["params"] for e in self.browser.events[self._first_event:]
            if e.get("sessionId") == self.session and e.get("method") == method]

  def goto(self, url: str) -> None:
    since = len(self.browser.events)
    self.send("Page.navigate", {"url": url})
    self.browser.wait_event("Page.loadEventFired", self.session, since)

  def evaluate(self, expression: str, timeout: float | None = None) -> Any:
    answer = self.browser.send("Runtime.evaluate", {"expression": expression, "awaitPromise": True,
                                                    "returnByValue": True}, session=self.session, timeout=timeout)
    if "exceptionDetails" in answer:
      details = answer["exceptionDetails"]
      raise ProtocolError(details.get("exception", {}).get("description") or details.get("text"))
    return answer["result"].get("value")

  def wait_for(self, expression: str, timeout: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
      value = self.evaluate(expression)
      if value:
        return value
      if time.monotonic() > deadline:
        raise ProtocolError(f"timed out waiting for {expression}")
      time.sleep(0.05)

  def screenshot(self) -> bytes:
    return base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"})["data"])

  def errors(self) -> list[str]:
    """Console errors and warnings, uncaught exceptions and browser log errors, as text."""
    found = []
    for params in self._events("Runtime.consoleAPICalled"):
      if params["type"] in ("error", "warning", "assert"):
        found.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
    for params in self._events("Runtime.exceptionThrown"):
      details = params["exceptionDetails"]
      found.append(details.get("exception", {}).get("description") or details.get("text", ""))
    for params in self._events("Log.entryAdded"):
      if params["entry"]["level"] in ("error", "warning"):
        found.append(f"{params['entry'].get('url', '')}: {params['entry']['text']}")
    return found

  def requested_urls(self) -> list[str]:
    return [params["request"]["url"] for params in self._events("Network.requestWillBeSent")]
