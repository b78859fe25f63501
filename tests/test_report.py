"""`tether report`: run folders → HTML + markdown, verdicts against BC, incomplete runs, and the
page checked in a real headless Chromium."""

import json
import shutil

import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether.engine import train
from tether.envs.collect import rollouts
from tether.errors import ConfigError
from tether.report.runs import Verdict, compare, read_run_folder, report, verdict


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """bc and dqn on a small random CartPole dataset, 2 seeds each, evaluated by the report."""
    root = tmp_path_factory.mktemp("runs")
    data = rollouts("CartPole-v1", episodes=30, seed=0)
    for name in ("bc", "dqn"):
        train(data, name, {"hidden": (16,)}, steps=300, seeds=2, chunk_size=100, out=root / name,
              progress=False)
    written, folders, notes = report([root / "bc", root / "dqn"], root / "out" / "report.html",
                                     evaluate_episodes=2)
    return root, written, folders, notes


def test_report_writes_html_and_markdown_twin(runs):
    root, written, folders, notes = runs
    html = (root / "out" / "report.html").read_text()
    md = (root / "out" / "report.md").read_text()
    assert len(notes) == 2 and all("CartPole-v1" in n for n in notes)  # evaluated where missing
    for r in folders:
        saved = json.loads((r.path / "evaluation.json").read_text())
        assert len(saved["seeds"]) == 2
    pngs = sorted((root / "out" / "report_files").glob("*.png"))
    assert len(pngs) == 4
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"(report_files/{png.name})" in md
    assert html.count('src="data:image/png;base64,') == 4 and "http" not in html.replace("http-equiv", "")
    assert "Beats BC?" in html and "Beats BC?" in md
    assert "Runs on CartPole-v1" in md and "| dqn |" in md


def test_verdict_follows_the_spread_of_seeds(runs):
    _, _, folders, _ = runs
    bc, dqn = folders
    assert verdict(bc, bc).answer == "reference"
    v = verdict(dqn, bc)
    diff, lo, hi = compare(dqn.seed_returns, bc.seed_returns)
    expected = "yes" if lo > 0 else "no" if hi < 0 else "not distinguishable"
    assert v.answer == expected and f"{diff:+.1f}" in v.text
    assert verdict(dqn, None).answer == "no verdict"


def test_compare_is_welch_with_the_t_quantile():
    a, b = np.array([10.0, 12.0, 14.0]), np.array([1.0, 2.0, 3.0])
    diff, lo, hi = compare(a, b)
    se = np.sqrt(4.0 / 3 + 1.0 / 3)
    df = (4 / 3 + 1 / 3) ** 2 / ((4 / 3) ** 2 / 2 + (1 / 3) ** 2 / 2)  # 2.94 → t(2) = 4.303
    assert int(df) == 2
    assert diff == pytest.approx(10.0) and lo == pytest.approx(10 - 4.303 * se) and hi == pytest.approx(10 + 4.303 * se)
    assert Verdict("yes", "").kind == "yes" and Verdict("not distinguishable", "").kind == "unclear"


def test_incomplete_run_reports_what_it_has(runs, tmp_path):
    root = runs[0]
    crashed = tmp_path / "crashed-dqn"
    shutil.copytree(root / "dqn", crashed)
    (crashed / "params.msgpack").unlink()
    (crashed / "evaluation.json").unlink()
    with open(crashed / "metrics.jsonl", "a") as f:
        f.write('{"step": 400, "se')  # torn last line of a crash
    r = read_run_folder(crashed)
    assert any("params.msgpack: the run did not finish (its latest checkpoint is step 300 of 300)" in m
               for m in r.missing)
    assert any(m.startswith("evaluation.json") for m in r.missing)
    written, _, _ = report([crashed], tmp_path / "r.html", evaluate_episodes=0)
    md = (tmp_path / "r.md").read_text()
    assert "missing params.msgpack" in md and "no verdict" in md


def test_not_a_run_folder_is_one_line_exit_2(tmp_path):
    with pytest.raises(ConfigError, match="is not a run folder"):
        read_run_folder(tmp_path)
    assert_one_line_error(run_cli("report", tmp_path, "--out", tmp_path / "x.html"), "not a run folder")
    assert not (tmp_path / "x.html").exists()


# ---------------------------------------------------------------------- a real browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def test_report_renders_in_headless_chromium(runs, tmp_path):
    if CHROMIUM is None:
        pytest.skip("BROWSER TEST NOT RUN: no chromium on this machine (`make test` installs Debian's "
                    "chromium package where it can; it could not here)")
    from playwright.sync_api import sync_playwright

    page_file = runs[0] / "out" / "report.html"
    errors, failed = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM, headless=True,
            # playwright gives every launch a new, empty user-data dir of its own
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: failed.append(r.url))
            page.goto(page_file.as_uri(), wait_until="load")
            sizes = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight])")
            text = page.inner_text("body")
            shot = page.screenshot(full_page=True, path=str(tmp_path / "report.png"))
        finally:
            browser.close()
    assert len(sizes) == 4
    assert all(done and w > 0 and h > 0 for done, w, h in sizes), sizes
    assert errors == [] and failed == []
    assert "Beats BC?" in text and "divergence alarm" in text
    assert shot[:8] == b"\x89PNG\r\n\x1a\n" and len(shot) > 20_000
