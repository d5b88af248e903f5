"""The one real-browser test: headless Chromium opens the viewer, the screenshot shows the cloud
and the candidates, and a click on a candidate selects it (through viser's click path).

Chromium is driven over the DevTools protocol (console/viewer/_browser.py); it is skipped when no
chromium is installed (scripts/bootstrap.sh installs Debian's as root) or when it cannot start.
Software WebGL is slow, and slower on a loaded machine: every wait is for an event (the page
connected, the scene drawn, the click received) with a generous deadline (tests/waiting.py).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from console.viewer import Viewer, ViewerState
from console.viewer._browser import HeadlessChromium, find_chromium, project
from console.viewer._viewer import TABLE_COLOR, TARGET_COLOR, WORKSPACE_COLOR
from hardware.tasks import ROPE
from tests.console.viewer.conftest import ring_candidates
from tests.waiting import deadline, wait_for

pytestmark = [
    pytest.mark.skipif(
        find_chromium() is None,
        reason="chromium is not installed (scripts/bootstrap.sh installs it as root: apt-get install -y chromium)",
    ),
    pytest.mark.timeout(900),
]


def nearest_is(img: np.ndarray, refs: dict[str, np.ndarray], name: str) -> np.ndarray:
    """Mask of pixels whose nearest reference colour is ``refs[name]`` (robust to shading)."""
    keys = list(refs)
    pal = np.stack([np.asarray(refs[k], float) for k in keys])
    d = ((img[..., None, :].astype(float) - pal) ** 2).sum(-1)
    return d.argmin(-1) == keys.index(name)


def pinkish(img: np.ndarray) -> np.ndarray:
    """Pixels of the selection halo: magenta blended with what is behind it."""
    r, gr, b = (img[..., k].astype(int) for k in range(3))
    return (r > 150) & (r - gr > 50) & (b - gr > 40)


def window(mask: np.ndarray, xy: tuple[float, float], r: int = 14) -> int:
    x, y = int(round(xy[0])), int(round(xy[1]))
    return int(mask[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1].sum())


def start_chromium() -> HeadlessChromium:
    """A headless Chromium page, or a skip that says why it could not start."""
    try:
        return HeadlessChromium(1280, 800, timeout=deadline(120))
    except (OSError, RuntimeError) as exc:  # exited at once, or no DevTools page within the deadline
        pytest.skip(f"chromium is installed but could not start: {exc}")


def screenshot_until(browser: HeadlessChromium, ok, timeout: float) -> np.ndarray:
    """Screenshots until ``ok(image)`` holds or ``timeout`` passes; the last one (the caller asserts
    on it, so a miss says what was on screen)."""
    end = time.monotonic() + timeout
    while True:
        img = browser.screenshot()
        if ok(img) or time.monotonic() > end:
            return img
        time.sleep(0.5)


def test_chromium_shows_cloud_and_candidates_and_a_click_selects(rope_cloud):
    cands = ring_candidates(8)
    state = ViewerState(cloud=rope_cloud, task=ROPE, candidates=cands, rewards=np.linspace(0.0, 1.0, 8))
    viewer = Viewer(state, port=0)
    selected: list[int] = []
    viewer.on_select(selected.append)
    browser = None
    try:
        browser = start_chromium()
        browser.navigate(viewer.url)
        assert wait_for(lambda: viewer.server.get_clients(), deadline(120)), "the page never connected to the viewer"
        client = next(iter(viewer.server.get_clients().values()))
        assert wait_for(lambda: client.camera.update_timestamp != 0.0, deadline(120)), "the page sent no camera"

        cols = viewer.handles.candidate_colors
        refs = {
            "white": (255, 255, 255),
            "table": TABLE_COLOR,
            "target": TARGET_COLOR,
            "workspace": WORKSPACE_COLOR,
            "cloud": np.median(rope_cloud.colors, axis=0),
            **{f"c{i}": cols[i] for i in range(len(cols))},
        }

        def starts_now() -> dict[int, tuple[float, float]]:  # the page may still be moving its camera
            return {i: project(client.camera, cands[i, 0]) for i in range(len(cands))}

        def drawn(img: np.ndarray) -> bool:
            starts = starts_now()
            return nearest_is(img, refs, "cloud").sum() > 1000 and all(
                window(nearest_is(img, refs, f"c{i}"), starts[i]) > 20 for i in (0, 4, 7))

        # The scene fades in (software WebGL): wait until it is drawn, then check what is on screen.
        img = screenshot_until(browser, drawn, deadline(120))
        cam, starts = client.camera, starts_now()
        assert (cam.image_width, cam.image_height) == (1280, 800)
        # The cloud is on screen ...
        assert nearest_is(img, refs, "cloud").sum() > 1000
        # ... and so are the candidates, in their reward colours, where the camera puts them.
        for i in (0, 4, 7):
            assert window(nearest_is(img, refs, f"c{i}"), starts[i]) > 20, (
                f"candidate {i} not drawn at {starts[i]}"
            )

        # A click on candidate 5's start marker selects it in the viewer and reaches on_select.
        browser.click(*starts[5])
        assert wait_for(lambda: selected, deadline(120)), "the click did not reach on_select"
        assert selected == [5] and viewer.state.selected == 5
        # The magenta halo (translucent, so pink on screen) now surrounds candidate 5.
        before = window(pinkish(img), starts[5], r=30)
        img2 = screenshot_until(browser, lambda im: window(pinkish(im), starts[5], r=30) > before + 50, deadline(120))
        assert window(pinkish(img2), starts[5], r=30) > before + 50, (before, window(pinkish(img2), starts[5], r=30))
    finally:
        if browser is not None:
            browser.close()
        viewer.close()


class RingProposer:
    """Eight far-apart pick-and-place candidates on a ring, so a click lands on exactly one."""

    def propose(self, cloud, n=8, seed=None):
        return [ROPE.make_action(c) for c in ring_candidates(8)]


@pytest.mark.asyncio
async def test_a_click_on_a_candidate_in_chromium_moves_the_selection_in_the_console(tmp_path):
    import asyncio

    from console.runtime.wiring import build_cell_loop
    from console.tui.app import ConsoleApp
    from sessions import open_store
    from tests.console.tui.test_app import ready, wait_until

    store = open_store(tmp_path / "sessions")
    setup = build_cell_loop("rope", store, "guided", seed=1)
    setup.loop.proposer = RingProposer()
    viewer = Viewer(port=0)
    browser = None
    try:
        browser = start_chromium()
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert viewer.state.n == 8 and app.selected == 0 and viewer.state.selected == 0
            await asyncio.to_thread(browser.navigate, viewer.url)
            await wait_until(pilot, lambda: viewer.server.get_clients())
            client = next(iter(viewer.server.get_clients().values()))
            await wait_until(pilot, lambda: client.camera.update_timestamp != 0.0)
            # The page fades the scene in (software WebGL is slow at first): click until it lands.
            end = time.monotonic() + deadline(120)
            while app.selected != 5 and time.monotonic() < end:
                await asyncio.to_thread(browser.click, *project(client.camera, ring_candidates(8)[5, 0]))
                for _ in range(20):  # up to ~2 s for this click to arrive before the next one
                    await pilot.pause(0.1)
                    if app.selected == 5:
                        break
            assert app.selected == 5, f"the click never reached the console (selected {app.selected})"
            assert app.table.cursor_row == 5 and viewer.state.selected == 5
            await pilot.press("up")  # and back: the table's cursor moves the viewer's highlight
            assert viewer.state.selected == 4
    finally:
        if browser is not None:
            browser.close()
        viewer.close()
        setup.close()
        store.close()
