"""Scaling curves of the fit (torchrig.bench.scaling, scripts/bench_scaling.py)."""

import json
import math

import pytest
import torch

from torchrig.bench import scaling
from torchrig.bench.report import markers, splice


def test_synthetic_case_has_the_asked_size():
    src = scaling.synthetic_case(V=1500, J=7)
    assert src.num_joints == 7
    assert abs(src.num_vertices - 1500) < 0.1 * 1500
    assert int(src.weight_indices.shape[1]) <= 4
    poses = torch.zeros(2, 7, 4)
    poses[..., 3] = 1
    torch.testing.assert_close(src.deform(poses)[0], src.bind_vertices, atol=1e-5, rtol=0)


def test_slopes_are_least_squares_log_log():
    pts = {"Q": [{"Q": q, "seconds": 3.0 * q**1.5, "vertices": 10} for q in (10, 20, 40)],
           "V": [{"vertices": v, "seconds": 0.1 * v, "V": 2 * v} for v in (100, 1000)]}  # fmt: skip
    s = scaling.slopes(pts)
    assert s["Q"] == pytest.approx(1.5) and s["V"] == pytest.approx(1.0)  # V uses the real vertex count


def test_a_small_run_reports_tables_slopes_and_a_plot(tmp_path):
    res = scaling.run_scaling({"H": [1, 2], "J": [3]}, {"V": 300, "Q": 20, "J": 3, "H": 1}, repeats=2,
                              log=lambda s: None)  # fmt: skip
    h = res["points"]["H"]
    assert [p["rounds"] for p in h] == [2, 3]  # H + 1 rounds: one insertion per round
    assert [p["helpers"] for p in h] == [1, 2]
    assert len(h[0]["repeats"]) == 2 and h[0]["measure_seconds"] == min(h[0]["repeats"])  # the fastest of the repeats
    assert res["points"]["J"][0] is not h[0]  # each axis times its own mid point
    assert math.isfinite(res["slopes"]["H"]) and "J" not in res["slopes"]
    md = scaling.render_markdown(res, "python scripts/bench_scaling.py --x")
    assert md.startswith("Command: `python scripts/bench_scaling.py --x`")
    assert "`python scripts/bench_scaling.py --x`" in md and "| H | 2 |" not in md
    assert md.count("\n| H |") == 3  # the slope row and two points
    assert res["measure"] == "cpu_seconds" and all(p["cpu_seconds"] > 0 for p in h)
    png = scaling.plot_scaling(res, tmp_path / "s.png")
    assert png.stat().st_size > 1000
    begin, end = markers(scaling.SECTION)
    doc = "# Benchmarks\n\nbefore\n" + begin + "\nold\n" + end + "\nafter\n"
    new = splice(doc, md, scaling.SECTION)
    assert "old" not in new and new.startswith("# Benchmarks\n\nbefore\n") and new.endswith("\nafter\n")
    assert splice("x\n", md, scaling.SECTION).endswith(end + "\n")


def test_cuda_is_refused_without_a_gpu():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(RuntimeError, match="CUDA"):
        scaling.run_scaling({"H": [1]}, {"V": 300, "Q": 20, "J": 3, "H": 1}, device="cuda", log=lambda s: None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_point_runs():
    p = scaling.time_fit(V=500, Q=30, J=4, H=1, device="cuda")
    assert p["rounds"] == 2 and p["seconds"] > 0


def test_the_script_writes_json_plot_and_section(tmp_path, capsys):
    """scripts/bench_scaling.py --quick on one axis: the raw JSON, the PNG and the section spliced into --out."""
    from script_loader import load_script

    from torchrig.bench.report import markers

    out = tmp_path / "doc.md"
    out.write_text("# doc\n")
    args = ["--quick", "--axes", "H", "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "s.png"),
            "--out", str(out)]  # fmt: skip
    assert load_script("bench_scaling").main(args) == 0
    res = json.loads((tmp_path / "s.json").read_text())
    assert list(res["points"]) == ["H"] and [p["H"] for p in res["points"]["H"]] == [1, 2]
    assert (tmp_path / "s.png").stat().st_size > 1000
    begin, end = markers(scaling.SECTION)
    text = out.read_text()
    assert text.startswith("# doc\n") and begin in text and end in text and text.count("\n| H |") == 3
