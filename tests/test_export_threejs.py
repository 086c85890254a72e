"""The skinned animation.glb in a real glTF viewer: three.js (GLTFLoader, AnimationMixer,
SkinnedMesh) in headless Chromium poses the skin at several times, and its vertex positions
match the meshes opsim computed.

Needs three.js: ``npm install three`` somewhere and ``OPSIM_THREE=<that>/node_modules/three``
(the test is skipped without it — three.js is not a Python package), plus Chromium and
playwright as for ``tests/test_viewer.py``.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from opsim import Scene, export

PAGE = """<!doctype html><html><body>
<script type="importmap">
{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}
</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
window.pose = async (url, times) => {
  const gltf = await new GLTFLoader().loadAsync(url);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  for (const clip of gltf.animations) mixer.clipAction(clip).play();
  const out = {};
  for (const t of times) {
    mixer.setTime(t);
    gltf.scene.updateMatrixWorld(true);
    gltf.scene.traverse((o) => {
      if (!o.isSkinnedMesh) return;
      o.skeleton.update();
      const p = o.geometry.attributes.position, v = new THREE.Vector3(), a = [];
      for (let i = 0; i < p.count; i++) {
        o.getVertexPosition(i, v);
        v.applyMatrix4(o.matrixWorld);
        a.push(v.x, v.y, v.z);
      }
      (out[o.name] = out[o.name] || []).push(a);
    });
  }
  return {out, clips: gltf.animations.length};
};
window.ready = true;
</script></body></html>
"""

SCENE = """
name = "three"
dt = 0.02
duration = 0.6
[[planes]]
[[bodies]]
name = "ball"
primitive = { kind = "sphere", radius = 0.15 }
position = [0.0, 0.3, 0.4]
velocity = [0.5, 0.0, 0.0]
angular_velocity = [0.0, 4.0, 0.0]
spacing = 0.06
alpha = 0.5
[[bodies]]
name = "bar"
primitive = { kind = "box", size = [0.5, 0.1, 0.1] }
position = [0.0, -0.3, 0.6]
spacing = 0.05
pins = [{ region = "plane", point = [-0.2, 0, 0], normal = [-1, 0, 0] }]
[output]
fps = 25.0
"""


def test_threejs_poses_the_skin_like_opsim(tmp_path):
    three = os.environ.get("OPSIM_THREE")
    if not three or not (Path(three) / "build" / "three.module.js").is_file():
        pytest.skip("set OPSIM_THREE to an npm 'three' package (npm install three)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright (Python) is missing: pip install -e '.[test]'")
    from test_viewer import CHROMIUM_FLAGS, _chromium

    sc = Scene.from_toml(SCENE)
    built = sc.build()
    rec = built.simulate()
    export.write_glb(tmp_path / "a.glb", built, rec)
    (tmp_path / "index.html").write_text(PAGE)
    (tmp_path / "three").symlink_to(Path(three).resolve())
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    frames = [0, 3, 8, len(rec["times"]) - 1]
    times = [float(rec["times"][f] - rec["times"][0]) for f in frames]
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=_chromium(), args=CHROMIUM_FLAGS, headless=True
            )
            try:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{server.server_port}/index.html", timeout=30_000)
                page.wait_for_function("window.ready === true", timeout=30_000)
                res = page.evaluate("([u, t]) => window.pose(u, t)", ["/a.glb", times])
            finally:
                browser.close()
    finally:
        server.shutdown()
    assert res["clips"] == 1
    for k, name in enumerate(["ball", "bar"]):
        got = np.array(res["out"][name]).reshape(len(frames), -1, 3)
        want = export.z_up_to_y_up(rec["vertices"][k][frames])
        scale = float(np.ptp(want.reshape(-1, 3), axis=0).max())
        err = np.abs(got - want).max() / scale
        assert err < 1e-5, (name, err)
    (tmp_path / "result.json").write_text(json.dumps({"times": times}))
