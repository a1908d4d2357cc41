"""The docs' benchmark tables are generated from the JSON files, never typed by hand."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from lerobot_trajfm.scripts.benchmark_report import ReportConfig, render, replace_sections, run

REPO = Path(__file__).resolve().parents[1]


def test_docs_and_readme_tables_match_the_json_files():
    stale = run(
        ReportConfig(docs_dir=REPO / "docs", targets=[REPO / "docs" / "benchmarks.md", REPO / "README.md"], check=True)
    )
    assert stale == []


def test_tables_are_rebuilt_from_json(tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    for path in (REPO / "docs").glob("benchmark_*.json"):
        shutil.copy(path, docs)
    data = json.loads((docs / "benchmark_cpu.json").read_text())
    data["train"]["trajfm"]["step_s_median"] = 12.3456
    (docs / "benchmark_cpu.json").write_text(json.dumps(data))
    target = tmp_path / "page.md"
    target.write_text("before\n<!-- trajfm-benchmark:training -->\nold\n<!-- /trajfm-benchmark:training -->\nafter\n")
    assert run(ReportConfig(docs_dir=docs, targets=[target])) == [target]
    text = target.read_text()
    assert "12.346 s" in text and "old" not in text and text.startswith("before\n") and text.endswith("after\n")
    assert replace_sections(text, render(docs)) == text  # idempotent
