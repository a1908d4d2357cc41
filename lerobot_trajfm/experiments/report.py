"""The experiment report: tables with intervals, paired differences and a bar chart, from the
cell JSONs that ``lerobot-trajfm-experiment`` writes.

    lerobot-trajfm-experiment-report --results_dir=docs/results/metaworld_cpu

Per task and method, pooled over training seeds: success rate with its Wilson 95% interval,
mean episode reward with a bootstrap 95% interval, first-phase (S1) success where the task has
phases, and the paired difference to ``trajfm`` on the same (training seed, evaluation seed)
episodes. Every cell evaluates its last checkpoint, never the best of several evaluations.
Writes ``report.md``, ``report.json`` and ``success.png`` into the results directory.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import draccus

from .stats import bootstrap_mean_interval, paired_difference, wilson_interval

REFERENCE = "trajfm"


@dataclass
class ReportConfig:
    results_dir: Path = Path("docs/results/smoke")
    plot: bool = True


def load_cells(results_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(results_dir).glob("*.json")) if p.name != "report.json"]


def summarise(cells: list[dict]) -> dict:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for cell in cells:
        groups[(cell["cell"]["task"], cell["cell"]["method"])].append(cell)
    rows = {}
    for (task, method), members in sorted(groups.items()):
        episodes = [(c["cell"]["seed"], e) for c in members for e in c["episodes"]]
        n = len(episodes)
        k = sum(e["success"] for _, e in episodes)
        low, high = wilson_interval(k, n)
        rewards = [e["sum_reward"] for _, e in episodes]
        r_low, r_high = bootstrap_mean_interval(rewards)
        row = {
            "task": task, "method": method, "training_seeds": sorted(c["cell"]["seed"] for c in members),
            "episodes": n, "successes": k, "success_pct": 100 * k / n,
            "success_ci_pct": [100 * low, 100 * high],
            "reward_mean": sum(rewards) / n, "reward_ci": [r_low, r_high],
            "distinct_eval_seeds": len({e["seed"] for _, e in episodes}),
            "train_steps": members[0]["grid"]["steps"],
            "train_s": [c["wall_clock_s"].get("train_s") for c in members],
        }  # fmt: skip
        if all("s1_success" in e for _, e in episodes):
            s1 = sum(e["s1_success"] for _, e in episodes)
            s1_low, s1_high = wilson_interval(s1, n)
            row.update(s1_pct=100 * s1 / n, s1_ci_pct=[100 * s1_low, 100 * s1_high])
        row["_by_episode"] = {(seed, e["seed"]): e for seed, e in episodes}
        rows[(task, method)] = row
    for (task, method), row in rows.items():
        ref = rows.get((task, REFERENCE))
        if ref is not None and method != REFERENCE:
            a = {key: float(e["success"]) for key, e in ref["_by_episode"].items()}
            b = {key: float(e["success"]) for key, e in row["_by_episode"].items()}
            if set(a) & set(b):
                d = paired_difference(a, b)
                row["trajfm_minus_this_success_pct"] = {k: (100 * v if k != "n_pairs" else v) for k, v in d.items()}
    for row in rows.values():
        del row["_by_episode"]
    return {"rows": list(rows.values())}


def format_markdown(summary: dict) -> str:
    lines = [
        "| task | method | seeds | episodes | success % [95% Wilson] | S1 % [95%] | reward [95% bootstrap] | "
        "trajfm - this, success points [95%] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["rows"]:
        s1 = f"{r['s1_pct']:.0f} [{r['s1_ci_pct'][0]:.0f}, {r['s1_ci_pct'][1]:.0f}]" if "s1_pct" in r else ""
        d = r.get("trajfm_minus_this_success_pct")
        diff = f"{d['mean']:+.0f} [{d['low']:+.0f}, {d['high']:+.0f}] ({d['n_pairs']} pairs)" if d else ""
        lines.append(
            f"| {r['task']} | {r['method']} | {len(r['training_seeds'])} | {r['episodes']} | "
            f"{r['success_pct']:.0f} [{r['success_ci_pct'][0]:.0f}, {r['success_ci_pct'][1]:.0f}] | {s1} | "
            f"{r['reward_mean']:.1f} [{r['reward_ci'][0]:.1f}, {r['reward_ci'][1]:.1f}] | {diff} |"
        )
    return "\n".join(lines)


def plot_success(summary: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(4, 3.5 * len(tasks)), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        mine = [r for r in rows if r["task"] == task]
        x = range(len(mine))
        values = [r["success_pct"] for r in mine]
        err = [[v - r["success_ci_pct"][0] for v, r in zip(values, mine)], [r["success_ci_pct"][1] - v for v, r in zip(values, mine)]]
        ax.bar(x, values, yerr=err, capsize=3, color="tab:blue")
        ax.set_xticks(list(x), [r["method"] for r in mine], rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(task, fontsize=9)
        ax.set_ylabel("success % (Wilson 95%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(cfg: ReportConfig) -> dict:
    cells = load_cells(cfg.results_dir)
    if not cells:
        raise FileNotFoundError(f"no cell results (*.json) in {cfg.results_dir}")
    summary = summarise(cells)
    markdown = format_markdown(summary)
    out = Path(cfg.results_dir)
    (out / "report.md").write_text(markdown + "\n")
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    if cfg.plot:
        plot_success(summary, out / "success.png")
    print(markdown)
    return summary


def main() -> None:
    run(draccus.parse(ReportConfig))


if __name__ == "__main__":
    main()
