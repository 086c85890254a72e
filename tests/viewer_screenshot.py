"""Regenerate the README's viewer screenshot (``docs/img/viewer.png``).

    .venv/bin/python tests/viewer_screenshot.py [OUT.png]

Starts ``opsim view`` on the default scene, opens it in headless Chromium (as the end-to-end
test does, see ``tests/test_viewer.py``), picks a particle of the cantilever so that its group
shows, and saves a palette PNG.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from playwright.sync_api import sync_playwright

from test_viewer import CHROMIUM_FLAGS, ROOT, _chromium, _Server, _wait, body_mask


def main(out: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        server = _Server(tmp, options=())  # full quality
        try:
            _wait(lambda: server.state()["steps"] > 0, 30, "the viewer")
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=_chromium(), args=CHROMIUM_FLAGS)
                page = browser.new_page(viewport={"width": 1100, "height": 620})
                page.goto(f"http://127.0.0.1:{server.port}")
                page.wait_for_selector("canvas", timeout=30_000)
                page.add_style_tag(content=".mantine-Notifications-root{display:none!important}")
                colors = server.state()["colors"]
                shot = tmp / "shot.png"
                panel_x = int(page.get_by_role("button", name="Pause").bounding_box()["x"]) - 30

                def cantilever():
                    page.screenshot(path=str(shot))
                    mask = body_mask(np.asarray(Image.open(shot).convert("RGB")), colors[-1])
                    mask[:, panel_x:] = False
                    return mask if mask.sum() > 500 else None

                mask = _wait(cantilever, 60, "the cantilever")
                _wait(lambda: server.state()["time"] > 2.5, 30, "the bear to land")
                ys, xs = np.nonzero(mask)
                page.mouse.click(float(np.percentile(xs, 70)), float(np.median(ys)))
                _wait(lambda: server.state()["picked"] is not None, 10, "a picked particle")
                time.sleep(1.5)
                page.screenshot(path=str(shot))
                browser.close()
        finally:
            server.close()
        img = Image.open(shot).convert("RGB").quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        out.parent.mkdir(parents=True, exist_ok=True)
        img.save(out, optimize=True)
        print(f"wrote {out} ({out.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "img" / "viewer.png")
