"""Headless Chromium for the viewer tests: where it is, a quiet local server, the converted mesh's silhouette."""

from __future__ import annotations

import http.server
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


PLAYWRIGHT = ROOT / ".playwright" / "node_modules"


BACKGROUND = np.array([0xD8, 0xDA, 0xDF])  # the viewer's clear colour


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # keep the test output clean
        pass


def _silhouette(png: Path) -> np.ndarray:
    """Pixels of the right half (the converted rig) that are not background, labels and control bar cut off."""
    import matplotlib.image

    img = (matplotlib.image.imread(png)[..., :3] * 255).astype(int)
    h, w = img.shape[:2]
    right = img[int(0.1 * h) : int(0.85 * h), w // 2 :]
    return np.abs(right - BACKGROUND).sum(-1) > 30
