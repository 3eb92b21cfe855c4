"""Our MCAP in Lichtblick, the open-source Foxglove Studio (issue 26): the web app built in
../shared/tools/lichtblick, served on 127.0.0.1, opened in Debian's headless chromium through
Playwright (from PyPI; no browser download), as a Foxglove user opens a file. The blocks, which
Lichtblick cannot draw as VoxelGrids, are drawn from /scene/blocks (SceneUpdate cubes): the topic is
listed in the 3D panel, and hiding it changes the panel's picture; no page error."""

import io
import json
import os
import shutil
import socket
import subprocess
import sys
import tarfile
import time
import urllib.parse

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import FIXTURES, tool_path

LICHTBLICK = FIXTURES.parent.parent / "shared" / "tools" / "lichtblick"
EXE = str(tool_path())


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lichtblick(tmp_path_factory):
    if not (LICHTBLICK / "web.tar.gz").is_file():
        pytest.skip(f"Lichtblick's build is not at {LICHTBLICK} (../shared/tools/lichtblick beside the checkout)")
    if not shutil.which("chromium"):
        pytest.skip("chromium not on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    pw = pytest.importorskip("playwright.sync_api", reason="playwright (tests/python/requirements.txt)")
    root = tmp_path_factory.mktemp("lichtblick")
    with tarfile.open(LICHTBLICK / "web.tar.gz") as t:
        t.extractall(root / "app", filter="data")
    app = next(p.parent for p in (root / "app").rglob("index.html"))
    data = root / "data"
    data.mkdir()
    servers, ports = [], []
    for folder in (app, data):
        port = free_port()
        servers.append(subprocess.Popen([sys.executable, str(LICHTBLICK / "serve.py"), str(port), str(folder)],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        ports.append(port)
    for port in ports:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
    try:
        with pw.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=shutil.which("chromium"), headless=True,
                                        args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                              "--ignore-gpu-blocklist", "--no-sandbox"])
            yield {"browser": browser, "app": f"http://127.0.0.1:{ports[0]}/",
                   "data_url": f"http://127.0.0.1:{ports[1]}/", "data": data}
            browser.close()
    finally:
        for s in servers:  # stopped by PID
            s.kill()
            s.wait()


def layout(path, blocks_visible):
    subprocess.run([sys.executable, str(LICHTBLICK / "make_layout.py"), str(path)], check=True, capture_output=True)
    doc = json.loads(path.read_text())
    for k, cfg in doc["configById"].items():
        if k.startswith("3D!"):
            cfg["topics"]["/scene/blocks"] = {"visible": blocks_visible}
    path.write_text(json.dumps(doc))


def open_in_lichtblick(lb, mcap_name, layout_name, seek):
    page = lb["browser"].new_context(viewport={"width": 1600, "height": 1000}).new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    url = lb["app"] + "?" + urllib.parse.urlencode({
        "ds": "remote-file", "ds.url": lb["data_url"] + mcap_name,
        "layoutUrl": lb["data_url"] + layout_name, "time": seek})
    page.goto(url, wait_until="load", timeout=120000)
    panel = page.locator(".mosaic-window").first
    panel.wait_for(timeout=60000)
    # the 3D panel's settings tree lists the topics it can draw once the data has loaded
    settings_text = ""
    for _ in range(60):
        page.wait_for_timeout(1000)
        try:
            panel.locator("button[title='Settings']").first.click(timeout=2000)
            page.wait_for_timeout(500)
            settings_text = page.inner_text("body")
        except Exception:
            continue
        if "/scene/blocks" in settings_text and "/scene/tcp_path" in settings_text:
            break
    page.wait_for_timeout(3000)  # the scene drawn at the seek
    shot = panel.screenshot()
    page.context.close()
    return settings_text, shot, errors


def test_lichtblick_draws_the_blocks_from_scene_update_cubes(lichtblick, tmp_path):
    from PIL import Image
    sample = os.environ.get("CALVIN_SIM_SAMPLE")
    src = sample if sample and os.path.isdir(sample) else FIXTURES / "mini_D"
    out = tmp_path / "o"
    r = subprocess.run([EXE, "convert", str(src), "--out", str(out), "--to", "mcap", "--splits", "training", "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    mcap = sorted((out / "mcap" / "training").glob("*.mcap"))[0]
    shutil.copy(mcap, lichtblick["data"] / mcap.name)
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic: reader.get_summary().schemas[c.schema_id].name for c in reader.get_summary().channels.values()}
        start = reader.get_summary().statistics.message_start_time
    assert topics["/scene/blocks"] == "foxglove.SceneUpdate"
    seek = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime((start + 500_000_000) // 10**9)) + \
        ".%09dZ" % ((start + 500_000_000) % 10**9)
    for name, visible in (("with.json", True), ("without.json", False)):
        layout(lichtblick["data"] / name, visible)
    text, shown, errors = open_in_lichtblick(lichtblick, mcap.name, "with.json", seek)
    assert not errors, errors
    # Lichtblick lists the cube topic (and, having no VoxelGrid, not the voxel ones)
    assert "/scene/blocks" in text, text[:3000]
    _, hidden, errors = open_in_lichtblick(lichtblick, mcap.name, "without.json", seek)
    assert not errors, errors
    a = np.asarray(Image.open(io.BytesIO(shown)).convert("RGB"), dtype=np.int16)
    b = np.asarray(Image.open(io.BytesIO(hidden)).convert("RGB"), dtype=np.int16)
    assert a.shape == b.shape
    changed = (np.abs(a - b).sum(axis=2) > 60).sum()
    print(f"lichtblick: {changed} of {a.shape[0] * a.shape[1]} pixels of the close 3D view differ with the blocks shown")
    # the three blocks are a few hundred pixels of the close 3D view, in their colours
    assert changed > 200, f"{changed} pixels differ with the blocks shown"
    red = ((a[..., 0] > 180) & (a[..., 1] < 80) & (a[..., 2] < 80)).sum() - \
        ((b[..., 0] > 180) & (b[..., 1] < 80) & (b[..., 2] < 80)).sum()
    assert red > 20, f"the red block adds {red} red pixels"
