"""A real headless browser for the report tests: Debian's chromium, driven through its DevTools
protocol over a pipe (--remote-debugging-pipe: NUL-terminated JSON on fds 3 and 4), so no
websocket package and no port are needed. `load(path)` opens a file and returns what the page
did: console messages, uncaught exceptions, log entries, every network request, plus the values
of the page's `data-k` cells and, when asked, a PNG screenshot.

    python tests/python/browser.py PAGE.html [--screenshot OUT.png --width 1100 --height 2400 --at ID]
"""

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time


def chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    return None


# Reads every element with data-k: its key, exact value (data-v) or text, and histogram lists.
EXTRACT = """JSON.stringify(Array.from(document.querySelectorAll('[data-k]')).map(e => ({
  k: e.dataset.k, v: e.dataset.v ?? null, text: e.textContent.trim(),
  counts: e.dataset.counts ?? null, edges: e.dataset.edges ?? null})))"""


# Every inline SVG: its role, its <title> and its drawn width.
FIGURES = """JSON.stringify(Array.from(document.querySelectorAll('svg')).map(s =>
  [s.getAttribute('role'), (s.querySelector('title') || {}).textContent || '', s.getBoundingClientRect().width]))"""


class Browser:
    def __init__(self, exe=None, width=1100, height=1400):
        exe = exe or chromium()
        if not exe:
            raise RuntimeError("chromium not found on PATH (Debian: apt-get install chromium)")
        self.profile = tempfile.mkdtemp(prefix="calvin-report-chromium-")
        # fds 3 (we write) and 4 (we read) in the child, as --remote-debugging-pipe expects
        self.to_r, self.to_w = os.pipe()
        self.from_r, self.from_w = os.pipe()
        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--hide-scrollbars", f"--window-size={width},{height}", f"--user-data-dir={self.profile}"]

        def fds():
            # move both ends out of the way first: either may be fd 3 or 4 already
            r = fcntl.fcntl(self.to_r, fcntl.F_DUPFD, 10)
            w = fcntl.fcntl(self.from_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        # pass_fds keeps 3 and 4 open in the child (it closes every other descriptor after fds())
        self.proc = subprocess.Popen(args, pass_fds=(3, 4), preexec_fn=fds,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(self.to_r)
        os.close(self.from_w)
        self.buf = b""
        self.next_id = 0
        self.events = []

    def _read(self, timeout):
        end = time.monotonic() + timeout
        while b"\0" not in self.buf:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer")
            r, _, _ = select.select([self.from_r], [], [], left)
            if r:
                chunk = os.read(self.from_r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method, params=None, session=None, timeout=60):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.to_w, json.dumps(msg).encode() + b"\0")
        while True:
            m = self._read(timeout)
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]
            self.events.append(m)

    def wait_event(self, method, timeout=60):
        for i, m in enumerate(self.events):
            if m.get("method") == method:
                return self.events.pop(i)
        while True:
            m = self._read(timeout)
            if m.get("method") == method:
                return m
            self.events.append(m)

    def load(self, path, screenshot=None, settle=0.5, at=None, expr=None):
        """Open a page; `expr` (JavaScript) is evaluated after load, its value in ["eval"]."""
        url = "file://" + os.path.abspath(path)
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        s = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.send(f"{domain}.enable", session=s)
        self.events.clear()
        self.send("Page.navigate", {"url": url}, session=s)
        self.wait_event("Page.loadEventFired")
        time.sleep(settle)  # anything the page would do after load
        values = json.loads(self.send("Runtime.evaluate", {"expression": EXTRACT, "returnByValue": True},
                                      session=s)["result"]["value"])
        title = self.send("Runtime.evaluate", {"expression": "document.title", "returnByValue": True},
                          session=s)["result"]["value"]
        figures = self.send("Runtime.evaluate", {"expression": FIGURES, "returnByValue": True},
                            session=s)["result"]["value"]
        extra = None
        if expr:
            extra = self.send("Runtime.evaluate", {"expression": expr, "returnByValue": True},
                              session=s)["result"].get("value")
        png = None
        if screenshot:
            if at:  # start the picture at this element
                self.send("Runtime.evaluate", {"expression": f"document.getElementById({json.dumps(at)}).scrollIntoView()"},
                          session=s)
                time.sleep(0.2)
            png = base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"}, session=s)["data"])
            with open(screenshot, "wb") as f:
                f.write(png)
        # drain what arrived meanwhile
        self.send("Runtime.evaluate", {"expression": "1"}, session=s)
        ev = [m for m in self.events if m.get("sessionId") == s]
        self.events.clear()
        self.send("Target.closeTarget", {"targetId": target})
        console = [m["params"] for m in ev if m.get("method") == "Runtime.consoleAPICalled"]
        return {
            "url": url,
            "title": title,
            "values": values,
            "figures": json.loads(figures),
            "console": [(c["type"], " ".join(str(a.get("value", a.get("description", ""))) for a in c["args"]))
                        for c in console],
            "exceptions": [m["params"]["exceptionDetails"] for m in ev if m.get("method") == "Runtime.exceptionThrown"],
            "log": [(m["params"]["entry"]["level"], m["params"]["entry"]["text"]) for m in ev
                    if m.get("method") == "Log.entryAdded"],
            "requests": [m["params"]["request"]["url"] for m in ev if m.get("method") == "Network.requestWillBeSent"],
            "png": png,
            "eval": extra,
        }

    def close(self):
        try:
            self.send("Browser.close", timeout=10)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self.to_w)
        os.close(self.from_r)
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def main():
    import argparse
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("page")
    p.add_argument("--screenshot")
    p.add_argument("--width", type=int, default=1100)
    p.add_argument("--height", type=int, default=2400)
    p.add_argument("--at", help="id of the element the screenshot starts at")
    a = p.parse_args()
    with Browser(width=a.width, height=a.height) as b:
        r = b.load(a.page, screenshot=a.screenshot, at=a.at)
    print(json.dumps({k: r[k] for k in ("title", "console", "exceptions", "log", "requests")}, indent=1))
    print(f"{len(r['values'])} data-k values, {len(r['figures'])} figures", file=sys.stderr)
    bad = r["console"] or r["exceptions"] or [x for x in r["log"] if x[0] == "error"] or \
        [u for u in r["requests"] if u != r["url"]]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
