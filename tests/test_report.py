"""The HTML report (``switched-marl report``): what the site holds, that names render as
text, and, in a real browser (Debian's chromium driven by selenium), that it loads from
``file://`` with no console error, every table has its rows, every plot renders and the
layout holds at 1280 and 390 px wide.

The browser test skips only where chromium, its driver or selenium is missing outside CI;
under ``CI=true`` a missing browser fails it (``.ci/run`` installs chromium).
"""

from __future__ import annotations

import base64
import os
import re
import shutil
import tempfile
from pathlib import Path

import markupsafe
import pytest
from test_bench import fixture_execute, write_suite

from switched_marl.bench.runner import run_specs
from switched_marl.bench.store import ResultsStore
from switched_marl.bench.suite import load_suite
from switched_marl.catalogue import load_system

# the fast subset (`pytest -m "not slow"`) leaves this module out: it writes a report and drives a real browser
pytestmark = pytest.mark.slow

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
ALGOS = ("alpha", "beta", "ddpg")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A report over a FO-v0 and MR-v0 suite of three algorithms (the test executor)."""
    from switched_marl.bench.report import write_report

    tmp = tmp_path_factory.mktemp("report")
    body = 'envs = ["FO-v0", "MR-v0"]\nalgorithms = ["alpha", "beta", "ddpg"]\nseeds = 3\n'
    body += "episodes = 20\neval_every = 5\n[algorithm.alpha]\noverrides = { gain = 1.0 }\n"
    body += "[algorithm.beta]\noverrides = { gain = 0.5 }\n"
    body += "[algorithm.ddpg]\noverrides = { gain = 0.2 }\n"
    suite = load_suite(write_suite(tmp, "rep", body), algorithms=ALGOS)
    with ResultsStore(tmp / "rep.sqlite") as store:
        run_specs(suite.runs(), store, executor=fixture_execute, workers=1, progress=False,
                  fresh_process_per_run=False)  # fmt: skip
        index = write_report(store, suite, tmp / "site", reps=100, curve_reps=50)
    rows = {"FO-v0": len(ALGOS) + 2, "MR-v0": len(ALGOS) + 2}  # + zero control, optimum
    return index, rows


def test_the_site_is_self_contained_and_holds_every_part(site: tuple[Path, dict]) -> None:
    index, _ = site
    text = index.read_text(encoding="utf-8")
    # offline: no URL is fetched from elsewhere (links to downloads are relative)
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", text)
    assert '<script src="assets/plotly.min.js"></script>' in text
    assert (index.parent / "assets" / "plotly.min.js").stat().st_size > 1_000_000
    for part in ("Protocol", "CPU-hours", "evaluation seeds: 0-2", "Learning curves",
                 "Switching times", "Aggregate across cards", "performance-profile"):  # fmt: skip
        assert part in text, part
    for name in ("leaderboard.csv", "leaderboard.md", "leaderboard.tex", "runs.csv",
                 "marl_eval.json", "figures.json"):  # fmt: skip
        assert (index.parent / "data" / name).is_file() and f'href="data/{name}"' in text
    for img in ("controls_FO-v0.png", "controls_MR-v0.png", "trajectories_MR-v0.png"):
        assert (index.parent / "img" / img).is_file() and f'src="img/{img}"' in text
    mr = text.split('id="env-1"')[1]
    start = load_system("MR-v0").region_names  # the optimum's mode sequence, from the card
    assert re.search(r'<td class="name">optimum</td><td class="name">(R\d)( → R\d)+</td>', mr)
    assert all(r in start for r in re.findall(r"→ (R\d)", mr))


def test_names_in_the_report_render_as_text(tmp_path: Path) -> None:
    """An algorithm name with HTML in it is escaped in the tables and the plot labels."""
    from switched_marl.bench.report import write_report

    name = '<img src=x onerror="alert(1)">&amp;'
    body = f"envs = [\"FO-v0\"]\nalgorithms = ['{name}']\nseeds = 2\nepisodes = 4\neval_every = 2\n"
    suite = load_suite(write_suite(tmp_path, "esc", body), algorithms=(name,))
    with ResultsStore(tmp_path / "s.sqlite") as store:
        run_specs(suite.runs(), store, executor=fixture_execute, workers=1, progress=False,
                  fresh_process_per_run=False)  # fmt: skip
        text = write_report(store, suite, tmp_path / "site", reps=50).read_text("utf-8")
    assert name not in text and "<img src=x" not in text
    assert str(markupsafe.escape(name)) in text  # the table cell, as jinja2 escapes it
    script = text.split('id="report-figures" type="application/json">')[1].split("</script>")[0]
    assert "<" not in script  # the plot labels: escaped for plotly, and no </script> inside


def _browser():
    """A headless chromium driven by selenium, or the reason there is none."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (pip install selenium)")
    if missing:
        reason = f"no browser to test the report in: missing {', '.join(missing)}"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason} (CI installs chromium: .ci/run)")
        pytest.skip(reason)
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    profile = tempfile.mkdtemp(prefix="report-chromium-")
    for flag in [*FLAGS, f"--user-data-dir={profile}", "--window-size=1280,900"]:
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    return driver, profile


def _screenshot(driver, path: Path, width: int) -> None:
    height = driver.execute_script("return document.documentElement.scrollHeight")
    shot = driver.execute_cdp_cmd(
        "Page.captureScreenshot",
        {"captureBeyondViewport": True,
         "clip": {"x": 0, "y": 0, "width": width, "height": height, "scale": 1}},
    )  # fmt: skip
    path.write_bytes(base64.b64decode(shot["data"]))


def _wait(driver, script: str, timeout: float = 30.0):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout).until(lambda d: d.execute_script(script))


def check_in_browser(index: Path, rows: dict[str, int], shots: Path) -> list[str]:
    """Load ``index`` in chromium and check it; returns the screenshots written."""
    driver, profile = _browser()
    written = []
    try:
        driver.get(index.resolve().as_uri())
        plots = driver.execute_script("return document.querySelectorAll('.plot').length")
        assert plots >= len(rows) + 1  # a curve per card and the profile
        _wait(driver, f"return document.querySelectorAll('.plot .main-svg').length >= {plots}")
        for width, height in ((1280, 900), (390, 844)):
            driver.execute_cdp_cmd(
                "Emulation.setDeviceMetricsOverride",
                {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": width < 600},
            )
            # every plot has drawn its lines, every image has loaded and has pixels
            _wait(driver, "return Array.from(document.querySelectorAll('.plot')).every("
                  "p => p.querySelectorAll('.main-svg path.js-line').length > 0"
                  " && p.getBoundingClientRect().width > 100)")  # fmt: skip
            images = driver.execute_script(
                "return Array.from(document.images).map(i => [i.complete, i.naturalWidth])"
            )
            assert images and all(ok and w > 0 for ok, w in images), images
            overflow = driver.execute_script(
                "return [document.documentElement.scrollWidth, window.innerWidth]"
            )
            assert overflow[0] <= overflow[1], f"body overflows at {width} px: {overflow}"
            path = shots / f"{index.parent.name}-{width}.png"
            _screenshot(driver, path, width)
            written.append(str(path))
        cards = driver.execute_script(
            "return Array.from(document.querySelectorAll('section.card')).map(s => "
            "[s.querySelector('h2').textContent.split(':')[0],"
            " s.querySelectorAll('table.leaderboard tbody tr').length])"
        )
        assert dict(cards) == rows
        # sorting by a column orders the rows by its numbers
        driver.execute_script("document.querySelector('table.leaderboard th:nth-child(4)').click()")
        keys = driver.execute_script(
            "return Array.from(document.querySelectorAll('table.leaderboard')[0].tBodies[0]"
            ".rows).map(r => parseFloat(r.cells[3].getAttribute('data-sort')))"
        )
        assert keys == sorted(keys), keys
        errors = [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "WARNING")]
        assert not errors, errors
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
    return written


def test_the_report_works_in_a_real_browser(site: tuple[Path, dict], tmp_path: Path) -> None:
    index, rows = site
    shots = check_in_browser(index, rows, tmp_path)
    assert all(Path(s).stat().st_size > 10_000 for s in shots)
