"""`hpo-nowcast dashboard` serves the study, its trials and their figures: checked in a browser.

The browser is Debian's headless Chromium driven through selenium (`.ci/run` installs the
packages ``chromium`` and ``chromium-driver``; nothing is downloaded). Without them the test
is skipped with that reason. Set HPO_NOWCAST_SCREENSHOT=FILE.png to keep the screenshot.
"""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna
import pytest

from hpo_nowcast.study.artifacts import ArtifactStore

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def make_study_with_a_figure(folder: Path) -> tuple[str, int]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = folder / "studies" / "runs"
    runs.mkdir(parents=True)
    url = f"sqlite:///{runs / 'studies.db'}"
    storage = optuna.storages.RDBStorage(url)
    study = optuna.create_study(study_name="gru-demo", storage=storage)
    study.optimize(lambda t: (t.suggest_float("dropout", 0.1, 0.5) - 0.2) ** 2, n_trials=3)
    figure, axis = plt.subplots(figsize=(4, 3))
    axis.plot([0, 1, 2], [0, 1, 0])
    axis.set_title("nowcast example")
    figure.savefig(folder / "examples.png")
    plt.close(figure)
    store = ArtifactStore(str(runs / "artifacts"), runs)
    store.put(folder / "examples.png", attach_to=study.best_trial, storage=storage)
    return url, study.best_trial.number


def wait_for(url: str, seconds: float = 30) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


@pytest.mark.skipif(
    not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
    reason="headless Chromium is not installed (Debian packages chromium and chromium-driver; "
    ".ci/run installs them)",
)
@pytest.mark.slow
def test_dashboard_shows_the_study_its_trials_and_an_uploaded_figure(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    url, best = make_study_with_a_figure(tmp_path)
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "hpo_nowcast.cli", "dashboard", "--study", "gru-demo"]
        + ["--port", str(port), "--storage", url],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'chromium'}",
        "--window-size=1400,1000",
    ):
        options.add_argument(flag)
    driver = None
    try:
        first = server.stdout.readline()
        assert f"http://127.0.0.1:{port}/dashboard/studies/1" in first, first
        page = first.split()[1]
        wait_for(f"http://127.0.0.1:{port}/api/studies")
        driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
        driver.get(page)
        WebDriverWait(driver, 30).until(lambda d: "gru-demo" in d.page_source)
        driver.get(f"{page}/trials?numbers={best}")  # the trial's page
        WebDriverWait(driver, 30).until(lambda d: "examples.png" in d.page_source)
        body = driver.find_element(By.TAG_NAME, "body").text
        assert "gru-demo" in body and f"Trial {best}" in body and "Artifacts" in body
        images = [i.get_attribute("src") or "" for i in driver.find_elements(By.TAG_NAME, "img")]
        assert any("/artifacts/" in src for src in images), images
        shot = tmp_path / "dashboard.png"
        driver.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        keep = os.environ.get("HPO_NOWCAST_SCREENSHOT")
        if keep:
            shutil.copy(shot, keep)
    finally:
        if driver is not None:
            driver.quit()
        server.terminate()
        server.wait(timeout=10)
