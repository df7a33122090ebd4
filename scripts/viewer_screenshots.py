"""Screenshots of ``isomitsuba view`` for docs/viewer.md (headless Debian Chromium).

Writes docs/figures/viewer-brain.png (BrainSmall as ``isomitsuba view
data/brainsmall.den`` opens it, refined), viewer-orbit.png (after a drag and an iso
change, a second surface added) and viewer-skin.png (``scenes/skin.xml``: two surfaces,
isopath).

    .venv/bin/python scripts/viewer_screenshots.py
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402

from isomitsuba.viewer.browser import ViewerServer, chromium, screenshot, wait_for  # noqa: E402

FIGURES = ROOT / "docs" / "figures"
REFINED = ("viewer.lastFrame && viewer.lastFrame.spp >= viewer.state.max_spp && "
           "(viewer.nextId === 1 || viewer.lastFrame.ack >= viewer.nextId - 1)")


def shoot(source, name, *args, actions=None):
    server = ViewerServer(source, *args)
    driver = chromium()
    try:
        driver.get(server.url)
        wait_for(driver, "window.viewer && " + REFINED, timeout=300)
        if actions:
            actions(driver)
            wait_for(driver, REFINED, timeout=300)
        screenshot(driver, FIGURES / name)
        print(f"wrote {FIGURES / name}")
    finally:
        driver.quit()
        server.stop()


def orbit_and_add(driver):
    canvas = driver.find_element("id", "view")
    chain = ActionChains(driver).move_to_element(canvas).click_and_hold()
    for _ in range(8):
        chain = chain.move_by_offset(-15, 4).pause(0.05)
    chain.release().perform()
    wait_for(driver, "viewer.sentKinds.includes('still')")
    wait_for(driver, REFINED, timeout=300)
    driver.execute_script("""const s = document.getElementById('iso'); s.value = 30;
        s.dispatchEvent(new Event('input'));""")
    wait_for(driver, "viewer.sentKinds.includes('iso')")
    wait_for(driver, REFINED, timeout=300)
    driver.execute_script("viewer.send({type: 'add_surface', iso: 95})")
    wait_for(driver, "viewer.state.surfaces.length === 2")


def main():
    shoot(ROOT / "data" / "brainsmall.den", "viewer-brain.png", "--max-spp", "16")
    shoot(ROOT / "data" / "brainsmall.den", "viewer-orbit.png", "--max-spp", "16",
          actions=orbit_and_add)
    shoot(ROOT / "scenes" / "skin.xml", "viewer-skin.png", "--max-spp", "16")


if __name__ == "__main__":
    main()
