"""The HTML dataset browser of the small real Kluuvi dataset, opened from file:// in Debian's headless
Chromium: the grid has every viewpoint, clicking a map shows its drawing and episodes, no console errors."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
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


def open_map(driver, page: Path, map_id: str) -> None:
    """Open ``page`` and click ``map_id``, then wait for every picture on the page to be done loading."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(page.as_uri())
    driver.find_element(By.CSS_SELECTOR, f'#grid rect[data-id="{map_id}"]').click()
    done = "return [...document.images].every(i => i.complete)"
    WebDriverWait(driver, 10).until(lambda d: d.execute_script(done))


def test_a_copy_of_the_browser_folder_alone_shows_every_picture(
    kluuvi_dataset: Dataset, driver, tmp_path: Path
) -> None:
    """The folder carries its pictures: copied away from the dataset, every map's drawing, preview and the
    histograms still load."""
    city_dir = kluuvi_dataset.shard_dirs[0].parent
    copy = tmp_path / "elsewhere" / "browser"
    shutil.copytree(city_dir / "browser", copy)
    previews = {p.stem for p in (city_dir / "previews").glob("*.png")}
    opened = 0
    for episodes in kluuvi_dataset.episodes_by_map():
        map_id = episodes[0].map.map_id.rsplit("/", 1)[-1]
        open_map(driver, copy / PAGE, map_id)
        images = driver.execute_script(
            "return [...document.images].map(i => [i.id || i.alt, i.getAttribute('src'), i.naturalWidth])"
        )
        shown = {name for name, _, _ in images}
        assert "map-image" in shown and ("preview-image" in shown) == (map_id in previews), images
        assert sum(src.startswith("card/") for _, src, _ in images) == 2, images  # both histograms
        assert all(width > 0 for _, _, width in images), images
        opened += 1
    assert opened == len({e.map.map_id for e in kluuvi_dataset.episodes()}) > 0


def test_the_map_has_a_key_to_its_dots_and_each_episodes_line(kluuvi_dataset: Dataset, driver) -> None:
    """A key beside the drawing names the start's and goal's dots and each episode's line, each in the
    colour the drawing has at that episode's start, goal and path."""
    import cv2
    from selenium.webdriver.common.by import By

    city_dir = kluuvi_dataset.shard_dirs[0].parent
    episodes = max(kluuvi_dataset.episodes_by_map(), key=len)
    map_id = episodes[0].map.map_id.rsplit("/", 1)[-1]
    open_map(driver, city_dir / "browser" / PAGE, map_id)
    key = driver.find_element(By.ID, "map-key")
    entries = {
        e.text: e.find_element(By.TAG_NAME, "i").value_of_css_property("background-color")
        for e in key.find_elements(By.CSS_SELECTOR, ".key")
    }
    assert {"start", "goal", *(e.episode_id for e in episodes)} <= set(entries), entries

    def bgr(css: str) -> tuple[int, ...]:
        r, g, b = (int(v) for v in css[css.index("(") + 1 :].split(",")[:3])
        return b, g, r

    drawing = cv2.imread(str(city_dir / "browser" / "maps" / f"{map_id}.png"))
    scale = drawing.shape[0] / episodes[0].map.occupied.shape[0]

    def at(cell: tuple[int, int]) -> tuple[int, ...]:
        return tuple(drawing[round((cell[0] + 0.5) * scale), round((cell[1] + 0.5) * scale)])

    assert at(episodes[-1].goal) == bgr(entries["goal"])
    assert at(episodes[-1].start) in {bgr(entries["start"]), bgr(entries["goal"])}  # a goal on a start
    lines = [bgr(entries[e.episode_id]) for e in episodes]
    assert len(set(lines)) == len(lines)  # one colour per episode
    for episode, colour in zip(episodes, lines, strict=True):
        near = np.zeros(drawing.shape[:2], np.uint8)  # within 3 px of the episode's path
        points = np.round((episode.path[:, ::-1] + 0.5) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(near, [points], False, 1, 7)
        painted = (drawing == colour).all(axis=-1)
        assert painted.sum() > 20 and painted[near > 0].sum() > 0.95 * painted.sum(), episode.episode_id


def test_the_grid_uses_the_page(kluuvi_dataset: Dataset, driver) -> None:
    """On a 1 400 px window the grid's cells are larger than the 28 px they were capped at, and the grid
    stays on the screen, beside the panel."""
    from selenium.webdriver.common.by import By

    city_dir = kluuvi_dataset.shard_dirs[0].parent
    driver.set_window_size(1400, 900)
    try:
        driver.get((city_dir / "browser" / PAGE).as_uri())
        cell = driver.find_element(By.CSS_SELECTOR, "#grid rect").rect
        grid = driver.find_element(By.ID, "grid").rect
        panel = driver.find_element(By.ID, "panel").rect
        height = driver.execute_script("return document.documentElement.clientHeight")
        assert cell["width"] > 28 and cell["width"] == cell["height"], cell
        assert grid["y"] + grid["height"] <= height and grid["x"] + grid["width"] <= panel["x"], (grid, panel)
    finally:
        driver.set_window_size(1300, 900)
