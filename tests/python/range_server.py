"""A local HTTP server for DATASET http(s):// tests and bench/http_remote.py: Python's ThreadingHTTPServer
on 127.0.0.1 answering GET with single Range requests (206 + Content-Range, If-Range against an
ETag made from the file's size and mtime, as nginx makes it), and counting what it sends.

Knobs (attributes of `Server.knobs`, changeable while it runs):
- latency: seconds slept before each answer;
- throttle: bytes per second per connection (0: unlimited);
- fail_first: answer 503 to this many requests first;
- cut_first / cut_after: cut the body of this many 206 answers after `cut_after` bytes
  (the connection closed, as a reset would);
- ignore_range: answer 200 and the whole file to every request;
- change_after: once this many body bytes were sent, the file is rewritten (new size, new ETag);
- missing: answer 404 to every request;
- redirect: a path answered 302 to the file's path;
- multirange: answer `bytes=a-b,c-d,...` with multipart/byteranges, as nginx and Apache do
  (False: only the first range, a plain 206, as some object stores do; "whole": 200 and
  the whole file).
"""

import os
import threading
import time
from email.utils import formatdate
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


STEP = 16 << 10


def file_pieces(f, n):
    """n bytes of f from where it stands, STEP at a time (fewer if the file ends first)."""
    while n > 0:
        piece = f.read(min(STEP, n))
        if not piece:
            return
        n -= len(piece)
        yield piece


class Knobs:
    def __init__(self):
        self.latency = 0.0
        self.throttle = 0
        self.fail_first = 0
        self.cut_first = 0
        self.cut_after = 0
        self.ignore_range = False
        self.change_after = None
        self.missing = False
        self.redirect = None
        self.multirange = True


class Stats:
    def __init__(self):
        self.lock = threading.Lock()
        self.bytes = 0
        self.requests = 0
        self.in_flight = 0
        self.max_in_flight = 0
        self.ranges = []
        self.multi_requests = 0

    def __repr__(self):
        return f"Stats(bytes={self.bytes}, requests={self.requests}, max_in_flight={self.max_in_flight})"


def parse_ranges(h, size):
    """`bytes=a-b,c-d` -> [(first, last), ...] inclusive, None (no Range) or "unsatisfiable"."""
    if not h or not h.startswith("bytes="):
        return None
    out = [parse_range("bytes=" + r.strip(), size) for r in h[6:].split(",")]
    if any(r is None for r in out):
        return None
    ok = [r for r in out if r != "unsatisfiable"]
    return ok or "unsatisfiable"


def parse_range(h, size):
    """`bytes=a-b` / `bytes=a-` / `bytes=-n` -> (first, last) inclusive, or None."""
    if not h or not h.startswith("bytes=") or "," in h:
        return None
    a, _, b = h[6:].strip().partition("-")
    if a == "":
        n = int(b)
        return (max(0, size - n), size - 1) if n > 0 else None
    a = int(a)
    b = int(b) if b else size - 1
    if a >= size or b < a:
        return "unsatisfiable"
    return (a, min(b, size - 1))


class Server:
    """Serves `path` at `/<name>`; start() in a thread, stop() to shut down."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.name = "/" + self.path.name
        self.knobs = Knobs()
        self.stats = Stats()
        self.changed = False
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            # As nginx and Apache do: without it, a small body after its headers waits ~40 ms
            # for the client's delayed ACK (Nagle), and every small range costs that.
            disable_nagle_algorithm = True

            def log_message(self, *a):
                pass

            def do_GET(self):
                server.handle(self)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}{self.name}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()

    def etag(self):
        st = self.path.stat()
        return f'"{st.st_mtime_ns:x}-{st.st_size:x}"', formatdate(st.st_mtime, usegmt=True)

    def handle(self, h):
        k, s = self.knobs, self.stats
        with s.lock:
            s.requests += 1
            n = s.requests
            s.in_flight += 1
            s.max_in_flight = max(s.max_in_flight, s.in_flight)
        try:
            if k.latency:
                time.sleep(k.latency)
            self.answer(h, k, s, n)
        except (BrokenPipeError, ConnectionResetError):
            pass
        finally:
            with s.lock:
                s.in_flight -= 1

    def answer(self, h, k, s, n):
        if k.redirect and h.path == k.redirect:
            h.send_response(302)
            h.send_header("Location", self.name)
            h.send_header("Content-Length", "0")
            h.end_headers()
            return
        if k.missing or h.path != self.name:
            return self.status(h, 404)
        if n <= k.fail_first:
            return self.status(h, 503)
        size = self.path.stat().st_size
        etag, modified = self.etag()
        rng = None if k.ignore_range else parse_ranges(h.headers.get("Range"), size)
        if_range = h.headers.get("If-Range")
        if rng is not None and if_range and if_range not in (etag, modified):
            rng = None
        if isinstance(rng, list) and len(rng) > 1:
            if k.multirange is True:
                return self.multipart(h, rng, size, etag, modified, s)
            rng = None if k.multirange == "whole" else rng[0]
        elif isinstance(rng, list):
            rng = rng[0]
        if rng == "unsatisfiable":
            h.send_response(416)
            h.send_header("Content-Range", f"bytes */{size}")
            h.send_header("Content-Length", "0")
            h.end_headers()
            return
        cut = None
        if rng is None:
            h.send_response(200)
            a, n = 0, size
        else:
            a, b = rng
            n = b + 1 - a
            h.send_response(206)
            h.send_header("Content-Range", f"bytes {a}-{b}/{size}")
            with s.lock:
                s.ranges.append((a, b + 1))
                if k.cut_first > 0:
                    k.cut_first -= 1
                    cut = k.cut_after
        h.send_header("Content-Length", str(n))
        h.send_header("Content-Type", "application/zip")
        h.send_header("ETag", etag)
        h.send_header("Last-Modified", modified)
        h.send_header("Accept-Ranges", "bytes")
        if cut is not None:
            h.send_header("Connection", "close")
        h.end_headers()
        if cut is not None:
            n = min(n, cut)
        # Read from the file as it is sent: a whole-file answer to curl or aria2c's ranges over a
        # benchmark's 5 GB archive stays a buffer's worth of memory.
        with open(self.path, "rb") as f:
            f.seek(a)
            self.send(h, file_pieces(f, n), k, s)
        if cut is not None:
            h.close_connection = True

    def multipart(self, h, rng, size, etag, modified, s):
        """Several ranges: multipart/byteranges, as nginx writes it."""
        boundary = "00000000000000000036"
        out = []
        with open(self.path, "rb") as f:
            for a, b in rng:
                f.seek(a)
                out.append(f"\r\n--{boundary}\r\nContent-Type: application/zip\r\n"
                           f"Content-Range: bytes {a}-{b}/{size}\r\n\r\n".encode())
                out.append(f.read(b + 1 - a))
        out.append(f"\r\n--{boundary}--\r\n".encode())
        body = b"".join(out)
        with s.lock:
            s.multi_requests += 1
            s.ranges.extend((a, b + 1) for a, b in rng)
        h.send_response(206)
        h.send_header("Content-Type", f"multipart/byteranges; boundary={boundary}")
        h.send_header("Content-Length", str(len(body)))
        h.send_header("ETag", etag)
        h.send_header("Last-Modified", modified)
        h.end_headers()
        self.send(h, (body[i:i + STEP] for i in range(0, len(body), STEP)), self.knobs, s)

    def send(self, h, pieces, k, s):
        t0 = time.monotonic()
        sent = 0
        for piece in pieces:
            h.wfile.write(piece)
            sent += len(piece)
            with s.lock:
                s.bytes += len(piece)
                change = k.change_after is not None and s.bytes >= k.change_after and not self.changed
                if change:
                    self.changed = True
            if change:
                # Another version of the file: longer, and a new mtime (so a new ETag).
                # Written beside it and renamed over, as a new upload lands: an answer being sent
                # goes on reading the old file it opened.
                new = self.path.with_name(self.path.name + ".new")
                new.write_bytes(self.path.read_bytes() + b"\0" * 4096)
                st = self.path.stat()
                os.utime(new, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
                os.replace(new, self.path)
            if k.throttle:
                ahead = sent / k.throttle - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)

    def status(self, h, code):
        h.send_response(code)
        h.send_header("Content-Length", "0")
        h.end_headers()
