"""torchrig.report.roster: a roster's roster.json and index.html, on hand-made job results (no conversion run).

tests/test_batch.py checks the page of a real roster run end to end; here: the cells, the links, the escaping,
the counts and the files' replacement.
"""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

from torchrig.report.roster import render_summary, write_summary


def _job(folder: Path, name: str, status: str = "finished", report: bool = True, **kw) -> dict:
    run_dir = folder / name
    if report:
        (run_dir / "report").mkdir(parents=True)
        (run_dir / "report" / "index.html").write_text("<html></html>")
    return {"name": name, "status": status, "run_dir": str(run_dir), **kw}


class _Cells(HTMLParser):
    """The table's rows as lists of cell texts, and every href."""

    def __init__(self):
        super().__init__()
        self.rows, self.hrefs, self._in = [], [], False

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self.rows[-1].append("")
            self._in = True
        elif tag == "a":
            self.hrefs.append(dict(attrs)["href"])

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._in = False

    def handle_data(self, data):
        if self._in:
            self.rows[-1][-1] += data


def _parse(page: str) -> _Cells:
    p = _Cells()
    p.feed(page)
    return p


def test_one_row_per_job_with_its_numbers(tmp_path):
    jobs = [
        _job(tmp_path, "a", helpers=2, vertices=100, joints=3, test_rmse_pct=0.123456, lbs_test_rmse_pct=1.5,
             test_max_pct=2.0, fit_seconds={"lbs": 1.25, "helpers": 2.5}, seconds=10.04),
        _job(tmp_path, "b", status="failed", report=False, error="boom"),
    ]  # fmt: skip
    p = _parse(render_summary(tmp_path, tmp_path / "r.yaml", jobs, 12.0))
    head, a, b = p.rows
    assert len(head) == len(a) == len(b) == 12
    assert dict(zip(head, a, strict=True)) == {
        "job": "a", "status": "finished", "helpers": "2", "vertices": "100", "joints": "3",
        "test RMSE %": "0.1235", "LBS-only RMSE %": "1.5", "test max %": "2", "fit s": "3.8", "job s": "10.0",
        "report": "a", "error": "",
    }  # fmt: skip
    assert dict(zip(head, b, strict=True))["error"] == "boom"
    assert [dict(zip(head, b, strict=True))[k] for k in ("helpers", "fit s", "report")] == ["-", "-", "-"]


def test_links_are_relative_and_only_to_a_report_that_exists(tmp_path):
    jobs = [
        _job(tmp_path, "done"),
        _job(tmp_path, "resumed", status="resumed"),
        _job(tmp_path, "skipped", status="skipped"),
        _job(tmp_path, "noreport", report=False),  # finished but its report is gone
        _job(tmp_path, "failed", status="failed"),  # failed with a (stale) report: no link
        _job(tmp_path, "running", status="running"),
    ]
    page = render_summary(tmp_path, tmp_path / "r.yaml", jobs, 1.0)
    assert _parse(page).hrefs == ["done/report/index.html", "resumed/report/index.html", "skipped/report/index.html"]
    assert page.count('class="failed"') == 1
    assert "6 jobs: 1 failed, 2 finished, 1 resumed, 1 running, 1 skipped;" in page


def test_the_counts_are_per_status(tmp_path):
    jobs = [_job(tmp_path, f"j{i}", status=s, report=False) for i, s in enumerate(["finished", "failed", "finished"])]
    jobs.append({"name": "odd", "run_dir": str(tmp_path / "odd")})  # no status yet
    page = render_summary(tmp_path, tmp_path / "nightly.yaml", jobs, 3.5)
    assert "4 jobs: 1 ?, 1 failed, 2 finished; 3.5 s." in page
    assert "<title>torchrig roster nightly.yaml</title>" in page and "<h1>Roster nightly.yaml</h1>" in page


def test_names_and_errors_are_escaped(tmp_path):
    jobs = [_job(tmp_path, "<b>x&y", status="failed", error="<script>alert(1)</script>\nline 2")]
    page = render_summary(tmp_path, tmp_path / "<r>.yaml", jobs, 0.0)
    assert "<script>" not in page and "<b>" not in page and "<r>" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;\nline 2" in page and "&lt;b&gt;x&amp;y" in page
    rows = _parse(page).rows
    assert rows[1][0] == "<b>x&y" and rows[1][-1].startswith("<script>")


def test_a_link_to_a_name_with_quotes_stays_one_attribute(tmp_path):
    jobs = [_job(tmp_path, 'q"uote')]
    p = _parse(render_summary(tmp_path, tmp_path / "r.yaml", jobs, 0.0))
    assert p.hrefs == ['q"uote/report/index.html']


def test_write_summary_writes_both_files_with_relative_run_dirs(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    jobs = [_job(out, "a", test_rmse_pct=0.5), _job(tmp_path / "elsewhere", "b", report=False, status="failed")]
    write_summary(out, tmp_path / "cfg" / "roster.yaml", jobs, 7.5)
    data = json.loads((out / "roster.json").read_text())
    assert data["roster"] == "roster.yaml" and data["seconds"] == 7.5
    assert [j["run_dir"] for j in data["jobs"]] == ["a", "../elsewhere/b"]
    assert data["jobs"][0]["test_rmse_pct"] == 0.5 and data["jobs"][1]["status"] == "failed"
    assert jobs[0]["run_dir"] == str(out / "a")  # the caller's results are left as they were
    page = (out / "index.html").read_text()
    assert page == render_summary(out, tmp_path / "cfg" / "roster.yaml", jobs, 7.5)
    assert sorted(p.name for p in out.iterdir()) == ["a", "index.html", "roster.json"]  # no temporary file left


def test_write_summary_replaces_the_previous_summary(tmp_path):
    jobs = [_job(tmp_path, "a", status="running", report=False)]
    write_summary(tmp_path, Path("r.yaml"), jobs, 1.0)
    jobs[0]["status"] = "finished"
    write_summary(tmp_path, Path("r.yaml"), jobs, 2.0)
    data = json.loads((tmp_path / "roster.json").read_text())
    assert data["seconds"] == 2.0 and data["jobs"][0]["status"] == "finished"
    assert re.search(r"1 jobs: 1 finished; 2\.0 s", (tmp_path / "index.html").read_text())
