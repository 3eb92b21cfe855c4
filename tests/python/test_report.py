"""`calvin-tool report` (docs/report.md): the page opened in a real headless browser (Debian's
chromium through its DevTools protocol, tests/python/browser.py) has no console error, no
exception and no network request but its own file, every figure has an accessible title, and the
numbers in the page equal `info --json`, `stats --split NAME`, numpy's `np.histogram` over the
frames numpy itself reads, and the windows and few-shot files of the folder. Bad input fails
like every other command, and an earlier report stays as it was."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import calvin_numpy as cn
from browser import Browser, chromium
from conftest import FIXTURES, SIM_SAMPLE, tool_path

EXE = str(tool_path())
STATS = ["count", "mean", "std", "min", "q01", "q10", "q50", "q90", "q99", "max"]


def run(*args):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=300)


def ok(*args):
    p = run(*args)
    assert p.returncode == 0, f"calvin-tool {' '.join(map(str, args))}: {p.stderr}"
    return p


@pytest.fixture(scope="module")
def browser():
    if not chromium():
        pytest.skip("chromium not on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    with Browser() as b:
        yield b


def numpy_columns(root):
    """{split: {column: values}} of RO, SO (by colour) and relative actions, read by numpy from the npz."""
    ro = ["tcp_pos_x", "tcp_pos_y", "tcp_pos_z", "tcp_euler_x", "tcp_euler_y", "tcp_euler_z", "gripper_width",
          *[f"arm_joint_{j}" for j in range(7)], "gripper_action"]
    so = ["sliding_door", "drawer", "button", "switch", "lightbulb", "green_light"] + [
        f"{c}_block_{k}" for c in ("red", "blue", "pink") for k in
        ("pos_x", "pos_y", "pos_z", "euler_x", "euler_y", "euler_z")]
    rel = [f"rel_action_{k}" for k in ("pos_x", "pos_y", "pos_z", "euler_x", "euler_y", "euler_z", "gripper")]
    out = {}
    for name, folder in cn.splits(root).items():
        rows = []
        eps, scenes = cn.episodes(folder)
        for (s, e), sc in zip(eps, scenes):
            for f in range(s, e + 1):
                fr = cn.frame(folder, f)
                rows.append(np.concatenate([fr["robot_obs"], cn.so(fr["scene_obs"], sc), fr["rel_actions"]]))
        m = np.array(rows)
        out[name] = {c: m[:, j] for j, c in enumerate(ro + so + rel)}
    return out


def values(page):
    return {v["k"]: v for v in page["values"]}


def check_page(page):
    """What every report must do in the browser."""
    assert page["console"] == [], page["console"]
    assert page["exceptions"] == [], page["exceptions"]
    assert [e for e in page["log"] if e[0] in ("error", "warning")] == [], page["log"]
    assert page["requests"] == [page["url"]], f"network requests besides the page itself: {page['requests']}"
    assert page["title"].startswith("CALVIN dataset report")
    assert len(page["figures"]) >= 6
    for role, title, width in page["figures"]:
        assert role == "img" and title.strip(), (role, title)
        assert width > 100, f"figure {title!r} drawn {width} px wide"


def check_numbers(page, info, stats_by_split, columns):
    v = values(page)
    for s in info["splits"]:
        n = s["name"]
        assert v[f"summary.{n}.frames"]["text"] == str(s["frames"])
        assert v[f"summary.{n}.episodes"]["text"] == str(s["episodes"])
        assert v[f"summary.{n}.gaps"]["text"] == str(len(s["gaps"]))
        assert v[f"summary.{n}.stray_frames"]["text"] == str(len(s["stray_frames"]))
        assert v[f"summary.{n}.npz_files"]["text"] == str(s["npz_files"])
        lang = next(l for l in s["lang_folders"] if l["name"] == "lang_annotations")
        assert v[f"summary.{n}.annotations"]["text"] == str(lang["annotations"])
        assert v[f"summary.{n}.tasks"]["text"] == str(sum(t["annotations"] > 0 for t in lang["tasks"]))
        for t in lang["tasks"]:
            assert v[f"tasks.{n}.{t['task']}"]["text"] == str(t["annotations"]), t
        # by scene: the annotation's recording's scene, summing to the task's total
        for t in lang["tasks"]:
            by_scene = sum(int(v[f"tasks.{n}.{t['task']}.{sc}"]["text"]) for sc in "ABCD")
            assert by_scene == t["annotations"], t
        for e in s["episode_list"]:
            assert v[f"recording.{n}.{e['index']}.first"]["text"] == str(e["first_frame"])
            assert v[f"recording.{n}.{e['index']}.frames"]["text"] == str(e["length"])
    checked = 0
    for n, st in stats_by_split.items():
        for col, summary in st["columns"].items():
            if f"stats.{n}.{col}.mean" not in v:
                continue  # actions and scene diffs are in stats.json, not in the report
            for k in STATS:
                cell = v[f"stats.{n}.{col}.{k}"]
                got = int(cell["text"]) if k == "count" else float(cell["v"])
                assert got == summary[k], (n, col, k, got, summary[k])  # exact
            checked += 1
            h = v[f"hist.{n}.{col}"]
            counts, edges = np.histogram(columns[n][col], bins=40)
            assert [int(c) for c in h["counts"].split()] == counts.tolist(), (n, col)
            assert [float(e) for e in h["edges"].split()] == edges.tolist(), (n, col)
    assert checked == 46 * len(stats_by_split), checked
    scenes = {e["scene"] for s in info["splits"] for e in s["episode_list"]}
    if len(scenes) == 1:
        # one scene with fewer frames than the point budget: every frame is drawn, so the top view's
        # ranges are numpy's over all splits
        (sc,) = scenes
        frames = sum(s["frames"] for s in info["splits"])
        for obj, col in (("TCP", "tcp_pos"), ("red block", "red_block_pos"), ("pink block", "pink_block_pos")):
            assert v[f"tracks.{sc}.{obj}.points"]["text"] == str(frames)
            for axis in "xy":
                allv = np.concatenate([columns[n][f"{col}_{axis}"] for n in columns])
                assert float(v[f"tracks.{sc}.{obj}.{axis}_min"]["v"]) == allv.min()
                assert float(v[f"tracks.{sc}.{obj}.{axis}_max"]["v"]) == allv.max()
    return v


def stats_of(root, split, tmp):
    out = tmp / f"stats-{split}"
    ok("stats", root, "--out", out, "--split", split, "--quiet")
    return json.loads((out / "stats.json").read_text())


@pytest.mark.parametrize("name", ["mini_D", "cluster", "sim_sample"])
def test_the_report_in_a_real_browser_matches_info_stats_and_numpy(browser, name, cluster_data, tmp_path):
    root = {"mini_D": FIXTURES / "mini_D", "cluster": cluster_data, "sim_sample": SIM_SAMPLE}[name]
    if name == "sim_sample" and not SIM_SAMPLE.is_dir():
        pytest.skip(f"CALVIN simulator sample not found at {SIM_SAMPLE} (set CALVIN_SIM_SAMPLE)")
    html = tmp_path / "report.html"
    p = ok("report", root, "--out", html)
    assert f"wrote {html}" in p.stderr
    info = json.loads(ok("info", root, "--json").stdout)
    splits = [s["name"] for s in info["splits"]]
    stats = {s: stats_of(root, s, tmp_path) for s in splits}
    page = browser.load(html)
    check_page(page)
    if name == "cluster":
        # 3,000 frames: numpy over our Parquet of them (itself checked against the npz elsewhere)
        ok("convert", root, "--out", tmp_path / "pq", "--to", "parquet", "--quiet")
        tables = {s: pq.read_table(tmp_path / "pq" / "parquet" / "frames" / f"split={s}") for s in splits}
        columns = {s: {c: t.column(c).to_numpy() for c in t.column_names} for s, t in tables.items()}
    else:
        columns = numpy_columns(root)
    check_numbers(page, info, stats, columns)
    text = html.read_text()
    assert "<script" not in text and not re.search(r"""(src|href)\s*=\s*["'](?!#)""", text)
    assert len(text) < 3 << 20


def test_a_converted_folder_shows_its_windows_and_few_shot_splits_and_the_same_numbers(browser, tmp_path):
    out = tmp_path / "out"
    ok("convert", FIXTURES / "mini_D", "--out", out, "--quiet")
    ok("windows", out, "--out", out, "--unlabeled-len", 32, "--stride", 32, "--quiet")
    ok("split", out, "--out", out, "--n", 1, "--n", 2, "--allow-short", "--quiet")
    html = {}
    for name, src in (("calvin", FIXTURES / "mini_D"), ("parquet", out), ("mcap", out / "mcap")):
        html[name] = tmp_path / f"{name}.html"
        ok("report", src, "--out", html[name], "--quiet")
    page = browser.load(html["parquet"])
    check_page(page)
    v = values(page)
    feats = json.loads((out / "windows" / "features.json").read_text())
    for split, c in feats["counts"].items():
        assert v[f"windows.{split}.labeled"]["text"] == str(c["labeled"])
        assert v[f"windows.{split}.unlabeled"]["text"] == str(c["unlabeled"])
    for n in (1, 2):
        f = json.loads((out / "splits" / f"fewshot_n{n}_seed0.json").read_text())
        assert v[f"splits.fewshot_n{n}_seed0.windows"]["text"] == str(len(f["window_ids"]))
        assert v[f"splits.fewshot_n{n}_seed0.short"]["text"] == str(len(f["short_tasks"]))
    ev = json.loads((out / "splits" / "eval.json").read_text())
    assert v["splits.eval.windows"]["text"] == str(len(ev["window_ids"]))
    # the same numbers from CALVIN's npz, our Parquet and our MCAP (the source line aside)
    def numbers(p):
        return [x for x in re.findall(r'data-k="([^"]+)"[^>]*?(?:data-v="([^"]*)")?[^>]*>([^<]*)<', p.read_text())
                if re.match(r"(stats|hist|summary\.[a-z]+\.(frames|episodes|annotations)|tasks|tracks)\.", x[0])]
    base = numbers(html["calvin"])
    assert len(base) > 500
    assert numbers(html["parquet"]) == base
    assert numbers(html["mcap"]) == base


def test_the_harness_catches_console_errors_exceptions_and_network_requests(browser, tmp_path):
    """The browser checks above can fail: a page that logs, throws and fetches is caught."""
    html = tmp_path / "report.html"
    ok("report", FIXTURES / "mini_D", "--out", html, "--quiet")
    bad = tmp_path / "bad.html"
    bad.write_text(html.read_text().replace(
        "</body>", '<img src="http://127.0.0.1:9/x.png"><script>console.error("boom"); '
                   'undefinedFunction();</script></body>'))
    page = browser.load(bad)
    assert ("error", "boom") in page["console"]
    assert page["exceptions"] and "undefinedFunction" in json.dumps(page["exceptions"])
    assert "http://127.0.0.1:9/x.png" in page["requests"]
    with pytest.raises(AssertionError):
        check_page(page)


def test_bad_input_fails_clearly_and_an_earlier_report_stays(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(FIXTURES / "mini_D", data)
    html = tmp_path / "r" / "report.html"
    ok("report", data, "--out", html, "--quiet")
    before = html.read_bytes()
    # without --force an earlier report is refused
    p = run("report", data, "--out", html)
    assert p.returncode == 2 and "--force replaces it" in p.stderr and str(html) in p.stderr, p.stderr
    # a truncated frame: an error naming it, exit 2, the old report as it was, no temp file left
    f = data / "training" / "episode_0000120.npz"
    f.write_bytes(f.read_bytes()[:-300])
    p = run("report", data, "--out", html, "--force")
    assert p.returncode == 2 and "episode_0000120.npz" in p.stderr and "panick" not in p.stderr, p.stderr
    assert html.read_bytes() == before
    assert sorted(os.listdir(html.parent)) == ["report.html"]
    # --skip-bad reports it and leaves it out of the numbers
    ok("report", data, "--out", html, "--force", "--skip-bad", "--quiet")
    text = html.read_text()
    assert "episode_0000120.npz" in text and 'data-k="problems"' in text
    full = re.search(r'data-k="stats\.training\.tcp_pos_x\.count">(\d+)<', before.decode()).group(1)
    cut = re.search(r'data-k="stats\.training\.tcp_pos_x\.count">(\d+)<', text).group(1)
    assert int(cut) < int(full)
    # an --out that is a folder, or not an .html file (it could be a dataset's own file)
    for out, msg in ((tmp_path / "r", "is a folder"), (data / "training" / "episode_0000121.npz", ".html")):
        p = run("report", data, "--out", out, "--force", "--skip-bad")
        assert p.returncode == 2 and msg in p.stderr, p.stderr
    assert (data / "training" / "episode_0000121.npz").stat().st_size > 1000
    # not a dataset at all
    p = run("report", tmp_path / "nothing", "--out", tmp_path / "x.html")
    assert p.returncode == 2 and "does not exist" in p.stderr and not (tmp_path / "x.html").exists()
