"""The run's report/: per-frame error curves and plots, the self-contained HTML page, the viewer's baked data,
and extra evaluation sets (``evaluate.poses``) from a baked source made by scripts/bake_example.py."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from script_loader import load_script

from torchrig.cli import main
from torchrig.io.npz import NpzError, load_baked
from torchrig.report.plots import frame_errors, safe_name
from torchrig.report.posesets import load_pose_sets, save_pose_sets
from torchrig.runtime import RuntimeRig

ROOT = Path(__file__).resolve().parents[1].parent
SIMPLE = ROOT / "tests" / "assets" / "SimpleSkin.gltf"
SMALL = ["sampling.budget=40", "sampling.per_joint=6", "sampling.test_poses=12", "fit.max_helpers=1",
         "fit.max_rounds=3", "fit.max_rounds_per_helper=2", "refine.iterations=5", "run.progress=false"]  # fmt: skip
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("report") / "simpleskin"
    assert main(["convert", str(SIMPLE), f"run.dir={d}", *SMALL]) == 0
    return d


def test_frame_errors_are_per_frame_rmse_and_max():
    y = np.zeros((2, 3, 3))
    p = y.copy()
    p[0, 0, 0] = 3.0  # frame 0: errors (3, 0, 0); frame 1: (4, 4, 4)
    p[1, :, 1] = 4.0
    c = frame_errors(p, y, bbox_diagonal=200.0)  # % of a diagonal of 200: error / 2
    assert c["rmse_pct"] == pytest.approx([np.sqrt(3.0) / 2, 2.0])
    assert c["max_pct"] == pytest.approx([1.5, 2.0])
    assert safe_name("clip:Walk 1/2") == "Walk_1_2"


def test_clip_error_curves_match_the_runtime(run: Path):
    """report/clip_errors.json holds, per frame of the clip, the runtime rig's error and the LBS-only refit's."""
    curves = json.loads((run / "report" / "clip_errors.json").read_text())
    assert list(curves) == ["clip:animation_0"]
    c = curves["clip:animation_0"]
    assert c["fps"] == 30.0 and set(c) == {"fps", "converted", "LBS-only"}
    T = 166
    for rig in ("converted", "LBS-only"):
        assert len(c[rig]["rmse_pct"]) == T and len(c[rig]["max_pct"]) == T
        assert all(m >= r - 1e-12 for r, m in zip(c[rig]["rmse_pct"], c[rig]["max_pct"], strict=True))
    # recompute the converted curve from the exported files and the source
    from torchrig.config import load_config
    from torchrig.pipeline import load_source

    src = load_source(load_config(run / "config.yaml"))
    clip = src.animations["animation_0"]
    with torch.no_grad():
        y = src.deform(clip)
    got = frame_errors(RuntimeRig(run / "export").deform(clip.numpy().astype(np.float32)), y, src.bbox_diagonal())
    assert np.allclose(got["rmse_pct"], c["converted"]["rmse_pct"], rtol=1e-5, atol=1e-9)
    m = json.loads((run / "metrics.json").read_text())
    assert max(c["converted"]["max_pct"]) == pytest.approx(m["sets"]["clip:animation_0"]["max_pct"], rel=1e-5)
    assert max(c["LBS-only"]["max_pct"]) == pytest.approx(m["baseline_lbs"]["clip:animation_0"]["max_pct"], rel=1e-5)
    png = run / "report" / "clip_animation_0.png"
    assert png.read_bytes()[:8] == PNG


def test_html_report_is_self_contained(run: Path):
    page = (run / "report" / "index.html").read_text()
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</html>")
    assert "<script" not in page and "<link" not in page and not re.findall(r'(?:src|href)="(?!data:)', page)
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)  # every picture inline
    for s in srcs:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == PNG
    assert len(srcs) >= 3  # the clip's error plot, the range-of-motion plot, the worst pose
    m = json.loads((run / "metrics.json").read_text())
    for name in m["sets"]:  # every pose set of metrics.json has a row
        assert f"<td>{name}</td>" in page
    assert f"{m['sets']['test']['rmse_pct']:.4g}" in page
    assert "joint_1" in page  # the limits table


def test_viewer_data(run: Path):
    index = json.loads((run / "report" / "viewer" / "index.json").read_text())
    assert index["rig"] == "../export/rig.glb" and (run / "report" / index["rig"]).resolve().is_file()
    V = index["num_vertices"]
    assert V == 10 and np.asarray(index["faces"]).shape == (8, 3)
    (c,) = index["clips"]
    assert c["name"] == "animation_0" and c["frames"] == 166
    data = np.fromfile(run / "report" / c["file"], dtype="<f4")
    assert data.size == c["frames"] * V * 4  # (T, V, 3) vertices then (T, V) errors
    err = data[c["frames"] * V * 3 :].reshape(c["frames"], V)
    assert float(err.max()) == pytest.approx(c["max_error"], rel=1e-6)
    for f in ("viewer.html", "vendor/three-viewer.min.js", "vendor/LICENSE-three.txt"):
        assert (run / "report" / f).is_file(), f
    html = (run / "report" / "viewer.html").read_text()
    assert "./vendor/three-viewer.min.js" in html and "http" not in re.sub(r"http\.server|https?://localhost", "", html)


def test_pose_set_file_errors(tmp_path):
    src = load_baked(_baked(tmp_path))
    good = tmp_path / "good.npz"
    save_pose_sets(good, {"a": (src.poses[:3].numpy(), src.vertices[:3].numpy())})
    assert list(load_pose_sets(good, src)) == ["poses:a"]
    np.savez(tmp_path / "one.npz", poses=src.poses[:2].numpy(), vertices=src.vertices[:2].numpy())
    assert list(load_pose_sets(tmp_path / "one.npz", src)) == ["poses:one"]
    np.savez(tmp_path / "bad.npz", poses_a=src.poses[:2].numpy(), vertices_a=src.vertices[:3].numpy())
    with pytest.raises(NpzError, match=r"'vertices_a' must have shape \(2, 290, 3\), got \(3, 290, 3\)"):
        load_pose_sets(tmp_path / "bad.npz", src)
    np.savez(tmp_path / "unpaired.npz", poses_a=src.poses[:2].numpy())
    with pytest.raises(NpzError, match="unpaired or unknown: \\['poses_a'\\]"):
        load_pose_sets(tmp_path / "unpaired.npz", src)
    with pytest.raises(NpzError, match="evaluate.poses: file not found"):
        load_pose_sets(tmp_path / "nope.npz", src)


def _baked(tmp_path: Path) -> Path:
    out = tmp_path / "baked"
    if not (out / "arm.npz").is_file():
        assert load_script("bake_example").main(["--out", str(out), "--poses", "60", "--frames", "12"]) == 0
    return out / "arm.npz"


def test_bake_example_converts_with_its_clip_as_evaluation_set(tmp_path, capsys):
    """scripts/bake_example.py bakes an external rig (poses in, vertices out) and its clip; the baked source
    converts with ``evaluate.poses`` and the clip is evaluated, plotted and compared with LBS-only."""
    baked = _baked(tmp_path)
    clips = baked.parent / "arm_clips.npz"
    assert f"torchrig convert {baked} evaluate.poses={clips}" in capsys.readouterr().out
    ex = load_script("bake_example")
    src = load_baked(baked)
    assert np.allclose(
        ex.external_deform(src.poses[:5].double().numpy(), ex.arm_mesh()[0]), src.vertices[:5], atol=1e-5
    )
    d = tmp_path / "run"
    assert main(["convert", str(baked), f"evaluate.poses={clips}", f"run.dir={d}", *SMALL]) == 0
    m = json.loads((d / "metrics.json").read_text())
    assert m["sets"]["poses:bend"]["poses"] == 12 and "poses:bend" in m["baseline_lbs"]
    assert m["sets"]["poses:bend"]["rmse"] < m["baseline_lbs"]["poses:bend"]["rmse"]  # the helper captures the bulge
    assert (d / "report" / "clip_bend.png").read_bytes()[:8] == PNG
    assert (d / "source" / "arm_clips.npz").is_file()  # the run directory carries its evaluation set
    assert "poses:bend" in (d / "report" / "index.html").read_text()


def test_evaluate_poses_path_is_relative_to_the_config_file(tmp_path):
    from torchrig.config import load_config

    (tmp_path / "cfg").mkdir()
    f = tmp_path / "cfg" / "c.yaml"
    f.write_text("source: {kind: npz, path: baked.npz}\nevaluate: {poses: clips/walk.npz}\n")
    cfg = load_config(f)
    assert cfg.evaluate.poses == str(tmp_path.resolve() / "cfg" / "clips" / "walk.npz")
    assert cfg.source.path == str(tmp_path.resolve() / "cfg" / "baked.npz")
    assert load_config(None, []).evaluate.poses is None
