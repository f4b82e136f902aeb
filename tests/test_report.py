"""The HTML report, opened in headless Chromium: it renders whole, self-contained."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest
from conftest import write_rendered_frames
from playwright.sync_api import sync_playwright

from metrology.cli import main
from metrology.options import MeasureOptions, prepare_measurement
from metrology.pipeline import run_measurement
from metrology.report import ReportError, render_report, write_report
from metrology.synth import make_preset

SPEC = make_preset("large-angle", n_frames=5, scale_px_per_mm=6.0, strip_thickness_mm=0.7)
#: A frame whose strip's lower part is painted over (flagged ``length_changed``,
#: readable: it gets a thumbnail), and one replaced by garbage (``unreadable``).
DAMAGED, UNREADABLE = 1, 3
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def render_frames(folder: Path) -> Path:
    write_rendered_frames(folder, SPEC, painted_over=DAMAGED, unreadable=UNREADABLE)
    return folder


def measure(frames: Path, out: Path, mode: str) -> Path:
    source, settings = prepare_measurement(MeasureOptions(str(frames), mode=mode, fps=50.0))
    run_measurement(source, out, settings)
    return out


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("report")


@pytest.fixture(scope="module")
def run_folder(workspace) -> Path:
    frames = render_frames(workspace / "frames")
    return measure(frames, workspace / "run", "both")


@pytest.fixture(scope="module")
def batch_folder(workspace, run_folder) -> Path:
    """A batch as ``ipmc batch`` writes it: summary.csv and a results folder per sample."""
    batch = workspace / "batch"
    shutil.copytree(run_folder, batch / "s01")
    measure(workspace / "frames", batch / "s02", "paper")
    columns = ["sample", "source", "mode", "status", "run", "error", "frames", "results", "notes"]
    rows = [
        ["s01", str(workspace / "frames"), "both", "complete", "measured", "", "5", "", "x"],
        ["s02", str(workspace / "frames"), "paper", "complete", "measured", "", "5", "", "y"],
        ["s03", "missing.mp4", "", "failed", "measured", "missing.mp4: no such file", "", "", ""],
    ]
    # The results column names each folder relative to where the batch ran; here, the
    # folder of the batch itself, as a user moving the batch would leave it.
    rows[0][7], rows[1][7] = str(batch / "s01"), "elsewhere/s02"
    with (batch / "summary.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        writer.writerows(rows)
    return batch


@pytest.fixture(scope="module")
def run_report(run_folder) -> tuple[Path, int, str]:
    """``ipmc report RUN``: the page, the exit status and what it printed."""
    import contextlib
    import io

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["report", str(run_folder)])
    return run_folder / "report.html", code, printed.getvalue()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS
        )
        yield browser
        browser.close()


def open_page(browser, path: Path):
    """Load a page from disk; return it and the requests that failed."""
    page = browser.new_page()
    failed: list[str] = []
    page.on("requestfailed", lambda request: failed.append(request.url[:80]))
    page.goto(path.resolve().as_uri(), wait_until="load")
    return page, failed


def check_renders(page, failed) -> None:
    """Title, every image decoded, nothing fetched from elsewhere, nothing failed."""
    assert page.title()
    images = page.evaluate(
        "Array.from(document.images).map(i => [i.complete, i.naturalWidth, "
        "i.getAttribute('src').slice(0, 11)])"
    )
    assert images, "the page has no images"
    for complete, width, source in images:
        assert complete and width > 0
        assert source.startswith("data:image/")
    external = page.evaluate(
        "document.querySelectorAll('script, link, iframe, object, embed').length"
    )
    assert external == 0
    assert failed == []


def test_cli_report_writes_the_page_into_the_folder(run_report):
    path, code, printed = run_report
    assert code == 0 and printed == f"wrote {path}\n"
    assert path.read_text().startswith("<!DOCTYPE html>")


def test_run_report_renders_with_plots_and_flagged_thumbnails(browser, run_report):
    path, _, _ = run_report
    page, failed = open_page(browser, path)
    check_renders(page, failed)
    assert page.title() == "ipmc report: run"
    assert page.locator("figure img").count() == 6  # every plot of a 'both' run
    table = page.locator("table.flagged")
    assert table.count() == 1
    rows = table.locator("tbody tr")
    assert rows.count() == 2
    damaged = rows.filter(has_text="length_changed")
    assert damaged.locator("img.thumb").count() == 1
    width = damaged.locator("img.thumb").evaluate("i => i.naturalWidth")
    assert width == 360  # thumbnails are 360 px wide (the frames are 528)
    assert rows.filter(has_text="unreadable").locator("img").count() == 0
    text = page.inner_text("body")
    for expected in ("Scale and uncertainty budget", "circle_fit", "Parameters", "U = 2u"):
        assert expected in text
    page.close()


def test_batch_report_lists_every_sample_and_links_to_its_section(browser, batch_folder):
    path = write_report(batch_folder, batch_folder / "out" / "batch.html")
    page, failed = open_page(browser, path)
    check_renders(page, failed)
    assert page.title() == "ipmc batch report: batch"
    links = page.locator("table a[href^='#']")
    assert links.all_inner_texts() == ["s01", "s02", "s03"]
    for href in links.evaluate_all("links => links.map(a => a.getAttribute('href'))"):
        assert page.locator(href).count() == 1, f"no section {href}"
    assert page.locator("table.flagged").count() == 2  # s01 and s02 have sections
    assert page.locator("table.flagged img.thumb").count() >= 1
    assert "notes" in page.inner_text("table")  # extra columns are shown as they are
    section = page.inner_text(links.nth(2).get_attribute("href"))
    assert "No results folder" in section and "no such file" in section
    page.close()


def test_a_missing_source_is_said_not_fatal(browser, workspace, run_folder):
    moved = workspace / "moved-run"
    shutil.copytree(run_folder, moved)
    frames = workspace / "frames"
    hidden = workspace / "frames-hidden"
    frames.rename(hidden)
    try:
        path = write_report(moved, moved / "page.html")
    finally:
        hidden.rename(frames)
    assert path == moved / "page.html"
    page, failed = open_page(browser, path)
    check_renders(page, failed)  # the plots still render
    note = page.inner_text("p.note")
    assert "cannot be read any more" in note and "without thumbnails" in note
    assert page.locator("table.flagged tbody tr").count() == 2
    assert page.locator("table.flagged img").count() == 0
    page.close()


def test_cli_report_refuses_a_folder_that_is_neither(capsys, tmp_path):
    assert main(["report", str(tmp_path)]) == 2
    assert "neither a results folder" in capsys.readouterr().err
    with pytest.raises(ReportError, match="no such folder"):
        render_report(tmp_path / "missing")
    with pytest.raises(ReportError, match="expected 0 or more"):
        render_report(tmp_path, max_thumbnails=-1)


def test_thumbnails_stop_at_the_limit(batch_folder):
    text = render_report(batch_folder / "s02", max_thumbnails=0)  # a paper-mode run
    assert "Flagged frames (1)" in text and "not shown (thumbnail limit)" in text
    assert 'class="thumb"' not in text
