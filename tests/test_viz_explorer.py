"""The HTML explorer in headless Chromium (Debian's ``chromium`` package), driven over the DevTools protocol.

The page must load without console errors; a real mouse click on a node lists that node's entries; the
search box finds a known instruction; a screenshot lands in test-artifacts/. Nothing is installed here:
``make setup`` installs chromium (``apt-get install -y chromium``); without it the test skips.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest

from echo_vla.viz.demo import demo_snapshot
from echo_vla.viz.explorer import write_explorer

websockets_sync = pytest.importorskip("websockets.sync.client")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--remote-debugging-port=0", "--window-size=1400,900",
]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="chromium is not installed (Debian: apt-get install -y chromium); the explorer browser test needs it",
    ),
]


class DevTools:
    """A minimal Chrome DevTools Protocol client over one page session (flattened target attach)."""

    def __init__(self, ws_url: str) -> None:
        self.ws = websockets_sync.connect(ws_url, max_size=64 * 2**20, open_timeout=20)
        self.next_id = 0
        self.events: list[dict] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def call(self, method: str, params: dict | None = None, *, page: bool = False, timeout: float = 30.0) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if page:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            if "method" in reply:
                self.events.append(reply)

    def page(self, method: str, params: dict | None = None) -> dict:
        return self.call(method, params, page=True)

    def wait_event(self, name: str, timeout: float = 30.0) -> dict:
        for ev in self.events:
            if ev["method"] == name:
                return ev
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ev = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if "method" in ev:
                self.events.append(ev)
                if ev["method"] == name:
                    return ev
        raise TimeoutError(f"no {name} within {timeout} s")

    def js(self, expr: str):
        res = self.page("Runtime.evaluate", {"expression": expr, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in res:
            raise RuntimeError(f"JS error in {expr!r}: {res['exceptionDetails']}")
        return res["result"].get("value")

    def click(self, x: float, y: float) -> None:
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.page("Input.dispatchMouseEvent",
                      {"type": kind, "x": x, "y": y, "button": "left" if kind != "mouseMoved" else "none",
                       "clickCount": 1})

    def errors(self) -> list[str]:
        out = []
        for ev in self.events:
            p = ev.get("params", {})
            if ev["method"] == "Runtime.exceptionThrown":
                out.append(f"exception: {p['exceptionDetails'].get('text')} {p['exceptionDetails'].get('exception', {})}")
            elif ev["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(f"console.{p['type']}: {[a.get('value') for a in p.get('args', [])]}")
            elif ev["method"] == "Log.entryAdded" and p["entry"].get("level") == "error":
                out.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        return out

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def browser():
    profile = tempfile.mkdtemp(prefix="echo-viz-chromium-")
    proc = subprocess.Popen(
        [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    port_file = Path(profile) / "DevToolsActivePort"
    try:
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and len(port_file.read_text().splitlines()) >= 2):
            if proc.poll() is not None:
                pytest.fail(f"chromium exited with {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("chromium did not open its DevTools port within 60 s")
            time.sleep(0.1)
        port, path = port_file.read_text().splitlines()[:2]
        cdp = DevTools(f"ws://127.0.0.1:{port}{path}")
        yield cdp
        cdp.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(profile, ignore_errors=True)


def test_explorer_in_headless_chromium(browser: DevTools, tmp_path: Path) -> None:
    tree = demo_snapshot(300, seed=0)
    page = write_explorer(tree, tmp_path / "explorer.html", title="viz test bank")
    cdp = browser
    cdp.page("Runtime.enable")
    cdp.page("Log.enable")
    cdp.page("Page.enable")
    cdp.page("Emulation.setDeviceMetricsOverride", {"width": 1400, "height": 900, "deviceScaleFactor": 1, "mobile": False})
    cdp.page("Page.navigate", {"url": page.as_uri()})
    cdp.wait_event("Page.loadEventFired")
    assert cdp.js("document.title") == "viz test bank"
    # The page drew one cell per node of the first bands (none narrower than half a pixel here).
    drawn = cdp.js("Array.from(document.querySelectorAll('#chart .cell')).map(g => g.dataset.nodeId)")
    assert tree.root in drawn and len(drawn) > 10

    # Click (a real mouse event at its on-screen centre) the largest depth-1 node.
    node_id = max(tree.nodes[tree.root].children, key=lambda n: tree.nodes[n].size)
    node = tree.nodes[node_id]
    box = cdp.js(f"(() => {{ const r = document.querySelector('#chart .cell[data-node-id=\"{node_id}\"] rect')"
                 ".getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
    cdp.click(*box)
    shown = cdp.js("Array.from(document.querySelectorAll('#entries tr.entry')).map(tr => "
                   "[tr.dataset.entryId, tr.querySelector('td.instruction').textContent, tr.querySelector('td.subgoal').textContent])")
    rows = tree.subtree_rows(node_id)
    assert len(shown) == min(200, node.size) == min(200, len(rows))
    expected = {tree.entries.ids[r]: (tree.entries.instruction[r], tree.entries.subgoal[r]) for r in rows}
    for eid, ins, sg in shown:
        assert expected[eid] == (ins, sg)
    assert cdp.js("document.querySelector('#node-title').textContent") == tree.display_label(node_id)
    # Zoomed in: the clicked node now spans the top band and its children are drawn below it.
    top = cdp.js("Array.from(document.querySelectorAll('#chart .cell[data-depth=\"1\"]')).map(g => g.dataset.nodeId)")
    assert top == [node_id]
    if node.children:
        below = set(cdp.js("Array.from(document.querySelectorAll('#chart .cell[data-depth=\"2\"]')).map(g => g.dataset.nodeId)"))
        assert below <= set(node.children) and below

    # Search: type a known instruction; the result names it with its memory count.
    target = Counter(tree.entries.instruction).most_common()[-1][0]  # the rarest instruction
    n_target = sum(int(c) for ins, c in zip(tree.entries.instruction, tree.entries.count, strict=True) if ins == target)
    cdp.js("document.getElementById('search').focus()")
    cdp.page("Input.insertText", {"text": target[:18]})
    results = cdp.js("Array.from(document.querySelectorAll('#results li.result')).map(li => li.dataset.instruction)")
    assert target in results
    assert all(target[:18].lower() in r.lower() for r in results)
    meta = cdp.js(f"Array.from(document.querySelectorAll('#results li.result')).find(li => li.dataset.instruction === {json.dumps(target)})"
                  ".querySelector('.meta').textContent")
    assert meta.startswith(f"{n_target} memories")
    # Clicking the result selects a leaf that holds the instruction.
    cdp.js(f"Array.from(document.querySelectorAll('#results li.result')).find(li => li.dataset.instruction === {json.dumps(target)}).click()")
    listed = cdp.js("Array.from(document.querySelectorAll('#entries td.instruction')).map(td => td.textContent)")
    assert target in listed


    # The selected leaf also holds the searched instruction: it must still read as selected (solid black,
    # drawn last), while the other matches keep the dashed red outline.
    cdp.page("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": 1, "y": 1})  # no cell under the pointer
    leaf_id = cdp.js("document.querySelector('#chart .cell.selected').dataset.nodeId")
    styles = cdp.js(STYLES)
    assert styles[leaf_id]["cls"] == ["cell", "selected", "match"] and styles[leaf_id]["last"]
    assert (styles[leaf_id]["stroke"], styles[leaf_id]["dash"]) == ("rgb(0, 0, 0)", "none")
    others = [v for k, v in styles.items() if k != leaf_id and "match" in v["cls"]]
    plain = [v for v in styles.values() if v["cls"] == ["cell"]]
    assert others and plain
    assert all(v["stroke"] == "rgb(214, 39, 40)" and v["dash"] != "none" for v in others)
    assert all(v["stroke"] == "rgb(255, 255, 255)" for v in plain)
    assert_table_reads_cleanly(cdp)
    ARTIFACTS.mkdir(exist_ok=True)
    shot = cdp.page("Page.captureScreenshot", {"format": "png"})
    out = ARTIFACTS / "viz_explorer.png"
    out.write_bytes(base64.b64decode(shot["data"]))
    assert out.stat().st_size > 10_000

    # A 700 px window: the panel moves under the chart, which keeps (nearly) the window's width.
    cdp.page("Emulation.setDeviceMetricsOverride", {"width": 700, "height": 900, "deviceScaleFactor": 1, "mobile": False})
    cdp.js("window.dispatchEvent(new Event('resize'))")
    chart_w = cdp.js("document.getElementById('chart').getBoundingClientRect().width")
    panel = cdp.js("(() => { const c = document.getElementById('chart').getBoundingClientRect(), "
                   "p = document.getElementById('panel').getBoundingClientRect(); return [p.top - c.bottom, p.width]; })()")
    assert chart_w >= 640 and panel[0] >= 0 and panel[1] >= 640
    assert cdp.js("Math.max(...Array.from(document.querySelectorAll('#chart .cell rect')).map(r => "
                  "r.getBoundingClientRect().right))") <= 700
    assert_table_reads_cleanly(cdp)
    shot = cdp.page("Page.captureScreenshot", {"format": "png"})
    (ARTIFACTS / "viz_explorer_700px.png").write_bytes(base64.b64decode(shot["data"]))
    assert cdp.errors() == []


# Per drawn cell: its classes, the computed stroke of its rect, and whether it is the last one drawn.
STYLES = """(() => { const out = {}, cells = Array.from(document.querySelectorAll('#chart .cell'));
  cells.forEach((g, i) => { const cs = getComputedStyle(g.querySelector('rect'));
    out[g.dataset.nodeId] = {cls: Array.from(g.classList), stroke: cs.stroke, dash: cs.strokeDasharray,
                             last: i === cells.length - 1}; });
  return out; })()"""

# For each cell of the entries table: how far its text runs past the cell (the text's own extent, measured
# with a Range), and the gaps between the header texts.
TABLE_EXTENTS = """(() => { const over = [], gaps = [];
  document.querySelectorAll('#entries th, #entries td').forEach(c => {
    const r = document.createRange(); r.selectNodeContents(c);
    const t = r.getBoundingClientRect(), b = c.getBoundingClientRect();
    if (t.width) over.push([c.textContent, Math.max(t.right - b.right, b.left - t.left)]); });
  const th = Array.from(document.querySelectorAll('#entries th')).map(c => {
    const r = document.createRange(); r.selectNodeContents(c); return r.getBoundingClientRect(); });
  for (let i = 1; i < th.length; i++) gaps.push(th[i].left - th[i - 1].right);
  return [over, gaps]; })()"""


def assert_table_reads_cleanly(cdp: DevTools) -> None:
    """No text of the entries table crosses its cell's border; header texts keep >= 6 px apart."""
    over, gaps = cdp.js(TABLE_EXTENTS)
    assert len(over) > 10
    assert [t for t, o in over if o > 0.5] == []
    assert min(gaps) >= 6, gaps



# ---------------------------------------------------------------------------------------------- run report
def _demo_run(run: Path) -> dict:
    """A demo run folder as `echo-vla demo` leaves it: summary.json with every result section, the bank
    figures of a real tree with real search traces, then the result figures and report.html."""
    from echo_vla.viz.adapter import snapshot_from_tree
    from echo_vla.viz.demo import demo_traces, demo_tree
    from echo_vla.viz.report import render_figures, write_demo_figures
    from test_viz_results import synthetic_summary

    tree = demo_tree(300, seed=0)
    (run / "ablation").mkdir(parents=True)
    with (run / "ablation" / "traces.jsonl").open("w") as fh:
        for rec in demo_traces(tree, 24, seed=1):
            fh.write(json.dumps(rec) + "\n")
    summary = synthetic_summary()
    (run / "summary.json").write_text(json.dumps(summary))
    render_figures(snapshot_from_tree(tree), run / "figures", run=run / "ablation")
    written = write_demo_figures(run, summary)
    assert written[-1] == run / "report.html"
    return summary


def test_report_in_headless_chromium(browser: DevTools, tmp_path: Path) -> None:
    summary = _demo_run(tmp_path / "run")
    page = tmp_path / "run" / "report.html"
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "src=\"data:image/png;base64," in text
    figs = tmp_path / "run" / "figures"
    pngs = sorted(p.name for p in figs.glob("*.png"))
    cdp = browser
    cdp.events.clear()
    for domain in ("Runtime", "Log", "Page", "Network"):
        cdp.page(f"{domain}.enable")
    cdp.page("Emulation.setDeviceMetricsOverride", {"width": 1400, "height": 900, "deviceScaleFactor": 1, "mobile": False})
    cdp.page("Page.navigate", {"url": page.as_uri()})
    cdp.wait_event("Page.loadEventFired")
    # Every figure of the run is on the page, decoded; nothing was fetched but the page and its data URIs.
    shown = cdp.js("Array.from(document.querySelectorAll('figure')).map(f => [f.dataset.figure, "
                   "f.querySelector('img').complete && f.querySelector('img').naturalWidth > 0])")
    assert sorted(f"{name}.png" for name, _ in shown) == pngs and all(ok for _, ok in shown)
    assert len(pngs) == 11  # 4 of the tree and its searches, 7 of the results
    urls = [ev["params"]["request"]["url"] for ev in cdp.events if ev["method"] == "Network.requestWillBeSent"]
    assert urls and all(u == page.as_uri() or u.startswith("data:") for u in urls), urls
    assert cdp.js("document.querySelectorAll('[data-skipped]').length") == 0
    # The tables carry the numbers: every variant with its Wilson interval and episodes, the arms, the trials.
    tables = cdp.js("Array.from(document.querySelectorAll('table')).map(t => Array.from(t.rows).map(r => "
                    "Array.from(r.cells).map(c => c.textContent)))")
    variants = next(t for t in tables if t[0][:3] == ["variant", "success", "95% CI"])
    from echo_vla.viz.results import wilson_interval

    lo, hi = wilson_interval(0.8952, 105)
    assert variants[1:][2] == ["echo", "89.5%", f"{100 * lo:.1f}% - {100 * hi:.1f}%", "105", "2.0%", "70.0"]
    assert [r[0] for r in variants[1:]] == list(summary["variants"])
    arms = [t for t in tables if t[0][0] == "variant" and t[1:] and t[-1][0] == "echo" and t[-1][1] == "70.0%"]
    assert arms and arms[0][-1][2] == "60.0% - 78.0%"  # the run's own interval
    lifelong = next(t for t in tables if t[0][0] == "trial")
    assert len(lifelong) == 5 and lifelong[4][2] == "75.0% (55.0% - 90.0%)"
    trace = next(t for t in tables if "semantic keyframe" in t[0])
    assert len(trace) - 1 == 4  # one row per sub-goal stage of the episode (4 stages of 2 steps)
    # Nothing wider than the window, at 1400 px and at 700 px.
    assert cdp.js("document.documentElement.scrollWidth") <= 1400
    ARTIFACTS.mkdir(exist_ok=True)
    height = cdp.js("document.documentElement.scrollHeight")
    shot = cdp.page("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True,
                                               "clip": {"x": 0, "y": 0, "width": 1400, "height": height, "scale": 0.5}})
    (ARTIFACTS / "viz_report.png").write_bytes(base64.b64decode(shot["data"]))
    cdp.page("Emulation.setDeviceMetricsOverride", {"width": 700, "height": 900, "deviceScaleFactor": 1, "mobile": False})
    assert cdp.js("document.documentElement.scrollWidth") <= 700
    widest = cdp.js("Math.max(...Array.from(document.querySelectorAll('img')).map(i => i.getBoundingClientRect().right))")
    assert widest <= 700
    shot = cdp.page("Page.captureScreenshot", {"format": "png"})
    (ARTIFACTS / "viz_report_700px.png").write_bytes(base64.b64decode(shot["data"]))
    assert cdp.errors() == []
