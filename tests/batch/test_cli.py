"""``kdqp plan --batch FILE.jsonl``: NDJSON in, NDJSON results out, summary on stderr."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kdqp.batch import strip_timing
from kdqp.cli import main
from tests.batch.cases import in_process, short_request


def test_batch_file_gives_one_result_line_per_request(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = short_request() | {"id": "a"}
    lines = [json.dumps(good), "", "{not json", json.dumps([1, 2]),
             json.dumps({"robots": [], "id": 5})]
    source = tmp_path / "requests.jsonl"
    source.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = tmp_path / "results.jsonl"
    code = main(["plan", "--batch", str(source), "-o", str(out), "--batch-workers", "2",
                 "--no-progress"])
    assert code == 1  # some requests are not ok
    records = sorted((json.loads(line) for line in out.read_text().splitlines()),
                     key=lambda r: r["index"])
    assert [r["index"] for r in records] == [0, 1, 2, 3]  # the blank line is skipped
    assert [r["id"] for r in records] == ["a", None, None, 5]
    assert [r["status"] for r in records] == ["ok", "error", "error", "error"]
    assert strip_timing(records[0]["result"]) == in_process(good)[1]
    assert "line 3 is not valid JSON" in records[1]["error"]["message"]
    assert "line 4: a request is a JSON object, not list" in records[2]["error"]["message"]
    assert records[3]["error"]["field"] == "robots" and records[3]["result"] is None
    err = capsys.readouterr().err
    assert "4 requests" in err and "1 ok, 3 error" in err


def test_all_ok_batch_exits_zero_and_missing_file_exits_two(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "ok.jsonl"
    source.write_text(json.dumps(short_request()) + "\n", encoding="utf-8")
    out = tmp_path / "ok-results.jsonl"
    assert main(["plan", "--batch", str(source), "-o", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["status"] == "ok"
    assert main(["plan", "--batch", str(tmp_path / "missing.jsonl")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["plan"]) == 2  # neither a request nor --batch
