"""``isomitsuba view`` in a real browser: headless Debian Chromium driven by Selenium.

One server (``isomitsuba view data/brainsmall.den --iso 40 --max-spp 4``, a subprocess)
and one browser for the module. The tests load the page, orbit with the mouse, move
the iso slider, compare the page's image with ``isomitsuba render`` of the exported
scene, open a second tab, and send bad input (a file that does not load, an iso out of
range, a port in use, a tab closed mid-render), checking that the server keeps serving.
"""

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BRAIN = ROOT / "data" / "brainsmall.den"
MAX_SPP = 4

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not BRAIN.exists(), reason=f"{BRAIN} missing (make setup)"),
    pytest.mark.skipif(not Path("/usr/bin/chromium").exists()
                       or not Path("/usr/bin/chromedriver").exists(),
                       reason="Debian's chromium and chromium-driver are not installed "
                              "(make setup)"),
]
selenium = pytest.importorskip("selenium")
pytest.importorskip("aiohttp")

from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402

from isomitsuba.viewer.browser import (ViewerServer, canvas_pixels, chromium,  # noqa: E402
                                       fetch, wait_for)

# The last frame is refined and reflects every request sent (if any)
REFINED = (f"viewer.lastFrame && viewer.lastFrame.spp >= {MAX_SPP} && (viewer.nextId === 1 || "
           "(viewer.lastFrame.ack !== null && viewer.lastFrame.ack >= viewer.nextId - 1))")


@pytest.fixture(scope="module")
def server():
    srv = ViewerServer(BRAIN, "--iso", "40", "--max-spp", MAX_SPP)
    yield srv
    out = srv.stop()
    assert "Traceback" not in out, out


@pytest.fixture(scope="module")
def browser(server):
    driver = chromium()
    yield driver
    driver.quit()


@pytest.fixture
def page(browser, server):
    """The page, freshly loaded and refined to MAX_SPP."""
    browser.get(server.url)
    wait_for(browser, f"window.viewer && viewer.lastFrame && viewer.lastFrame.spp >= {MAX_SPP}")
    return browser


def refined_after_last_request(driver):
    wait_for(driver, REFINED)
    return canvas_pixels(driver)


def foreground(image, background=8):
    return (image.astype(int).sum(axis=2) > background).mean()


def drag(driver, dx, dy, steps=6):
    """Drag on the image and wait until the page has sent the end of the gesture."""
    canvas = driver.find_element("id", "view")
    chain = ActionChains(driver).move_to_element(canvas).click_and_hold()
    for _ in range(steps):
        chain = chain.move_by_offset(dx // steps, dy // steps).pause(0.03)
    chain.release().perform()
    wait_for(driver, "viewer.sentKinds.includes('still')")


def set_slider(driver, value):
    """Move the iso slider to ``value`` and wait until the page has sent the request."""
    before = driver.execute_script("return viewer.nextId")
    driver.execute_script("""
        const s = document.getElementById('iso'); s.value = arguments[0];
        s.dispatchEvent(new Event('input', {bubbles: true}));""", value)
    wait_for(driver, f"viewer.nextId > {before}")


def test01_load_orbit_iso_export(page, server, tmp_path):
    """Drag to orbit and move the iso slider: the image changes each time and shows the
    surface; the exported scene rendered by ``isomitsuba render`` is the page's image
    (its PNG exactly, the page's canvas within 1/255), and "save image" gives that EXR."""
    first = canvas_pixels(page)
    assert first.shape == (512, 512, 3)
    assert foreground(first) > 0.08, "the head does not show"
    state = page.execute_script("return viewer.state")
    assert state["range"] == [0.0, 202.0] and state["surfaces"][0]["iso"] == 40.0
    assert len(page.find_elements("css selector", "#suggestions button")) >= 4

    drag(page, 120, 30)
    wait_for(page, "viewer.lastFrame.mime === 'image/jpeg' || viewer.frames > 0")
    orbited = refined_after_last_request(page)
    assert np.abs(orbited.astype(int) - first).mean() > 5, "orbit did not change the view"
    assert foreground(orbited) > 0.08

    set_slider(page, 90)
    iso90 = refined_after_last_request(page)
    assert np.abs(iso90.astype(int) - orbited).mean() > 2, "iso change did not show"
    assert 0.01 < foreground(iso90) < foreground(orbited), \
        "iso 90 (inside the head) should show a smaller, still visible surface"

    # ---------------- Export, render through the CLI, compare with the page
    xml = fetch(page, f"/session/{page.execute_script('return viewer.session')}/view.xml")
    sent = float(page.execute_script("return Number(document.getElementById('iso').value)"))
    assert abs(sent - 90) < 0.25                  # the slider's step: range / 1000
    assert f'name="iso" value="{sent!r}"'.encode() in xml
    scene = tmp_path / "view.xml"
    scene.write_bytes(xml)
    out = tmp_path / "cli.exr"
    run = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", str(scene),
                          "-o", str(out), "--passes", str(MAX_SPP)],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr
    import mitsuba as mi
    from PIL import Image
    cli_png = np.array(Image.open(out.with_suffix(".png")).convert("RGB"))
    assert np.abs(cli_png.astype(int) - iso90).max() <= 1
    sid = page.execute_script("return viewer.session")
    (tmp_path / "page.exr").write_bytes(fetch(page, f"/session/{sid}/view.exr"))
    assert np.array_equal(np.array(mi.Bitmap(str(tmp_path / "page.exr"))),
                          np.array(mi.Bitmap(str(out))))
    assert fetch(page, f"/session/{sid}/view.png") == out.with_suffix(".png").read_bytes()


def test02_pickers_and_surfaces(page):
    """Method and shading pickers reload the scene; a second surface gets its own
    colour and can be removed again."""
    before = refined_after_last_request(page)
    page.find_element("id", "add-surface").click()
    wait_for(page, "viewer.state.surfaces.length === 2")
    two = refined_after_last_request(page)
    colours = page.execute_script("return viewer.state.surfaces.map(s => s.colour)")
    assert colours[0] != colours[1]
    page.execute_script("""const s = document.getElementById('opt-method');
        s.value = 'neubauer'; s.dispatchEvent(new Event('change'));""")
    wait_for(page, "viewer.state.options.method.value === 'neubauer'")
    refined_after_last_request(page)
    page.find_elements("css selector", "#surfaces button.remove")[1].click()
    wait_for(page, "viewer.state.surfaces.length === 1")
    one = refined_after_last_request(page)
    # neubauer ~ marmitt at the same iso: the same picture but for silhouette pixels
    assert np.abs(one.astype(int) - before).mean() < 2
    assert page.execute_script("return viewer.errors") == []
    assert two.shape == one.shape


def test03_two_tabs_do_not_interfere(page, server):
    """A second tab has its own session: its iso change leaves the first tab's alone."""
    first_sid = page.execute_script("return viewer.session")
    first_image = refined_after_last_request(page)
    main = page.current_window_handle
    page.switch_to.new_window("tab")
    try:
        page.get(server.url)
        wait_for(page, f"window.viewer && viewer.lastFrame && viewer.lastFrame.spp >= {MAX_SPP}")
        assert page.execute_script("return viewer.session") != first_sid
        set_slider(page, 100)
        second_image = refined_after_last_request(page)
        assert np.abs(second_image.astype(int) - first_image).mean() > 2
    finally:
        page.close()
        page.switch_to.window(main)
    assert page.execute_script("return viewer.session") == first_sid
    assert np.array_equal(canvas_pixels(page), first_image)


def test04_bad_input_in_the_page(page):
    """An iso outside the range and a file that does not load are refused with a
    message in the page; the view keeps working."""
    field = page.find_element("id", "iso-value")
    field.clear()
    field.send_keys("500\n")
    wait_for(page, "viewer.errors.length >= 1")
    assert "strictly within" in page.execute_script("return viewer.errors[0]")
    assert page.find_element("id", "error").is_displayed()
    page.find_element("id", "open-path").send_keys("/nonexistent/head.den")
    page.find_element("id", "open").click()
    message = wait_for(page, "viewer.errors.find(e => e.includes('head.den'))")
    assert "not found" in message
    set_slider(page, 60)
    image = refined_after_last_request(page)
    assert foreground(image) > 0.03


def test05_tab_closed_mid_render(browser, server):
    """A tab closed while its pass renders leaves the server serving other tabs."""
    main = browser.current_window_handle
    browser.switch_to.new_window("tab")
    browser.get(server.url)
    wait_for(browser, "window.viewer && viewer.frames > 0")
    drag(browser, 200, 0, steps=4)                # keeps the render thread busy ...
    browser.close()                               # ... while the tab goes away
    browser.switch_to.window(main)
    time.sleep(0.5)
    browser.get(server.url)
    wait_for(browser, f"window.viewer && viewer.lastFrame && viewer.lastFrame.spp >= {MAX_SPP}")
    assert server.proc.poll() is None


def test06_port_in_use(server):
    """A second viewer on the same port stops with a clear message (exit status 2)."""
    run = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "view", str(BRAIN),
                          "--no-browser", "--port", str(server.port)],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2
    assert f"port {server.port} on 127.0.0.1 is in use" in run.stderr
    assert "Traceback" not in run.stderr
    assert server.proc.poll() is None


def test07_file_that_does_not_load(tmp_path):
    """On the terminal: a volume that does not load, or a scene given an iso outside
    its data range, exits 2 with one line."""
    bad = tmp_path / "broken.den"
    bad.write_bytes(b"not a volume")
    run = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "view", str(bad),
                          "--no-browser", "--port", "0"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2
    assert run.stderr.startswith("isomitsuba: error: ") and "broken.den" in run.stderr
    # A scene whose iso-surface gets an iso-value outside the data range
    run = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "view",
                          str(ROOT / "scenes" / "brain.xml"), "--iso", "500",
                          "--no-browser", "--port", "0"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2
    assert "strictly within" in run.stderr and "Traceback" not in run.stderr


def test08_touch_pinch_zooms(page):
    """Two touch pointers moving apart zoom in: the page sends zoom requests and the
    surface grows in the image."""
    before = refined_after_last_request(page)
    page.execute_script("""
        const c = document.getElementById('view'), r = c.getBoundingClientRect();
        const ev = (type, id, x) => c.dispatchEvent(new PointerEvent(type, {pointerId: id,
            bubbles: true, clientX: r.left + x, clientY: r.top + 256, pointerType: 'touch',
            isPrimary: id === 1, buttons: 1}));
        ev('pointerdown', 1, 200); ev('pointerdown', 2, 300);
        for (let k = 1; k <= 10; k++) { ev('pointermove', 1, 200 - 8 * k);
                                        ev('pointermove', 2, 300 + 8 * k); }
        ev('pointerup', 1, 120); ev('pointerup', 2, 380);""")
    wait_for(page, "viewer.sentKinds.includes('still')")
    after = refined_after_last_request(page)
    assert foreground(after) > 1.3 * foreground(before)
