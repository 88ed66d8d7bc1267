"""The annotation page in a real browser: Debian's chromium driven by Playwright.

Playwright never downloads a browser here: it launches /usr/bin/chromium, which the
``chromium`` fixture of tests/conftest.py installs with apt-get when missing (as root);
without it the test is skipped.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dexknot.annotate.proposals import load_proposer

from tests.conftest import CHROMIUM_ARGS

from .conftest import KEYPOINTS, scene_recording, small_track_params


@pytest.mark.slow
def test_place_ten_points_and_save_then_accept_proposals(recordings_dir, encoder_dir, serve, chromium, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (dev extra) is not installed")
    server = serve(recordings_dir)
    proposed_dir = tmp_path / "to_propose"
    scene_recording(proposed_dir / "bag01_VC_005", annotated=False)
    proposer = load_proposer(encoder_dir, small_track_params(), similarity_threshold=0.5, seed=0)
    proposing_server = serve(proposed_dir, proposer)
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(chromium), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 600})
            page.goto(server.url)
            sync_api.expect(page.locator("#status")).to_contain_text("click to place keypoint 1")
            sync_api.expect(page.locator("#progress")).to_have_text("1 of 2 recordings annotated")
            box = page.locator("#frame").bounding_box()
            scale = box["width"] / 160.0
            for u, v in KEYPOINTS:
                page.mouse.click(box["x"] + (u + 0.5) * scale, box["y"] + (v + 0.5) * scale)
            page.mouse.click(box["x"] + 9.5 * scale, box["y"] + 9.5 * scale)  # an 11th click places nothing
            sync_api.expect(page.locator("#status")).to_contain_text("all 10 keypoints placed")
            page.keyboard.press("s")
            sync_api.expect(page.locator("#status")).to_contain_text("saved")
            sync_api.expect(page.locator("#progress")).to_have_text("2 of 2 recordings annotated")

            page.goto(proposing_server.url)  # with an encoder: the 10 points arrive proposed
            sync_api.expect(page.locator("#status")).to_contain_text("proposed by the encoder")
            sync_api.expect(page.locator("#legend li.placed")).to_have_count(10)
            page.keyboard.press("s")
            sync_api.expect(page.locator("#status")).to_contain_text("10 proposals accepted, 0 moved")
        finally:
            browser.close()
    saved = json.loads((recordings_dir / "bag01_VC_000" / "annotations.json").read_text())
    assert saved["frame"] == 0
    np.testing.assert_allclose(saved["keypoints"], KEYPOINTS, atol=1.0)
    accepted = json.loads((proposed_dir / "bag01_VC_005" / "annotations.json").read_text())
    assert accepted["proposal"]["n_accepted"] == 10
    assert np.linalg.norm(np.asarray(accepted["keypoints"]) - KEYPOINTS, axis=1).max() < 5.0
