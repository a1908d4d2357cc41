"""Regenerate the benchmark tables of docs/benchmarks.md and README.md from the JSON files.

Every ``docs/benchmark_*.json`` written by ``lerobot-trajfm-benchmark`` (model step and
inference latency) or ``lerobot-trajfm-benchmark-throughput`` (lerobot-train throughput) becomes
a row of a table, with its machine and the command that produced it. The tables replace the
text between ``<!-- trajfm-benchmark:<name> -->`` and ``<!-- /trajfm-benchmark:<name> -->``
in each target file, so numbers in the docs are never typed by hand.

    lerobot-trajfm-benchmark-report            # rewrites docs/benchmarks.md and README.md
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from .benchmark_throughput import table_rows


@dataclass
class ReportConfig:
    docs_dir: Path = Path("docs")  # relative to the repository root (the working directory)
    targets: list[Path] = field(default_factory=lambda: [Path("docs/benchmarks.md"), Path("README.md")])
    check: bool = False  # only report whether the files are up to date (exit 1 if not)


def _machine(m: dict) -> str:
    if m.get("gpu"):
        return f"{m['gpu']}"
    return f"{m.get('processor', '?')}, {m.get('cpus', '?')} cores, {m.get('threads', '?')} threads"


def _fmt(value, spec: str, suffix: str = "") -> str:
    return "" if value is None else format(value, spec) + suffix


def _load(docs: Path) -> tuple[list[tuple[str, dict]], list[tuple[str, dict]]]:
    models, throughput = [], []
    for path in sorted(docs.glob("benchmark_*.json")):
        data = json.loads(path.read_text())
        if "train" in data and "inference" in data:
            models.append((path.name, data))
        elif "runs" in data and "loader_cpu_s_per_batch" in data:
            throughput.append((path.name, data))
    return models, throughput


def _label(data: dict, with_batch: bool = True) -> str:
    c = data["config"]
    size = {"cpu": "CPU preset", "paper": "paper size"}.get(c["preset"], c["preset"])
    params = data["train"]["trajfm"]["params_M"]
    aux = "" if c["aux_batch_fraction"] == 1.0 else f", aux {c['aux_batch_fraction']}"
    if not with_batch:
        return f"{size} ({params:.1f} M), 2 x {c['n_points']} pts"
    return f"{size} ({params:.1f} M), batch {c['batch_size']}, 2 x {c['n_points']} pts{aux}"


def training_table(models: list[tuple[str, dict]]) -> str:
    lines = [
        "| model | device | trajfm step | consistency_fm step | ddpm step | trajfm / consistency_fm (time) | (memory) | source |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, d in models:
        t = d["train"]
        mem = t.get("trajfm_over_consistency_fm_memory")
        lines.append(
            f"| {_label(d)} | {_machine(d['machine'])} | {t['trajfm']['step_s_median']:.3f} s | "
            f"{t['consistency_fm']['step_s_median']:.3f} s | {t['ddpm']['step_s_median']:.3f} s | "
            f"{t['trajfm_over_consistency_fm']:.2f}x | {_fmt(mem, '.2f', 'x')} | `{name}` |"
        )
    return "\n".join(lines)


def inference_table(models: list[tuple[str, dict]]) -> str:
    lines = [
        "| model | device | RK4-30 (trajfm) | Euler-1 (consistency_fm) | DDIM-20 (ddpm) | RK4-30, no_grad path | RK4-30 compiled | source |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, d in models:
        inf = d["inference"]
        rk4 = inf.get("rk4-30", {})
        ddim = inf.get("ddim-20") or inf.get("ddim-10")
        ddim_label = "" if "ddim-20" in inf else " (10 steps)"
        lines.append(
            f"| {_label(d, with_batch=False)} | {_machine(d['machine'])} | {_fmt(rk4.get('ms_per_chunk_median'), '.0f', ' ms')} | "
            f"{_fmt(inf.get('euler-1', {}).get('ms_per_chunk_median'), '.1f', ' ms')} | "
            f"{_fmt(ddim.get('ms_per_chunk_median') if ddim else None, '.0f', ' ms')}{ddim_label} | "
            f"{_fmt(rk4.get('no_grad_ms_median'), '.0f', ' ms')} | "
            f"{_fmt(rk4.get('compiled', {}).get('ms_per_chunk_median'), '.0f', ' ms')} | `{name}` |"
        )
    return "\n".join(lines)


def throughput_table(throughput: list[tuple[str, dict]]) -> str:
    lines = []
    for name, d in throughput:
        c, loader = d["config"], d["loader_cpu_s_per_batch"]
        lines += [
            f"`{name}`: lerobot-train, trajfm {c['preset']} preset, batch {c['batch_size']}, "
            f"aux_batch_fraction {c['aux_batch_fraction']}, {c['steps']} steps per setting, on {_machine(d['machine'])}. "
            f"Data-worker CPU per batch: LeRobot's reader {loader['lerobot_reader']:.3f} s, "
            f"column cache {loader['column_cache']:.4f} s.",
            "",
        ]
        lines += table_rows(d["runs"])
        lines.append("")
    return "\n".join(lines).rstrip()


def commands(models, throughput) -> str:
    lines = ["```bash"]
    for name, d in models + throughput:
        if d.get("command"):
            lines.append(d["command"])
    lines.append("```")
    return "\n".join(lines)


def render(docs: Path) -> dict[str, str]:
    models, throughput = _load(docs)
    return {
        "training": training_table(models),
        "inference": inference_table(models),
        "throughput": throughput_table(throughput),
        "commands": commands(models, throughput),
    }


def replace_sections(text: str, sections: dict[str, str]) -> str:
    for name, body in sections.items():
        pattern = re.compile(
            rf"(<!-- trajfm-benchmark:{name} -->\n)(?:.*?\n)?(<!-- /trajfm-benchmark:{name} -->)", flags=re.DOTALL
        )
        text = pattern.sub(lambda m, b=body: m.group(1) + b + "\n" + m.group(2), text)
    return text


def run(cfg: ReportConfig) -> list[Path]:
    sections = render(Path(cfg.docs_dir))
    stale = []
    for target in cfg.targets:
        target = Path(target)
        old = target.read_text()
        new = replace_sections(old, sections)
        if new != old:
            stale.append(target)
            if not cfg.check:
                target.write_text(new)
    for target in stale:
        print(("out of date: " if cfg.check else "updated ") + str(target))
    if cfg.check and stale:
        raise SystemExit(1)
    return stale


def main() -> None:
    run(draccus.parse(ReportConfig))


if __name__ == "__main__":
    main()
