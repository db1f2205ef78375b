"""report.html and its evidence cards (issue 24).

- The cause rules on hand-built tables (truth: the numbers the test put in them).
- The E3 sample log's page: the cards are the plants the test picks itself from the
  per-plant table, every card number equals the tables / metrics.json (rounded as the page
  prints them: 0.1 mm, 1 mm for metres shown with 3 decimals), the 227 mm plant's card names
  false detections and the registered plant the test finds by its own joins, every <img>
  file exists and decodes, the HTML is well formed (html5lib when installed, else a strict
  tag-balance check with html.parser).
- In headless Chromium (skips, naming what is missing, where it is absent): the test's copy
  of the page gets a small script (the report itself has none) that writes, after load, how
  many images failed and which elements reach past the viewport into a <pre>; Chromium's
  ``--dump-dom`` prints the DOM with it. A screenshot must not be blank. This needs no
  DevTools websocket client, only the browser's command line.
"""

from __future__ import annotations

import html.parser
import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from fieldeval.runs.evidence import RunTables, causes, plant_evidence

REPO = Path(__file__).resolve().parent.parent
E3 = REPO / "sample_logs" / "zhou2021_E3.mcap"
VOID = {"meta", "img", "br", "hr", "link", "input", "col", "area", "base", "embed", "source", "track", "wbr"}
SVG_VOID_OK = {"rect", "line", "polyline"}   # written as <rect ...></rect> or self-closed


# ---------------------------------------------------------------- hand-built tables

def _tables(*, weed: bool = True, trigger_speed: float = 1.0, valve_extra_ns: int = 0, shared: bool = False) -> RunTables:
    """One plant (id 0, row 0, y 1.00-1.20 m) on nozzle 0, travel s = y (true pose equals the
    odometry, 1 m/s), one band. With ``weed``: a registered plant 0 at y 0.80-0.86 m whose two
    detections overlap no surveyed box opens the band at 0.79 m (d_l = 210 mm)."""
    t_ns = np.arange(0, 3_000_000_001, 10_000_000)
    pose = pd.DataFrame({"t_ns": t_ns, "x_m": 0.0, "y_m": t_ns * 1e-9, "z_m": 0.0})
    odo = pd.DataFrame({"t_ns": t_ns, "s_m": t_ns * 1e-9})
    plants = pd.DataFrame({"plant_id": [0, 1], "row": [0, 0], "x_min_m": -0.1, "x_max_m": 0.1,
                           "y_min_m": [1.0, 1.25], "y_max_m": [1.2, 1.4]})
    band_start = 0.79 if weed else 0.99
    band_end = 1.41 if shared else 1.21
    dev = pd.DataFrame({"plant_id": [0, 1], "row": [0, 0], "sprayed": True, "n_bands": 1, "y_start_m": band_start,
                        "y_end_m": band_end, "d_l_mm": [1000 * (1.0 - band_start), 1000 * (1.25 - band_start)],
                        "d_u_mm": [1000 * (band_end - 1.2), 1000 * (band_end - 1.4)], "full_coverage": True,
                        "evaluated": True, "group": [0, 0 if shared else 1], "n_plants_in_group": 2 if shared else 1})
    on, off = int(band_start * 1e9), int(band_end * 1e9)
    bands = pd.DataFrame({"nozzle": [0], "t_on_ns": [on + valve_extra_ns * 0], "t_off_ns": [off + valve_extra_ns],
                          "y_start_m": [band_start], "y_end_m": [band_end]})
    intervals = pd.DataFrame({"nozzle": [0], "t_open_ns": [on - 50_000_000], "t_close_ns": [off - 30_000_000], "n_plants": [2]})
    keys = ([0] if weed else []) + [1]
    opens = ([on - 50_000_000] if weed else []) + [int(0.99e9) - 50_000_000]
    cmds = pd.DataFrame({"plant_key": keys, "nozzle": 0, "t_open_ns": opens, "t_close_ns": off - 30_000_000,
                         "late": False, "clipped_to_span": False})
    # registered plants: decision at t = 0.5 s (boom at 0.5 m), extents in travel s
    reg = pd.DataFrame({"plant_key": keys, "nozzle": 0, "n_observations": 2, "n_untruncated": 2,
                        "first_frame": [0, 1][-len(keys):], "last_frame": [1, 2][-len(keys):],
                        "trigger_frame": [1, 2][-len(keys):], "trigger_stamp_ns": 500_000_000,
                        "trigger_speed_m_s": trigger_speed, "x_min_m": -0.1, "x_max_m": 0.1,
                        "s_near_m": ([0.80] if weed else []) + [1.0], "s_far_m": ([0.86] if weed else []) + [1.2],
                        "s_near_all_m": ([0.80] if weed else []) + [1.0], "s_far_all_m": ([0.86] if weed else []) + [1.2]})
    # detections: frames 0-1 the weed's (no surveyed box there), frames 1-2 the plant's (on its box)
    det_frames = ([0, 1] if weed else []) + [1, 2]
    det_tracks = ([0, 0] if weed else []) + [1, 1]
    box = {True: (100.0, 10.0, 140.0, 30.0), False: (100.0, 100.0, 160.0, 200.0)}
    rows = [box[tr == 0 and weed] for tr in det_tracks]
    dets = pd.DataFrame({"frame_index": det_frames, "stamp_ns": [f * 100_000_000 for f in det_frames],
                         "x_min_px": [r[0] for r in rows], "y_min_px": [r[1] for r in rows],
                         "x_max_px": [r[2] for r in rows], "y_max_px": [r[3] for r in rows], "score": 0.9})
    gd = pd.DataFrame({"det_id": np.arange(len(dets)), "frame_index": det_frames, "truncated": False,
                       "s_near_m": [0.80 if tr == 0 and weed else 1.0 for tr in det_tracks]})
    tod = pd.DataFrame({"det_id": np.arange(len(dets)), "track": det_tracks if weed else [0, 0]})
    frames = pd.DataFrame({"frame_index": [0, 1, 2], "stamp_ns": [0, 100_000_000, 200_000_000], "width_px": 320,
                           "height_px": 240, "status": "ok", "n_detections": 1})
    gt_boxes = pd.DataFrame({"frame_stamp_ns": [100_000_000, 200_000_000], "plant_id": 0, "x_min_px": 100.0,
                             "y_min_px": 100.0, "x_max_px": 160.0, "y_max_px": 200.0, "truncated": False})
    events = pd.DataFrame({"nozzle": [0], "t_on_ns": bands["t_on_ns"], "t_off_ns": bands["t_off_ns"], "volume_l": [0.01]})
    t = {"evaluate.plant_deviations": dev, "read.gt_plants": plants, "footprint.bands": bands, "schedule.intervals": intervals,
         "schedule.commands": cmds, "register.plants": reg, "register.track_of_detection": tod,
         "localize.ground_detections": gd, "detect.detections": dets, "detect.frames": frames, "localize.odometry": odo,
         "actuate.events": events, "read.gt_pose": pose, "read.gt_boxes": gt_boxes}
    manifest = {"pipeline": {"resolved": {"schedule": {"speed_window_s": 0.2, "trigger_line_frac": 0.5},
                                          "register": {"min_observations": 2}}}}
    return RunTables(Path("."), {}, manifest, t)


def test_rule_false_detections_names_the_registered_plant_that_opened_the_band():
    ev = plant_evidence(_tables(), 0)
    assert ev["dev"]["d_l_mm"] == pytest.approx(210.0)      # 1.00 - 0.79 m, built so
    head = ev["causes"][0]
    assert head["rule"] == "false_detections"
    assert "registered plant 0" in head["text"] and "2 of its 2 detections" in head["text"]
    long = [c for c in ev["causes"] if c["rule"] == "long_registration"]
    assert long and "0 (200 mm)" in long[0]["text"]           # weed's near edge 0.80 m, plant's 1.00 m
    assert "read.gt_boxes" in head["evidence"]


def test_rule_speed_valve_shared_and_fallback():
    ev = plant_evidence(_tables(weed=False), 0)
    assert [c["rule"] for c in ev["causes"]] == ["none"]      # |d| = 10 mm, true speed used: nothing to explain
    assert ev["true_speed_m_s"] == pytest.approx(1.0, abs=1e-9)
    ev = plant_evidence(_tables(weed=False, trigger_speed=1.25), 0)
    speed = [c["text"] for c in ev["causes"] if c["rule"] == "speed"]
    assert speed == ["speed estimate off by +25 % (1.250 m/s used, 1.000 m/s true from the decision to the band start)"]
    ev = plant_evidence(_tables(weed=False, valve_extra_ns=60_000_000), 0)
    # planned: interval 0.94-1.18 s = 240 ms; replayed band 0.99-1.27 s = 280 ms -> 40 ms longer
    assert [c["text"] for c in ev["causes"] if c["rule"] == "valve_long"] == ["band too long: valve open 40 ms longer than planned"]
    ev = plant_evidence(_tables(weed=False, shared=True), 0)
    assert ev["causes"][0]["text"] == "band shared with plant 1"


def test_causes_of_an_unsprayed_plant_say_whether_it_was_registered():
    ev = plant_evidence(_tables(weed=False), 0)
    ev["dev"] = dict(ev["dev"], sprayed=False)
    assert causes(ev)[0]["rule"] == "missed" and "registered plant 1 overlaps it" in causes(ev)[0]["text"]
    ev["near_tracks"] = ev["near_tracks"].iloc[:0]
    assert "no registered plant of nozzle 0" in causes(ev)[0]["text"]


# ---------------------------------------------------------------- the E3 page

@pytest.fixture(scope="module")
def e3(tmp_path_factory):
    from fieldeval.run import run_log
    from fieldeval.runs.report import write_report

    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    root = tmp_path_factory.mktemp("report_html")
    run = run_log(E3, root / "e3", cache_dir=cache)
    write_report([str(run.out_dir)], root / "rep")
    return Path(run.out_dir), root / "rep" / "report.html"


class _Page(html.parser.HTMLParser):
    """Cards (``data-plant``) with their ``data-key`` cells, images, and a strict tag stack."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.errors, self.imgs, self.cards = [], [], [], {}
        self.card, self.key, self.cause = None, None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append((a.get("src"), self.card))
        if tag not in VOID:
            self.stack.append(tag)
        if "data-plant" in a:
            self.card = int(a["data-plant"])
            self.cards[self.card] = {"keys": {}, "imgs": 0}
        if self.card is not None and "data-key" in a:
            self.key = a["data-key"]
        if self.card is not None and "data-rule" in a:
            self.cards[self.card]["rule"] = a["data-rule"]
            self.cause = True

    def handle_startendtag(self, tag, attrs):
        if tag not in VOID | SVG_VOID_OK:
            self.errors.append(f"self-closed <{tag}/>")
        if tag == "img":
            self.handle_starttag(tag, attrs)

    def handle_endtag(self, tag):
        if tag in VOID:
            self.errors.append(f"end tag of void <{tag}>")
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.stack[-1] if self.stack else 'nothing'}>")
            return
        self.stack.pop()
        if tag == "section":
            self.card = None

    def handle_data(self, data):
        if self.card is not None and self.key is not None:
            self.cards[self.card]["keys"].setdefault(self.key, data.strip())
            self.key = None
        elif self.cause:
            self.cards[self.card]["cause"] = data.strip()
            self.cause = None


def _parse(page: Path) -> _Page:
    p = _Page()
    p.feed(page.read_text(encoding="utf-8"))
    p.close()
    return p


def test_e3_cards_are_the_worst_plants_and_their_numbers_equal_the_tables(e3):
    run_dir, page = e3
    dev = pd.read_parquet(run_dir / "tables" / "evaluate.plant_deviations.parquet")
    gt = pd.read_parquet(run_dir / "tables" / "read.gt_plants.parquet").set_index("plant_id")
    ev = dev[dev["evaluated"]]
    worst = ev.assign(w=np.maximum(ev["d_u_mm"].abs(), ev["d_l_mm"].abs())).nlargest(10, "w")["plant_id"].tolist()
    extra = ev.loc[~ev["sprayed"] | (ev["n_plants_in_group"] > 1), "plant_id"].tolist()
    p = _parse(page)
    assert set(p.cards) >= set(worst) | set(extra)
    d = dev.set_index("plant_id")
    for pid, card in p.cards.items():
        k = card["keys"]
        for col in ("d_l_mm", "d_u_mm"):
            assert k[col] == f"{d.loc[pid, col]:.1f}", (pid, col)        # printed to 0.1 mm
        for col in ("y_start_m", "y_end_m"):
            assert k[col] == f"{d.loc[pid, col]:.3f}", (pid, col)        # printed to 1 mm
        for col in ("y_min_m", "y_max_m"):
            assert k[col] == f"{gt.loc[pid, col]:.3f}", (pid, col)
        assert k["n_plants_in_group"] == str(int(d.loc[pid, "n_plants_in_group"]))
    m = json.loads((run_dir / "metrics.json").read_text())
    text = page.read_text()
    pooled = m["spray_deviation"]["pooled_mm"]
    for stat in ("AE", "ME", "RMSE"):
        assert f'<td data-key="{stat}" class="">{pooled[stat]:.1f}</td>' in text, stat


def test_e3_worst_plant_card_names_false_detections(e3):
    """By hand: plant 16 (row 2, 3.154-3.364 m) got a band from 2.927 m (d_l = 227 mm). The
    command that opened that band is the earliest of nozzle 2 inside the band's schedule
    interval; every detection of its registered plant overlaps no surveyed box of its frame
    (a grass tuft ahead of the plant, as its frame shows)."""
    run_dir, page = e3
    t = {n: pd.read_parquet(run_dir / "tables" / f"{n}.parquet") for n in
         ("evaluate.plant_deviations", "schedule.commands", "schedule.intervals", "register.plants",
          "register.track_of_detection", "localize.ground_detections", "detect.detections", "detect.frames", "read.gt_boxes")}
    dev = t["evaluate.plant_deviations"].set_index("plant_id")
    pid = int((dev["d_l_mm"].abs()).idxmax())
    assert pid == 16 and dev.loc[pid, "d_l_mm"] == pytest.approx(227.4, abs=0.05)
    iv = t["schedule.intervals"]
    iv = iv[(iv["nozzle"] == 2) & (iv["t_open_ns"] < 3.3e9 + 1.7e18) & (iv["t_close_ns"] > 3.3e9 + 1.7e18)].iloc[0]
    c = t["schedule.commands"]
    c = c[(c["nozzle"] == 2) & (c["t_open_ns"] >= iv["t_open_ns"]) & (c["t_close_ns"] <= iv["t_close_ns"])]
    opener = int(c.loc[c["t_open_ns"].idxmin(), "plant_key"])
    reg = t["register.plants"].set_index("plant_key").loc[opener]
    gd = t["localize.ground_detections"].merge(t["register.track_of_detection"], on="det_id")
    cand = gd.groupby("track").filter(lambda g: g["frame_index"].min() == reg["first_frame"] and len(g) == reg["n_observations"])
    det = t["detect.detections"].iloc[cand["det_id"].to_numpy()]
    stamps = t["detect.frames"].set_index("frame_index")["stamp_ns"]
    for _, r in det.iterrows():
        g = t["read.gt_boxes"][t["read.gt_boxes"]["frame_stamp_ns"] == stamps[r["frame_index"]]]
        overlap = (np.minimum(g["x_max_px"], r["x_max_px"]) > np.maximum(g["x_min_px"], r["x_min_px"])) & \
                  (np.minimum(g["y_max_px"], r["y_max_px"]) > np.maximum(g["y_min_px"], r["y_min_px"]))
        assert not overlap.any()
    card = _parse(page).cards[16]
    assert card["rule"] == "false_detections"
    assert f"registered plant {opener}:" in card["cause"] and "227.4 mm" in card["cause"]


def test_e3_images_exist_decode_and_page_is_well_formed(e3):
    _, page = e3
    p = _parse(page)
    assert not p.errors and not p.stack, (p.errors[:5], p.stack[-5:])
    assert p.imgs and all(src and not src.startswith(("http:", "https:", "//", "data:")) for src, _ in p.imgs)
    for src, _ in p.imgs:
        data = np.frombuffer((page.parent / src).read_bytes(), np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0, src
    assert sum(1 for _, card in p.imgs if card == 16) == 2       # its decision and the weed's
    assert "<script" not in page.read_text().lower()
    assert all(not Path(src).is_absolute() and ".." not in Path(src).parts for src, _ in p.imgs)   # travels with its folder
    try:
        import html5lib
    except ImportError:
        return
    parser = html5lib.HTMLParser(strict=True)
    parser.parse(page.read_text(encoding="utf-8"))


_CHECK = """<script>
window.addEventListener('load', function () {
  var W = document.documentElement.clientWidth, bad = [], over = [];
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    if (!im.complete || im.naturalWidth === 0) bad.push(im.getAttribute('src'));
  }
  var all = document.body.getElementsByTagName('*');
  for (var j = 0; j < all.length; j++) {
    var r = all[j].getBoundingClientRect();
    if (r.right > W + 1 || all[j].scrollWidth > all[j].clientWidth + 1 && getComputedStyle(all[j]).overflowX !== 'visible')
      over.push(all[j].tagName + (all[j].id ? '#' + all[j].id : '') + ' ' + Math.round(r.right));
  }
  var pre = document.createElement('pre'); pre.id = 'fe-check';
  pre.textContent = JSON.stringify({bad: bad, over: over, n: document.images.length,
                                    card16: !!document.getElementById('plant-16'), W: W});
  document.body.appendChild(pre);
});
</script>"""


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or \
        (str(Path("/usr/bin/chromium")) if Path("/usr/bin/chromium").exists() else None)


def _browser(exe: str, tmp: Path, *args: str) -> subprocess.CompletedProcess:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp / 'chromium-profile'}", "--window-size=1280,2000"]
    return subprocess.run([exe, *flags, *args], capture_output=True, text=True, timeout=120)


def test_e3_page_in_headless_chromium(e3, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not installed (no `chromium` on PATH, no /usr/bin/chromium): "
                    "apt-get install -y --no-install-recommends chromium")
    _, page = e3
    check = page.with_name("check_in_browser.html")
    check.write_text(page.read_text(encoding="utf-8").replace("</body>", _CHECK + "</body>"), encoding="utf-8")
    res = _browser(exe, tmp_path, "--virtual-time-budget=20000", "--dump-dom", check.as_uri())
    assert res.returncode == 0, res.stderr[-2000:]
    dom = res.stdout
    start = dom.index('<pre id="fe-check">') + len('<pre id="fe-check">')
    got = json.loads(html.unescape(dom[start:dom.index("</pre>", start)]))
    assert got["n"] > 0 and got["bad"] == [], got["bad"]
    assert got["over"] == [], got["over"][:10]
    assert got["card16"]
    shot = tmp_path / "shot.png"
    res = _browser(exe, tmp_path, f"--screenshot={shot}", page.as_uri())
    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[1] == 1280
    assert float(img.std()) > 10.0          # a blank (white) page has std 0; the report is text, tables, figures


def test_compare_page_pairs_the_cards_of_each_plant(e3, tmp_path):
    """A run against itself: every change is 0 mm, so the 10 pairs are the first 10 plants in
    table order (a stable sort), each with A's card and B's card, numbers equal."""
    from fieldeval.runs.html_report import write_compare_html

    run_dir, _ = e3
    m = json.loads((run_dir / "metrics.json").read_text())
    page = write_compare_html(tmp_path / "c" / "cmp.html", ("A", run_dir, m), ("B", run_dir, m), [])
    text = page.read_text()
    dev = pd.read_parquet(run_dir / "tables" / "evaluate.plant_deviations.parquet")
    first = dev.loc[dev["evaluated"], "plant_id"].head(10).tolist()
    assert [int(x.split('"')[0]) for x in text.split('<div class="pair" id="pair-')[1:]] == first
    assert text.count('data-plant="') == 20
    assert not _parse(page).errors
