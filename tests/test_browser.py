"""The HTML dataset browser of the small real Kluuvi dataset, opened from file:// in Debian's headless
Chromium: the grid has every viewpoint, clicking a map shows its drawing and episodes, no console errors."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.frozen.dataset import Dataset
from pipeline.stages.browser import PAGE

pytestmark = [pytest.mark.slow, pytest.mark.browser]


def chromium() -> tuple[str, str]:
    """Chromium and its WebDriver, installed with apt (as root) where missing."""
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        if os.geteuid() != 0:
            pytest.fail("the browser test needs Debian's chromium and chromium-driver (apt-get, as root)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        packages = ["chromium", "chromium-driver"]
        subprocess.run(["apt-get", "install", "-y", "-qq", *packages], check=True, env=env)
    return str(shutil.which("chromium")), str(shutil.which("chromedriver"))


@pytest.fixture(scope="module")
def driver() -> Iterator:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, webdriver_path = chromium()
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1300,900"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    browser = webdriver.Chrome(service=Service(webdriver_path), options=options)
    yield browser
    browser.quit()


def test_the_page_shows_every_viewpoint_and_a_click_opens_its_map(
    kluuvi_dataset: Dataset, driver, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    city_dir = kluuvi_dataset.shard_dirs[0].parent
    page = city_dir / "browser" / PAGE
    assert page.exists(), "the card stage writes the browser"
    driver.get(page.as_uri())
    rects = driver.find_elements(By.CSS_SELECTOR, "#grid rect")
    viewpoints = (city_dir / "viewpoints" / "viewpoints.json").read_text().count('"id"')
    assert len(rects) == viewpoints > 0
    episode = next(iter(kluuvi_dataset.episodes()))
    map_id = episode.map.map_id.rsplit("/", 1)[-1]
    driver.find_element(By.CSS_SELECTOR, f'#grid rect[data-id="{map_id}"]').click()
    for image in ("map-image", "preview-image"):  # its episodes' drawing, and the preview stage's picture
        loaded = f"const i = document.getElementById('{image}'); return i && i.complete && i.naturalWidth;"
        WebDriverWait(driver, 10).until(lambda d, loaded=loaded: d.execute_script(loaded))
    panel = driver.find_element(By.ID, "panel").text
    assert map_id in panel and episode.episode_id in panel and (episode.split or "") in panel
    assert f"{episode.path_length_m:.1f}" in panel
    shot = tmp_path / "browser.png"
    assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
