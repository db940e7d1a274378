"""kill -9 at every stage, then ``resume=true``: the same metrics as an uninterrupted run; one process per run dir.

``scripts/train.py`` runs in a subprocess through a small driver that pauses it at a named point (only in
this test: the driver wraps library functions before the script imports the pipeline); the test then sends
SIGKILL, so the process gets no chance to clean up, exactly as with ``kill -9``. The kills form a chain on one
run directory (killed during sampling -> resume killed during the fit -> ... -> resume killed during export ->
resume to the end), so every kill point is resumed from once and the whole chain costs two exports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "simpleskin_dqs.yaml"  # 10 vertices, 2 joints, one animation clip
# run.checkpoint_seconds=0: a checkpoint after every fit round, which these tests kill and resume from
TINY = ["sampling.budget=40", "sampling.per_joint=8", "sampling.test_poses=8", "fit.max_rounds=4",
        "fit.max_rounds_per_helper=2", "refine.iterations=10", "evaluate.baseline=false", "evaluate.image=false",
        "run.progress=false", "run.checkpoint_seconds=0"]  # fmt: skip
TIMEOUT = 120.0

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")

# Runs scripts/train.py; pauses (sleeps, for the test to SIGKILL it) at TORCHRIG_TEST_PAUSE_AT, after writing
# its pid to TORCHRIG_TEST_PAUSE_FLAG. The wrapped functions are looked up at call time by the pipeline.
DRIVER = r"""
import os, runpy, sys, time
where, flag = os.environ["TORCHRIG_TEST_PAUSE_AT"], os.environ["TORCHRIG_TEST_PAUSE_FLAG"]

def pause(name):
    if name == where:
        with open(flag + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(flag + ".tmp", flag)
        time.sleep(600)

def wrap(owner, attr, name, after=False, when=lambda *a, **k: True):
    real = getattr(owner, attr)
    def wrapped(*a, **k):
        if not after and when(*a, **k):
            pause(name)
        out = real(*a, **k)
        if after and when(*a, **k):
            pause(name)
        return out
    setattr(owner, attr, wrapped)

import torchrig.controller.estimator, torchrig.export.bundle, torchrig.monitor, torchrig.sampling, torchrig.stages
wrap(torchrig.sampling, "select_poses", "sampling", after=True)  # poses chosen, not yet checkpointed
wrap(torchrig.monitor.TrainMonitor, "on_round", "fit", after=True, when=lambda s, f, info: info["round"] == 2)
wrap(torchrig.controller.estimator.LassoController, "fit", "controller")
wrap(torchrig.stages, "refine_rig", "refine")
wrap(torchrig.export.bundle, "write_rig_glb", "export")  # controller.onnx written into .export.tmp-*
sys.argv = [sys.argv[1], *sys.argv[2:]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")


def _train_args(run_dir: Path, *extra: str) -> list[str]:
    return [str(ROOT / "scripts" / "train.py"), "--config", str(CONFIG), *TINY, f"run.dir={run_dir}", *extra]


def _train(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *_train_args(run_dir, *extra)], capture_output=True, text=True,
                          env=_env(), timeout=TIMEOUT)  # fmt: skip


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_orphans():
    """A failing test leaves no paused train.py behind."""
    yield
    while _STARTED:
        p = _STARTED.pop()
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)


def _start_paused(run_dir: Path, where: str, flag: Path, *extra: str) -> subprocess.Popen:
    """Start train.py, wait until it pauses at ``where`` (returns the still-running process)."""
    env = dict(_env(), TORCHRIG_TEST_PAUSE_AT=where, TORCHRIG_TEST_PAUSE_FLAG=str(flag))
    flag.unlink(missing_ok=True)
    out = flag.with_name(f"{where}.log")
    with open(out, "w") as f:  # a file, not a pipe: a chatty child never blocks on a full pipe
        proc = subprocess.Popen([sys.executable, "-c", DRIVER, *_train_args(run_dir, *extra)], env=env, stdout=f,
                                stderr=subprocess.STDOUT)  # fmt: skip
    _STARTED.append(proc)
    t0 = time.monotonic()
    while not flag.exists():
        if proc.poll() is not None:
            raise AssertionError(f"train.py ended (exit {proc.returncode}) before {where}:\n{out.read_text()}")
        if time.monotonic() - t0 > TIMEOUT:
            proc.kill()
            raise AssertionError(f"train.py did not reach {where} in {TIMEOUT} s")
        time.sleep(0.05)
    assert int(flag.read_text()) == proc.pid
    return proc


def _kill9(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def _checkpoint_keys(partial: Path) -> set[str]:
    import torch

    path = partial / "checkpoints" / "state.pt"
    return set(torch.load(path, weights_only=True)) if path.exists() else set()


def _results(run: Path) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    return {"sets": m["sets"], "before_refine": m["before_refine"], "helpers": m["helpers"],
            "rounds": len(m["fit_history"]), "fit_rmse": [h["rmse"] for h in m["fit_history"]]}  # fmt: skip


def _assert_same(a: dict, b: dict) -> None:
    assert a["helpers"] == b["helpers"] and a["rounds"] == b["rounds"]
    assert a["fit_rmse"] == pytest.approx(b["fit_rmse"], rel=1e-9, abs=1e-12)
    for group in ("sets", "before_refine"):
        assert set(a[group]) == set(b[group])
        for name in a[group]:
            for key in ("rmse", "max", "mean"):
                assert a[group][name][key] == pytest.approx(b[group][name][key], rel=1e-6, abs=1e-12), (group, name)


def test_kill_9_at_every_stage_then_resume_reaches_the_same_metrics(tmp_path):
    # the uninterrupted reference runs beside the chain
    ref_dir = tmp_path / "ref"
    with open(tmp_path / "ref.log", "w") as f:
        ref = subprocess.Popen([sys.executable, *_train_args(ref_dir)], env=_env(), stdout=f, stderr=subprocess.STDOUT)
    _STARTED.append(ref)
    run, partial, flag = tmp_path / "cut", tmp_path / "cut.partial", tmp_path / "paused"

    _kill9(_start_paused(run, "sampling", flag))
    assert (partial / ".torchrig-run").is_file() and _checkpoint_keys(partial) == set()

    _kill9(_start_paused(run, "fit", flag, "resume=true"))  # resumes a run killed before its first checkpoint
    state = _checkpoint_keys(partial)
    assert {"sets", "fit"} <= state and "fit_done" not in state  # killed mid-fit, after round 2's checkpoint

    p = _start_paused(run, "controller", flag, "resume=true")
    # a second process on the same run directory is refused while the first holds it (resume or not)
    for extra in (["resume=true"], []):
        r = _train(run, *extra)
        assert r.returncode == 2 and "in use by another torchrig process" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    assert "fit_done" in _checkpoint_keys(partial)  # nothing of the holder's state was touched
    _kill9(p)

    _kill9(_start_paused(run, "refine", flag, "resume=true"))
    _kill9(_start_paused(run, "export", flag, "resume=true"))
    leftovers = list(partial.glob(".export.tmp-*"))
    assert leftovers and (leftovers[0] / "controller.onnx").is_file()  # a half-written export
    assert not run.exists()

    r = _train(run, "resume=true")
    assert r.returncode == 0, r.stderr
    assert not partial.exists() and (run / "export" / "rig.glb").is_file()
    assert not list(run.glob(".export.*")) and not list(run.glob("**/*.tmp")) and not (run / ".lock").exists()

    assert ref.wait(timeout=TIMEOUT) == 0, (tmp_path / "ref.log").read_text()
    _assert_same(_results(run), _results(ref_dir))
