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


def test_the_throughput_baseline_runs_the_old_release_code(tmp_path):
    """The "0.1.0" setting imports 0.1.0's plugin, not this checkout's, under lerobot-train."""
    import subprocess

    from lerobot_trajfm.scripts.benchmark_throughput import SETTINGS, ThroughputConfig, _env, extract_code, imported_from

    commit = ThroughputConfig().baseline_commit
    if subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{commit}^{{commit}}"], capture_output=True).returncode:
        import pytest

        pytest.skip(f"not a git checkout with {commit}")
    code = extract_code(commit, tmp_path / "code")
    assert (code / "lerobot_trajfm" / "__init__.py").is_file() and (code / "lerobot_policy_trajfm.py").is_file()
    assert "column_cache.py" not in {p.name for p in (code / "lerobot_trajfm").rglob("*.py")}  # 0.1.0 had none
    env = _env(PYTHONPATH=str(code))
    assert imported_from(env, tmp_path) == str(code / "lerobot_trajfm" / "__init__.py")
    assert imported_from(_env(), tmp_path) == str(REPO / "lerobot_trajfm" / "__init__.py")
    assert SETTINGS["0.1.0"]["code"] == "baseline" and SETTINGS["0.1.0"]["threads"] == 1
