"""Issue 23, in memory: `status` rows say what ran (the report's page counted, a stage behind an earlier one's
newer work `stale`), and the lines a long run writes without a terminal (progress, rate, time left)."""

from __future__ import annotations

from flows import observe
from flows.status import format_status, stage_rows
from pipeline.records import Manifest, ModelManifest, ReportManifest

T0, T1, T2 = "2026-12-22T05:00:00+0000", "2026-12-22T05:10:00+0000", "2026-12-22T05:20:00+0000"
IDS = ("a", "b", "c")


def items(when: str, processed: int) -> Manifest:
    return Manifest(ready=IDS, keys=dict.fromkeys(IDS, "k"), last_run=when, processed=processed)


def test_the_report_counts_its_page_and_a_stage_behind_newer_work_is_stale(tmp_path):
    page = tmp_path / "report.html"
    page.write_text("<html></html>")
    manifests = {
        "preprocess": items(T0, 3),
        "train": ModelManifest(ready=IDS, last_run=T0),
        "canonicalize": items(T1, 3),
        "report": ReportManifest(report=str(page), last_run=T1),
        "assets": None,
    }
    rows = {row["stage"]: row for row in stage_rows(manifests)}
    assert rows["report"]["state"] == "done" and rows["report"]["ready"] == 1  # its page, not "0 ready"
    assert rows["assets"]["state"] == "not run" and rows["assets"]["ready"] == 0
    assert [r["state"] for r in rows.values()] == ["done", "done", "done", "done", "not run"]

    # preprocess computed a shape later (a run of preprocess alone): what comes after it lags
    manifests["preprocess"] = items(T2, 1)
    rows = {row["stage"]: row for row in stage_rows(manifests)}
    assert [rows[s]["state"] for s in ("preprocess", "train", "canonicalize", "report")] == ["done"] + ["stale"] * 3
    assert rows["report"]["stale_after"] == "preprocess"
    entry = {"catalog": "c", "store": "s", "locked_by": None, "exists": True, "stages": list(rows.values())}
    text = format_status([entry | {"failures": []}])
    assert "stale: train (after preprocess), canonicalize (after preprocess), report (after preprocess)" in text

    # a rerun that computed nothing changes nothing downstream; a page gone is `missing`
    manifests["preprocess"] = items(T2, 0)
    page.unlink()
    rows = {row["stage"]: row for row in stage_rows(manifests)}
    assert rows["canonicalize"]["state"] == "done" and rows["report"]["state"] == "missing"
    assert rows["report"]["ready"] == 0


def test_progress_lines_carry_counts_rate_and_time_left(capsys, monkeypatch):
    monkeypatch.setenv("SHAPEFLOW_PROGRESS_EVERY_S", "0")
    observe.announce_as("shapeflow run")
    began = observe.stage_started("train", "chairs")
    progress = observe.Progress("chairs", "train", 3000, "step", lines=True)
    progress.started -= 250.0  # 500 steps in 250 s: 2 steps/s, 2,500 steps (about 21 min) left
    progress.update(500, "step 500/3000, loss 0.0123")
    progress.end(3000, "step 3000/3000, loss 0.01")
    observe.stage_finished("train", "chairs", began, "train chairs: trained on 3 shapes\n  FAILED x: why\n  ok")
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "shapeflow run chairs: train started"
    assert lines[1] == "shapeflow run chairs: train: step 500/3000, loss 0.0123, 2 steps/s, about 21 min left"
    assert lines[2] == "shapeflow run chairs: train: step 3000/3000, loss 0.01 in 4 min"
    assert lines[3] == "shapeflow run chairs: train finished in 0 s: train chairs: trained on 3 shapes"
    assert lines[4:] == ["shapeflow run chairs: train: FAILED x: why"]  # what went wrong, not the rest

    monkeypatch.setenv("SHAPEFLOW_PROGRESS_EVERY_S", "600")  # not due yet: no line
    quiet = observe.Progress("chairs", "assets", 10, "asset", lines=True)
    quiet.update(5, "5/10 done, 0 failed")
    assert capsys.readouterr().err == ""
    assert [observe.duration(s) for s in (8, 1200, 9000)] == ["8 s", "20 min", "2.5 h"]

    summary = "\n".join(["assets chairs: 30 items", *(f"  FAILED a{k}: bad" for k in range(25))])
    observe.stage_finished("assets", "chairs", began, summary)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 + observe.MAX_WRONG_LINES + 1 and lines[-2].endswith("assets: FAILED a19: bad")
    assert lines[-1] == "shapeflow run chairs: assets: ... and 5 more (`shapeflow status` lists them)"
