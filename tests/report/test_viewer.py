"""report/viewer.html in headless Chromium: served on localhost, it loads without console errors, plays the
clip, and the converted mesh (rig.glb skinned by three.js) moves with the frame.

Needs Debian's ``chromium`` (/usr/bin/chromium, or $CHROMIUM) and ``playwright-core`` from npm in
``.playwright/`` (``.ci/run`` installs both). Skipped, saying so, only where Chromium is not installed.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
from browser import CHROMIUM, PLAYWRIGHT, ROOT, QuietHandler, _silhouette

from torchrig.cli import main

RIGGED = ROOT / "tests" / "assets" / "RiggedSimple.glb"
SMALL = ["sampling.budget=40", "sampling.per_joint=6", "sampling.test_poses=12", "fit.max_helpers=1",
         "fit.max_rounds=3", "fit.max_rounds_per_helper=2", "refine.iterations=5", "run.progress=false",
         "evaluate.image=false", "evaluate.baseline=false"]  # fmt: skip


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    if not Path(CHROMIUM).is_file():
        msg = f"SKIPPED: Chromium is not installed ({CHROMIUM} missing; apt-get install -y chromium)"
        print(msg)
        pytest.skip(msg)
    assert (PLAYWRIGHT / "playwright-core").is_dir(), "npm install --prefix .playwright playwright-core (see .ci/run)"
    assert shutil.which("node"), "Node.js is needed to drive Chromium through playwright-core"
    run = tmp_path_factory.mktemp("viewer") / "rig"
    assert main(["convert", str(RIGGED), f"run.dir={run}", *SMALL]) == 0
    handler = functools.partial(QuietHandler, directory=str(run))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield run, f"http://127.0.0.1:{httpd.server_address[1]}/report/viewer.html"
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_viewer_plays_the_clip_and_the_converted_mesh_moves(served, tmp_path):
    run, url = served
    env = {**os.environ, "NODE_PATH": str(PLAYWRIGHT), "CHROMIUM": CHROMIUM}
    r = subprocess.run(
        ["node", str(ROOT / "tests" / "viewer_check.js"), url, str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["errors"] == [] and out["failed"] == [], out
    assert out["frames"] == 63  # RiggedSimple's clip at 30 fps
    before, after = out["played"]
    assert after != before  # play advances the frame by itself
    first, middle = (_silhouette(Path(p)) for p in out["shots"])
    assert first.sum() > 500 and middle.sum() > 500  # the mesh is on screen in both frames
    changed = (first ^ middle).sum() / max(first.sum(), middle.sum())
    assert changed > 0.2, f"the converted mesh's silhouette barely changed between frames ({changed:.3f})"
