"""The live view as a user sees it (not CI): starts ``mrrctl up --lockstep --view`` on a private bus,
serves a locally built Lichtblick web app (``--app DIR`` or $MRRCTL_LICHTBLICK: the folder holding its
web build's index.html) on loopback, opens it in headless Chromium connected to the view, imports the
shipped layout through the app's *Layouts* → *Import from file…* (the file picker answered with the layout),
waits, saves screenshots of the whole window and of each panel, and prints JSON: the app's problems
and notifications, console errors and exceptions, the schema errors among them, the screenshots.
Everything it started is stopped before it ends. Exit 0 if no schema error, no layout error and no
exception; 1 otherwise; 2 if the app or Chromium is not there (the JSON says why).

``python -m bench.view_check --app /path/to/lichtblick/web/.webpack [--out DIR] [--seconds 40]``
"""
from __future__ import annotations

import argparse
import base64
import functools
import http.server
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect

from services.layouts import OLDER_LAYOUT

ROOT = Path(__file__).resolve().parents[1]
APP_ENV = "MRRCTL_LICHTBLICK"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader",  # software WebGL: without these two Chromium 156 has none
                  "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--window-size=1600,1000", "--remote-debugging-port=0")
STACK_READY = "running; Ctrl-C stops everything"
IMPORT_BUTTON = "Import from file…"  # in the Layouts sidebar
SCHEMA_ERROR = re.compile(r"schema|Unsupported type", re.IGNORECASE)

# Page script: the file picker answers with the layout; the app's problems, notifications and panels
PICKER = """window.showOpenFilePicker = async () => (window.__picked = (window.__picked || 0) + 1, [{getFile: async () =>
  new File([%s], %s, {type: "application/json"})}]);"""
READ_PAGE = """(() => {
  const text = (el) => (el.innerText || "").trim();
  const panels = [...document.querySelectorAll(".mosaic-tile")].map((tile) => {
    const r = tile.getBoundingClientRect();
    return {title: text(tile).split("\\n")[0], x: r.x, y: r.y, width: r.width, height: r.height};
  });
  const alerts = [...document.querySelectorAll("#notistack-snackbar, [role=alert]")].map(text);
  return JSON.stringify({panels, alerts});
})()"""
FIND = """((wanted) => {
  let el = null;
  try { el = document.querySelector(wanted); } catch (e) { /* a text, not a selector */ }
  const text = (e) => (e.innerText || "").trim();
  return el || [...document.querySelectorAll("li, button, [role=tab], [role=button]")]  // the innermost
    .filter((e) => text(e) === wanted || text(e).startsWith(wanted + "\\n")).pop() || null;
})(%s)"""
# the pointer over the element of that selector or text, then a click (React's enter and click handlers)
CLICK = """(() => {
  const el = %s;
  if (!el) return false;
  for (const kind of ["pointerover", "pointerenter", "mouseover", "mouseenter"]) {
    el.dispatchEvent(new PointerEvent(kind, {bubbles: !kind.endsWith("enter"), pointerType: "mouse"}));
  }
  el.click();
  return true;
})()"""


class Devtools:
    """One page over the Chrome DevTools protocol: commands, and the console and log events kept."""

    def __init__(self, ws):
        self.ws = ws
        self.events: list[dict] = []
        self._id = 0

    def send(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=180))  # a screenshot of software WebGL on a busy machine
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def evaluate(self, expression: str):
        return self.send("Runtime.evaluate", expression=expression, returnByValue=True,
                         awaitPromise=True).get("result", {}).get("value")

    def drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                self.events.append(json.loads(self.ws.recv(timeout=left)))
            except TimeoutError:
                return

    def click(self, wanted: str) -> bool:
        """The pointer over and a click on the element of CSS selector or text ``wanted`` (False: none)."""
        return bool(self.evaluate(CLICK % (FIND % json.dumps(wanted))))

    def has(self, wanted: str) -> bool:
        return bool(self.evaluate(f"!!{FIND % json.dumps(wanted)}"))

    def screenshot(self, path: Path, clip: dict | None = None) -> str:
        params = {"format": "png"} | ({"clip": {**clip, "scale": 1}} if clip else {})
        path.write_bytes(base64.b64decode(self.send("Page.captureScreenshot", **params)["data"]))
        return str(path)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def find_app(given: str | None) -> tuple[Path | None, str]:
    """The built web app's folder, or None and why not."""
    if not given:
        return None, f"no Lichtblick build given: --app DIR or ${APP_ENV} (the README says how to build it)"
    path = Path(given)
    for candidate in (path, path / "web" / ".webpack"):
        if (candidate / "index.html").is_file():
            return candidate, ""
    if (path / "package.json").is_file():
        return None, f"{path} is Lichtblick's source without a web build (web/.webpack/index.html): build it first"
    return None, f"no index.html of a Lichtblick web build in {path}"


class _AppFiles(http.server.SimpleHTTPRequestHandler):
    """The app's files, cross-origin isolated as its own server sends them; no request log."""

    def end_headers(self) -> None:
        self.send_header("Cross-Origin-Opener-Policy", "same-origin")
        self.send_header("Cross-Origin-Embedder-Policy", "credentialless")
        super().end_headers()

    def log_message(self, *args) -> None:
        pass


def serve(directory: Path) -> tuple[http.server.ThreadingHTTPServer, int]:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_AppFiles, directory=str(directory)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


def start_stack(tmp: Path, view_port: int) -> tuple[subprocess.Popen, list[str]]:
    """``mrrctl up --lockstep --view`` on a private bus; returns once it runs (its output kept)."""
    env = {**os.environ, "MRRCTL_ZENOH_PORT": str(free_port()), "MRRCTL_TOKEN": secrets.token_hex(16),
           "PYTHONUNBUFFERED": "1"}
    mrrctl = [sys.executable, "-c", "import sys; from cli import main; sys.exit(main())"]
    proc = subprocess.Popen([*mrrctl, "up", "--lockstep", "--view", "--robot", "viewcheck", "--port", str(free_port()),
                             "--view-port", str(view_port), "--db", str(tmp / "view_check.sqlite3")], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip())
            if STACK_READY in line:
                ready.set()
    threading.Thread(target=read, daemon=True).start()
    end = time.monotonic() + 180
    while not ready.wait(0.5):
        if proc.poll() is not None or time.monotonic() > end:
            raise RuntimeError("mrrctl up did not come up: " + " | ".join(lines[-10:]))
    return proc, lines


def start_chromium(chromium: str, profile: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    for line in proc.stderr:
        match = re.search(r"DevTools listening on (ws://\S+)", line)
        if match:
            threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe drained
            port = match.group(1).split(":")[2].split("/")[0]
            pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
            return proc, next(p["webSocketDebuggerUrl"] for p in pages if p["type"] == "page")
    raise RuntimeError(f"{chromium} gave no DevTools endpoint (exit {proc.wait()})")


def stop(proc: subprocess.Popen | None, sig: int) -> None:
    """A process group this script started: ``sig``, then SIGKILL after 30 s."""
    if proc is None or proc.poll() is not None:
        return
    os.killpg(proc.pid, sig)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _argument(arg: dict) -> str:
    """A console argument as text: an object by its preview's properties (a player problem's message)."""
    if "value" in arg:
        return str(arg["value"])
    properties = arg.get("preview", {}).get("properties")
    if properties:
        return "{" + ", ".join(f"{q['name']}: {q.get('value', '')}" for q in properties) + "}"
    return str(arg.get("description", ""))


def console(events: list[dict]) -> tuple[list[str], list[str]]:
    """The console's errors and warnings, and the exceptions, from the page's events."""
    messages, exceptions = [], []
    for e in events:
        p = e.get("params", {})
        if e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "warning", "assert"):
            messages.append(" ".join(_argument(a) for a in p.get("args", [])))
        elif e.get("method") == "Log.entryAdded" and p["entry"]["level"] in ("error", "warning"):
            messages.append(p["entry"]["text"])
        elif e.get("method") == "Runtime.exceptionThrown":
            d = p["exceptionDetails"]
            exceptions.append(f"{d.get('exception', {}).get('description') or d.get('text', '')} "
                              f"({d.get('url', '')}:{d.get('lineNumber', '')})")
    return messages, exceptions


def session(page: Devtools, http_port: int, view_port: int, layout: Path, out: Path, seconds: float) -> dict:
    """What a user does: open the app on the view, import the layout from the app menu, watch; the
    page's state and screenshots."""
    for domain in ("Page", "Runtime", "Log"):
        page.send(f"{domain}.enable")
    page.send("Page.addScriptToEvaluateOnNewDocument",
              source=PICKER % (json.dumps(layout.read_text()), json.dumps(layout.name)))
    page.send("Page.navigate",
              url=f"http://127.0.0.1:{http_port}/?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{view_port}")
    for _ in range(90):  # the app up: its menu button there
        page.drain(1)
        if page.has("[data-testid=AppMenuButton]"):
            break
    page.drain(5)  # its layouts loaded
    clicked = []
    # the Layouts sidebar's import (the app menu's Import layout from file does nothing in Lichtblick 1.10.8)
    for item, then in (("Layouts", IMPORT_BUTTON), (IMPORT_BUTTON, None)):
        for _ in range(10):
            done = page.click(item)
            page.drain(1)
            if done and (then is None or page.has(then)):
                break
        clicked.append(item if done else None)
    page.drain(seconds)
    page.click("Problems")
    page.drain(2)
    seen = json.loads(page.evaluate(READ_PAGE))
    shots = []
    for k, panel in enumerate(seen["panels"]):
        if panel["width"] > 20 and panel["height"] > 20:
            name = re.sub(r"[^a-z0-9]+", "-", panel["title"].lower()).strip("-")[:40] or "panel"
            clip = {key: panel[key] for key in ("x", "y", "width", "height")}
            shots.append(page.screenshot(out / f"{k}-{name}.png", clip))
    shots.append(page.screenshot(out / "window.png"))
    return {**seen, "clicked": clicked, "screenshots": shots}


def check(app: Path, chromium: str, layout: Path, out: Path, seconds: float) -> dict:
    """The whole check, everything it starts stopped at the end; its findings."""
    out.mkdir(parents=True, exist_ok=True)
    view_port = free_port()
    stack = browser = server = None
    stack_lines: list[str] = []
    with tempfile.TemporaryDirectory(prefix="mrrctl-view-check-") as tmp:
        try:
            server, http_port = serve(app)
            stack, stack_lines = start_stack(Path(tmp), view_port)
            browser, page_url = start_chromium(chromium, Path(tmp) / "profile")
            with connect(page_url, max_size=None, open_timeout=30) as ws:
                page = Devtools(ws)
                seen = session(page, http_port, view_port, layout, out, seconds)
        finally:
            stop(browser, signal.SIGTERM)
            stop(stack, signal.SIGINT)
            if server is not None:
                server.shutdown()
    messages, exceptions = console(page.events)
    found = seen["alerts"] + messages
    schema_errors = [m for m in found if SCHEMA_ERROR.search(m) and "parse" in m.lower()]
    layout_errors = [m for m in found if "not a valid layout" in m]
    return {"app": str(app), "layout": str(layout), "menu_clicked": seen["clicked"],
            "panels": [p["title"] for p in seen["panels"]], "alerts": seen["alerts"], "console_errors": messages,
            "exceptions": exceptions, "schema_errors": schema_errors, "layout_errors": layout_errors,
            "screenshots": seen["screenshots"], "stack_output_tail": stack_lines[-5:],
            "ok": not (schema_errors or layout_errors or exceptions) and None not in seen["clicked"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.view_check", description=__doc__.splitlines()[0])
    p.add_argument("--app", default=os.environ.get(APP_ENV), help=f"Lichtblick's web build (default ${APP_ENV})")
    p.add_argument("--chromium", default=shutil.which("chromium"), help="Chromium binary (default: chromium on PATH)")
    p.add_argument("--layout", type=Path, default=OLDER_LAYOUT, help=f"layout to import (default {OLDER_LAYOUT.name})")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "view-check", help="screenshot folder")
    p.add_argument("--seconds", type=float, default=40.0, help="how long the view runs before the screenshots")
    args = p.parse_args(argv)
    app, why = find_app(args.app)
    if app is None or not args.chromium:
        print(json.dumps({"ok": False, "error": why or "no chromium on PATH (apt-get install chromium) or --chromium"}))
        return 2
    try:
        result = check(app, args.chromium, args.layout, args.out, args.seconds)
    except (RuntimeError, OSError, TimeoutError) as e:
        print(json.dumps({"ok": False, "error": f"{type(e).__name__}: {e}"}))
        return 1
    print(json.dumps(result, indent=2, ensure_ascii=False))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
