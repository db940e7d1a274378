"""torchrig.report.build: a run's report/ from stand-in rigs (the errors are known in closed form).

tests/test_pipeline.py and tests/test_cli.py build reports of real runs; here: which sets are plotted, the curves'
numbers, the recorded LBS-only curves a re-evaluation keeps, and that a broken file leaves the old report as it was.
"""

from __future__ import annotations

import json
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from torchrig.errors import RunError
from torchrig.report.build import is_sequence_set, write_report

DIAG, OFFSET, V, J = 2.0, 0.05, 6, 3  # the converted rig is off by OFFSET along x: 2.5 % of the diagonal


def _target(poses) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    rest = np.arange(V * 3, dtype=np.float64).reshape(V, 3) / 10
    return rest[None] + p[:, :1, :3]  # each pose moves the whole mesh


class _Runtime:
    def __init__(self):
        self.calls = []

    def deform(self, poses: np.ndarray) -> np.ndarray:
        self.calls.append(poses.dtype)
        return _target(poses) + np.array([OFFSET, 0, 0])


SOURCE = NS(bbox_diagonal=lambda: DIAG)


def _poses(Q: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(Q, J, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _sets() -> dict[str, tuple]:
    out = {}
    for name, q in (("clip:walk", 4), ("poses:my set/1", 3), ("test", 5), ("train", 2)):
        p = _poses(q, seed=q)
        out[name] = (p, torch.from_numpy(_target(p)))
    return out


@pytest.fixture
def run_dir(tmp_path):
    (tmp_path / "metrics.json").write_text("{}")
    return tmp_path


@pytest.fixture
def stub_plots(monkeypatch):
    """The clip plots as placeholder files (matplotlib takes a few tenths of a second a plot); their calls."""
    import torchrig.report.build as build

    calls = []

    def plot(path, name, fps, curves):
        calls.append((path.name, name, sorted(curves)))
        path.write_bytes(b"png")

    monkeypatch.setattr(build, "plot_clip_errors", plot)
    return calls


def _write(run_dir, **kw):
    kw.setdefault("viewer", False)
    return write_report(run_dir, _Runtime(), _sets(), SOURCE, **kw)


@pytest.mark.parametrize(
    ("name", "want"),
    [("clip:walk", True), ("poses:set", True), ("clip:", True), ("test", False), ("train", False),
     ("clips:x", False), ("walk:clip:", False), ("Clip:x", False)],
)  # fmt: skip
def test_is_sequence_set(name, want):
    assert is_sequence_set(name) is want


def test_only_the_sequences_are_plotted_with_their_errors(run_dir):
    index = _write(run_dir, fps=24.0)
    assert index == run_dir / "report" / "index.html" and index.is_file()
    curves = json.loads((run_dir / "report" / "clip_errors.json").read_text())
    assert sorted(curves) == ["clip:walk", "poses:my set/1"]
    want = 100 * OFFSET / DIAG
    for name, q in (("clip:walk", 4), ("poses:my set/1", 3)):
        c = curves[name]
        assert c["fps"] == 24.0 and set(c) == {"fps", "converted"}  # no baseline, nothing recorded
        np.testing.assert_allclose(c["converted"]["rmse_pct"], [want] * q, rtol=1e-5)
        np.testing.assert_allclose(c["converted"]["max_pct"], [want] * q, rtol=1e-5)
    pngs = sorted(p.name for p in (run_dir / "report").glob("clip_*.png"))
    assert len(pngs) == 2 and all("/" not in p for p in pngs)  # file-safe names
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in (run_dir / "report").glob("clip_*.png"))


def test_the_runtime_gets_float32_poses(run_dir, stub_plots):
    rt = _Runtime()
    write_report(run_dir, rt, _sets(), SOURCE, viewer=False)
    assert rt.calls == [np.float32, np.float32]


def test_a_baseline_adds_its_curve_and_a_re_evaluation_keeps_it(run_dir, stub_plots):
    def baseline(poses):
        return torch.from_numpy(_target(poses)) + torch.tensor([0.0, 0, 0.2], dtype=torch.float64)

    _write(run_dir, baseline=baseline)
    path = run_dir / "report" / "clip_errors.json"
    first = json.loads(path.read_text())
    np.testing.assert_allclose(first["clip:walk"]["LBS-only"]["rmse_pct"], [10.0] * 4, rtol=1e-6)
    assert stub_plots[0][2] == ["LBS-only", "converted"]
    _write(run_dir)  # from the run directory's files: no baseline, the recorded curves stay
    assert stub_plots[2:] == stub_plots[:2]  # the same files, the same curves
    again = json.loads(path.read_text())
    assert again["clip:walk"]["LBS-only"] == first["clip:walk"]["LBS-only"]
    assert again["poses:my set/1"]["LBS-only"] == first["poses:my set/1"]["LBS-only"]


def test_stale_plots_are_removed(run_dir, stub_plots):
    (run_dir / "report").mkdir()
    (run_dir / "report" / "clip_old.png").write_bytes(b"old")
    (run_dir / "report" / "other.png").write_bytes(b"kept")
    _write(run_dir)
    assert not (run_dir / "report" / "clip_old.png").exists()
    assert (run_dir / "report" / "other.png").read_bytes() == b"kept"


@pytest.mark.parametrize(
    "entry",
    [
        {"LBS-only": {"rmse_pct": [1.0, 2.0], "max_pct": [1.0, 2.0, 3.0, 4.0]}},  # another number of frames
        {"LBS-only": {"rmse_pct": [1.0] * 4}},  # max_pct missing
        {"LBS-only": {"rmse_pct": [True] * 4, "max_pct": [1.0] * 4}},  # not numbers
        {"LBS-only": {"rmse_pct": ["1"] * 4, "max_pct": [1.0] * 4}},
        {"LBS-only": [1.0, 2.0]},
        [1, 2],  # not an entry at all
    ],
)
def test_a_broken_recorded_curve_fails_and_leaves_the_old_report(run_dir, entry):
    report = run_dir / "report"
    report.mkdir()
    old = json.dumps({"clip:walk": entry})
    (report / "clip_errors.json").write_text(old)
    (report / "clip_walk.png").write_bytes(b"old plot")
    with pytest.raises(RunError, match=r"clip_errors\.json: clip:walk: LBS-only must hold rmse_pct and max_pct, 4"):
        _write(run_dir)
    assert (report / "clip_errors.json").read_text() == old and (report / "clip_walk.png").read_bytes() == b"old plot"
    assert not (report / "index.html").exists()


def test_an_entry_without_a_recorded_curve_gets_none(run_dir, stub_plots):
    report = run_dir / "report"
    report.mkdir()
    (report / "clip_errors.json").write_text(json.dumps({"clip:walk": {"fps": 30, "converted": {}}, "gone": 1}))
    _write(run_dir)
    curves = json.loads((report / "clip_errors.json").read_text())
    assert "LBS-only" not in curves["clip:walk"] and "gone" not in curves


def test_clip_errors_that_are_not_json_fail(run_dir):
    (run_dir / "report").mkdir()
    (run_dir / "report" / "clip_errors.json").write_text("{not json")
    with pytest.raises(RunError, match="invalid JSON"):
        _write(run_dir)


def test_a_missing_metrics_file_fails(tmp_path):
    with pytest.raises(RunError):
        write_report(tmp_path, _Runtime(), _sets(), SOURCE, viewer=False)
