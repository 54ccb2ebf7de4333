"""The rating app in a real browser: Playwright driving Debian's chromium against `rate serve`'s app on uvicorn.

An invited rater passes welcome, consent, instructions and demographics, sees that the slider stays hidden
until the animation has played to the end, rates episodes including the controls and their repeats,
reloads mid-way and continues where they were, then sends; `rate export` and `raters quality` read it.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from ratekit import SMALL_DESIGN, build_archive

from socnav_stream.catalogue import Catalogue
from socnav_stream.cli import main
from socnav_stream.rating import RatingService, RatingStore, ServeConfig
from socnav_stream.rating.app import create_app
from socnav_stream.testing import wait_until

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[str, Path, RatingStore]]:
    import uvicorn

    root = tmp_path / "archive"
    build_archive(root, 6)
    cat = Catalogue.open(root)
    store = RatingStore(cat)
    service = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, speed=4.0))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(service), host="127.0.0.1", port=port, log_level="warning",
                                           access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_until(lambda: server.started, timeout=20)
    try:
        yield f"http://127.0.0.1:{port}", root, store
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        cat.close()


def _rate(page: object, value: float, *, replay: bool = False) -> int:
    """Play the current item to the end, set the slider to `value`, press next; returns the rated position."""
    p = page  # playwright.sync_api.Page
    pos = int(p.get_attribute("#scene", "data-position"))  # type: ignore[attr-defined]
    assert p.is_hidden("#slider-box")  # type: ignore[attr-defined]
    p.click("#scene")  # type: ignore[attr-defined]
    p.wait_for_selector("#scene[data-ended='true']")  # type: ignore[attr-defined]
    p.wait_for_selector("#slider-box", state="visible")  # type: ignore[attr-defined]
    if replay:
        p.click("#replay")  # type: ignore[attr-defined]
        p.wait_for_selector("#scene[data-playing='false']")  # type: ignore[attr-defined]
    box = p.locator("#slider").bounding_box()  # type: ignore[attr-defined]
    # the track runs from 40/640 to 600/640 of the canvas width
    x = box["width"] * (40 + value * 560) / 640
    p.click("#slider", position={"x": x, "y": box["height"] * 26 / 76})  # type: ignore[attr-defined]
    got = float(p.get_attribute("#slider", "data-value"))  # type: ignore[attr-defined]
    assert abs(got - value) < 0.02
    p.click("#next")  # type: ignore[attr-defined]
    return pos


def test_rater_session_in_chromium(served: tuple[str, Path, RatingStore], tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    from playwright.sync_api import sync_playwright

    url, root, store = served
    capsys.readouterr()
    assert main(["rate", "invite", "--archive", str(root), "--count", "1", "--base-url", url]) == 0
    link = capsys.readouterr().out.strip()
    assert link.startswith(url + "/r/")
    scores = [0.2, 0.9, 0.5, 0.35, 0.75, 0.85, 0.3]
    shot = tmp_path / "rating-page.png"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 800, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(link)
            page.wait_for_selector("#page-welcome", state="visible")
            page.click("#welcome-next")
            assert page.is_disabled("#consent-next")
            page.check("#consent-box")
            page.click("#consent-next")
            page.wait_for_selector("#page-instructions", state="visible")
            page.click("#instructions-next")
            page.wait_for_selector("#page-demographics", state="visible")
            page.select_option("#country", "GB")
            page.fill("#age", "34")
            page.select_option("#gender", "non-binary")
            page.click("#demo-next")
            page.wait_for_selector("#page-rating", state="visible")
            page.wait_for_selector("#scene[data-position='0']")

            # an answer is required before "next", and the slider only appears once the animation has ended
            assert page.is_hidden("#slider-box")
            page.click("#next")
            assert "rating" in page.text_content("#rate-problem").lower()
            assert page.get_attribute("#scene", "data-position") == "0"

            for q in range(3):
                assert _rate(page, scores[q], replay=(q == 2)) == q
                page.wait_for_selector(f"#scene[data-position='{q + 1}']")
            assert page.text_content("#context") == SMALL_DESIGN.control_at(3).context  # position 3: a control

            page.reload()  # progress survives: back at position 3, slider hidden again
            page.wait_for_selector("#page-rating", state="visible")
            page.wait_for_selector("#scene[data-position='3']")
            assert page.is_hidden("#slider-box")

            for q in range(3, 7):
                if q == 4:
                    page.click("#scene")
                    page.wait_for_selector("#slider-box", state="visible")
                    page.screenshot(path=str(shot))
                    page.reload()
                    page.wait_for_selector("#scene[data-position='4']")
                assert _rate(page, scores[q]) == q
                page.wait_for_selector(f"#scene[data-position='{q + 1}']")
            page.click("#send")
            page.click("#send-yes")
            page.wait_for_selector("#page-done", state="visible")
            assert not errors, errors
        finally:
            browser.close()
    with capsys.disabled():
        print(f"\nrating page screenshot: {shot}")
    assert shot.stat().st_size > 10_000

    answers = store.answers()
    assert [a.position for a in answers] == list(range(7))
    assert [round(a.score, 2) for a in answers] == pytest.approx(scores, abs=0.02)
    assert [a.kind for a in answers] == ["random", "control", "random", "control", "random", "repeat", "repeat"]
    assert answers[2].replays == 1 and all(a.time_to_answer is not None for a in answers)
    rater = store.raters()[0]
    assert rater.demographics == {"country": "GB", "age": 34, "gender": "non-binary"} and rater.finished_at

    out = tmp_path / "export"
    capsys.readouterr()
    assert main(["rate", "export", "--archive", str(root), "--out", str(out)]) == 0
    assert main(["raters", "quality", str(out / "ratings"), "--design", str(out / "design.json"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["files"] == 1 and report["raters"][0]["valid"] and not report["raters"][0]["design_mismatches"]
    assert report["raters"][0]["answers"] == 7
