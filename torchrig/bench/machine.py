"""What a measurement ran on: the machine, the versions, the commit, and the load while it ran."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import threading
import time
from importlib.metadata import version
from pathlib import Path

__all__ = ["machine_info", "commit", "LoadSampler"]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(module: str) -> str:
    try:
        return version(module)
    except Exception:  # noqa: BLE001 - a missing package is reported as such
        return "not installed"


def commit() -> str:
    """The checkout's short commit, ``" (with uncommitted changes)"`` appended when tracked files differ."""
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip() or "unknown"  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + (" (with uncommitted changes)" if dirty else "")


def machine_info(threads: int) -> dict:
    """CPU, memory, versions, thread setting, load averages and the checkout's commit."""
    mem = "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory": mem,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": _version("torch"),
        "onnxruntime": _version("onnxruntime"),
        "py-dem-bones": _version("py-dem-bones"),
        "threads": threads,
        "load_before": list(os.getloadavg()),
        "commit": commit(),
    }


class LoadSampler:
    """The 1-minute load average every ``every`` seconds while the measurement runs, appended to ``path`` (kept
    across restarts: a resumed measurement's file holds the load of all of it). A context manager."""

    def __init__(self, path: str | Path, every: float = 30.0):
        self.path, self.every = Path(path), float(every)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            with open(self.path, "a") as f:
                f.write(f"{time.time():.0f} {os.getloadavg()[0]:.2f}\n")
            self._stop.wait(self.every)

    def samples(self) -> list[list[float]]:
        """``[[unix time, load], ...]`` of the whole file."""
        if not self.path.is_file():
            return []
        rows = [line.split() for line in self.path.read_text().splitlines()]
        return [[float(a), float(b)] for a, b in (r for r in rows if len(r) == 2)]

    def __enter__(self) -> LoadSampler:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
