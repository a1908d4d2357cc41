"""Collect the eval_info.json files of examples/reproduce_sim_table.sh into markdown tables.

    lerobot-trajfm-collect-results --root=outputs/sim_table

Layout read: <root>/<task>/<run>/eval/eval_info.json (runs: ddpm, consistency_fm, trajfm and
the ablations). Prints success rate (%) and mean episode reward per task and run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import draccus

RUN_NAMES = {
    "ddpm": "DP3",
    "consistency_fm": "Consistency FM",
    "trajfm": "Traj-Consistent FM",
    "no_multistep": "w/o multi-step consistency",
    "no_vel": "w/o velocity regularisation",
    "euler": "w/o RK4 (Euler inference)",
    "shared_pointnet": "one PointNet applied to each view",
    "merged_cloud": "w/o dual view (one PointNet, merged cloud)",
}


@dataclass
class CollectConfig:
    root: Path = Path("outputs/sim_table")


def collect(root: Path) -> dict[str, dict[str, dict]]:
    results: dict[str, dict[str, dict]] = {}
    for info_path in sorted(Path(root).glob("*/*/eval/eval_info.json")):
        task, run = info_path.parts[-4], info_path.parts[-3]
        overall = json.loads(info_path.read_text())["overall"]
        results.setdefault(task, {})[run] = overall
    return results


def format_tables(results: dict[str, dict[str, dict]]) -> str:
    if not results:
        return "no eval_info.json found"
    tasks = sorted(results)
    runs = [r for r in RUN_NAMES if any(r in results[t] for t in tasks)]
    header = "| run | " + " | ".join(f"{t} S (%) | {t} R" for t in tasks) + " |"
    lines = [header, "|---|" + "---|---|" * len(tasks)]
    for run in runs:
        cells = []
        for task in tasks:
            o = results[task].get(run)
            cells += [f"{o['pc_success']:.1f}", f"{o['avg_sum_reward']:.1f}"] if o else ["", ""]
        n = next(results[t][run]["n_episodes"] for t in tasks if run in results[t])
        lines.append(f"| {RUN_NAMES[run]} ({n} ep.) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    cfg = draccus.parse(CollectConfig)
    print(format_tables(collect(cfg.root)))


if __name__ == "__main__":
    main()
