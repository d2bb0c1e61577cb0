"""report.html on the tiny viz world: the tables of report.md as HTML tables, every picture an
embedded PNG that decodes, the gallery rows, atomic writing; and the page opened in headless
Chromium (marked ``chromium``, skipped without a chromium binary)."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from idol_rl.evaluation import diagnose, planner_agent, score_scenes
from idol_rl.viz.report import REPORT_HTML, gallery_picks, markdown_html, per_scene, write_html_report
from tests.viz.test_run import fake_run

AGENT = "idol (ours)"


class Page(HTMLParser):
    """The tags of a page: tables with their rows of cells, headings, images (src, width, height)."""

    def __init__(self, text: str):
        super().__init__()
        self.tables, self.headings, self.images, self._cell, self._heading = [], [], [], None, None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""
        elif tag in ("h1", "h2", "h3"):
            self._heading = ""
        elif tag == "img":
            self.images.append(attrs)

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell)
            self._cell = None
        elif tag in ("h1", "h2", "h3"):
            self.headings.append(self._heading)
            self._heading = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
        if self._heading is not None:
            self._heading += data


@pytest.fixture(scope="module")
def report(viz_world, tmp_path_factory):
    batch, scorer, planner = viz_world["batch"], viz_world["scorer"], viz_world["planner"]
    scores = score_scenes(batch, None, {AGENT: planner_agent(planner), "human": lambda b: b["expert", "trajectory"].float()},
                          scorer, batch_size=2, candidates=True)
    evaluation = diagnose(batch, scores, scorer)
    tmp = tmp_path_factory.mktemp("report")
    written = write_html_report(tmp, evaluation, "PDMS of a tiny run", run_dir=fake_run(tmp), experiment="pretrain", scenes=batch,
                                features=batch, scorer=scorer, planner=planner, agent=AGENT, gallery=1, dpi=30)
    return written, evaluation


def test_report_html_holds_the_tables_and_decodable_pictures(report):
    written, evaluation = report
    assert written.path.name == REPORT_HTML and written.path.stat().st_mode & 0o044 == 0o044  # readable by others
    page = Page(written.path.read_text())
    markdown = evaluation.markdown("PDMS of a tiny run")
    assert len(page.tables) == markdown.count("\n|---")  # every table of report.md
    pdms = page.tables[0]
    assert pdms[0] == ["agent", *next(iter(evaluation.table.values()))]
    assert [row[0] for row in pdms[1:]] == [AGENT, "human"]
    assert pdms[1][-1] == f"{100 * evaluation.table[AGENT]['pdms']:.1f}"
    assert {"Training curves", "Sub-metrics per agent", "Scenes", "best scenes", "worst scenes"} <= set(page.headings)
    assert any(h.startswith("largest regret") for h in page.headings)
    # curves, sub-metric bars, and the gallery's distinct scenes (2 scenes, 1 per row)
    assert set(written.images) == {"report/curves", "report/submetrics", "report/scene_0", "report/scene_1"}
    gallery_images = 3 * 1
    assert len(page.images) == 2 + gallery_images
    for img in page.images:
        assert img["src"].startswith("data:image/png;base64,")
        png = base64.b64decode(img["src"].split(",", 1)[1], validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(io.BytesIO(png)) as decoded:
            assert decoded.format == "PNG" and decoded.size == (int(img["width"]), int(img["height"]))
    assert written.images["report/scene_0"].shape == (round(8.5 * 30), 12 * 30, 3)
    assert not re.search(r"""(src|href)=["'](?!data:)""", written.path.read_text())  # nothing outside the file


def test_gallery_picks_and_per_scene_columns(report):
    _, evaluation = report
    agg = per_scene(evaluation.rows, AGENT, "pdms")
    picks = gallery_picks(evaluation.rows, "pdms", AGENT, count=2)
    assert picks["best"] == sorted(range(2), key=lambda i: (-float(agg[i]), i))
    assert picks["worst"] == picks["best"][::-1] or float(agg[0]) == float(agg[1])
    improved = gallery_picks(evaluation.rows, "pdms", AGENT, count=1, before="human")
    assert set(improved) == {"best", "worst", "improved"}
    assert gallery_picks(evaluation.rows, "pdms", AGENT, count=0) == {}
    with pytest.raises(KeyError, match="no per-scene rows of agent 'nobody'"):
        per_scene(evaluation.rows, "nobody", "pdms")
    with pytest.raises(KeyError, match="has no per-scene 'regret'"):
        per_scene(evaluation.rows, "human", "regret")


def test_markdown_html_and_its_errors():
    text = markdown_html("### A <title>\n\n| a | b |\n|---|---:|\n| x & y | 1.0 |\n\nsome note")
    assert text.startswith("<h3>A &lt;title&gt;</h3>")
    assert '<td>x &amp; y</td><td class="num">1.0</td>' in text and "<p>some note</p>" in text
    with pytest.raises(ValueError, match="alignment row"):
        markdown_html("| a | b |\n| x | y |")


def test_report_is_written_whole_or_not_at_all(report, tmp_path, monkeypatch):
    written, evaluation = report
    import idol_rl.viz.report as module

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(module, "submetric_bars", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_html_report(tmp_path, evaluation, "t", run_dir=tmp_path, experiment="pretrain", gallery=0)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    with pytest.raises(ValueError, match="a gallery needs the planner's agent name"):
        write_html_report(tmp_path, evaluation, "t", run_dir=tmp_path, experiment="pretrain", scenes=evaluation, planner=object(), gallery=1)
    assert list(tmp_path.iterdir()) == []
    quiet = write_html_report(tmp_path, evaluation, "t", run_dir=tmp_path / "no_run", experiment="pretrain", gallery=0)
    assert any(n.startswith("training curves: ") and "neither losses.json nor csv" in n for n in quiet.notes)
    assert "gallery: off" in quiet.notes[-1]
    assert set(quiet.images) == {"report/submetrics"} and [p.name for p in tmp_path.iterdir()] == [REPORT_HTML]


#: a hang guard, not a speed check: a page takes Chromium 6-9 s alone, but over 90 s once at load ~9
#: on 2 cores with the other pytest-xdist worker busy (two calls stay inside pytest-timeout's 600 s)
CHROMIUM_TIMEOUT_S = 240


def chromium() -> str | None:
    return next((path for name in ("chromium", "chromium-browser", "google-chrome", "chrome") if (path := shutil.which(name))), None)


@pytest.mark.chromium
@pytest.mark.skipif(chromium() is None, reason="no chromium binary found (apt-get install chromium)")
def test_report_opens_in_headless_chromium(report, tmp_path):
    """The page as a browser shows it: the DOM holds the tables, every image decoded
    (naturalWidth > 0, counted by a script in a copy of the page: the report itself has none),
    and a screenshot shows the sub-metric bars' colour, which only a loaded picture can paint."""
    written, _ = report
    flags = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
             "--virtual-time-budget=10000", f"--user-data-dir={tmp_path / 'profile'}"]
    probe = tmp_path / "probe.html"
    probe.write_text(written.path.read_text().replace(
        "</body>", "<script>window.addEventListener('load', () => { document.body.dataset.loaded ="
                   " [...document.images].filter(i => i.complete && i.naturalWidth > 0).length; });</script></body>"))
    dom = subprocess.run([*flags, "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S).stdout
    page = Page(dom)
    assert len(page.tables) >= 2 and page.tables[0][1][0] == AGENT
    loaded = re.search(r'data-loaded="(\d+)"', dom)
    assert loaded and int(loaded.group(1)) == len(page.images) == 5
    shot = tmp_path / "shot.png"
    subprocess.run([*flags, f"--screenshot={shot}", "--window-size=1280,2400", written.path.as_uri()], capture_output=True,
                   timeout=CHROMIUM_TIMEOUT_S, check=True)
    pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    bars = (np.abs(pixels - np.array([0x1F, 0x77, 0xB4])) < 12).all(-1).sum()  # matplotlib's C0, the first agent's bars
    assert bars > 200, f"the screenshot shows no sub-metric bars ({bars} pixels of their colour)"
