"""torchrig.report.html: the page of a synthetic run directory (sections, escaping, numbers, pictures)."""

import base64
import json
import re

from torchrig.report.html import _fmt, render_html, write_html

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 16


def _run(tmp_path, name="myrun.partial", **extra):
    run = tmp_path / name
    (run / "report").mkdir(parents=True)
    metrics = {
        "source": {"name": "<arm>", "file": "arm.glb", "sha256": "ab" * 32, "deformer": "dqs"},
        "num_vertices": 290, "num_joints": 3, "helpers": 2, "influences": 4, "units": "m", "bbox_diagonal": 2.5,
        "fit_seconds": {"sampling": 1.5, "fit": 10.0},
        "sets": {"test": {"poses": 20, "rmse": 0.001234567, "max": 0.01, "rmse_pct": 0.05, "max_pct": 0.4},
                 "clip:walk": {"poses": 30, "rmse": 1e-12, "max": 0.02, "rmse_pct": 0.07, "max_pct": 0.8}},
        "baseline_lbs": {"test": {"rmse_pct": 0.2, "max_pct": 1.1}},
        **extra,
    }  # fmt: skip
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


def test_a_minimal_run_has_summary_and_metrics_and_nothing_else(tmp_path):
    page = render_html(_run(tmp_path))
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</html>")
    assert "<title>torchrig report: myrun</title>" in page  # without the .partial suffix
    assert "&lt;arm&gt;" in page and "<arm>" not in page  # escaped
    assert "<td>conversion seconds</td><td>11.5</td>" in page
    assert (
        "<td>test</td><td>20</td><td>0.001235</td><td>0.01</td><td>0.05</td><td>0.4</td><td>0.2</td><td>1.1</td>"
        in page
    )
    assert "<td>clip:walk</td><td>30</td><td>0</td>" in page  # tiny floats print as 0
    assert page.count("<td>-</td>") >= 2  # no baseline for the clip
    for absent in ("Before refine", "Range of motion", "Worst held-out pose", "Viewer", "<img", "<script"):
        assert absent not in page


def test_optional_sections_and_inline_pictures(tmp_path):
    run = _run(tmp_path, "r2", before_refine={"test": {"rmse_pct": 0.09, "max_pct": 0.9}})
    (run / "report" / "clip_walk.png").write_bytes(PNG)
    (run / "report" / "rom.png").write_bytes(PNG)
    (run / "worst_pose.png").write_bytes(PNG)
    (run / "report" / "viewer.html").write_text("<html></html>")
    elbow = {"name": "elbow", "parent": "shoulder", "swing_deg": 90.0, "twist_min_deg": -45.0, "twist_max_deg": 45.0,
             "clip_swing_deg": 30.5}  # fmt: skip
    limits = {"rom": "clips", "joints": [elbow]}
    (run / "limits.json").write_text(json.dumps(limits))
    page = render_html(run)
    for section in ("Before refine", "Seconds per stage", "Error over time, per clip", "Range of motion (rom: clips)",
                    "Worst held-out pose", "Viewer"):  # fmt: skip
        assert section in page, section
    assert "<td>elbow</td><td>shoulder</td><td>90</td><td>-45</td><td>45</td><td>30.5</td><td>-</td>" in page
    srcs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(srcs) == 3 and all(base64.b64decode(s) == PNG for s in srcs)
    assert "<figcaption>walk</figcaption>" in page
    out = write_html(run)
    assert out == run / "report" / "index.html" and out.read_text(encoding="utf-8") == page


def test_number_formatting():
    assert _fmt(1e-10) == "0" and _fmt(-1e-10) == "0" and _fmt(0.000123456) == "0.0001235"
    assert _fmt(123456.0) == "1.235e+05" and _fmt(None) == "-" and _fmt(3) == "3" and _fmt("a<b") == "a<b"
