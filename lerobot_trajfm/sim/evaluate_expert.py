"""Success rate and smoothness of the FR3 kitchen scripted expert over many seeds (no rendering).

    python -m lerobot_trajfm.sim.evaluate_expert --num_seeds=50 --output=docs/fr3_expert_50_seeds.json

Runs :func:`lerobot_trajfm.sim.expert.run_expert` on seeds ``seed .. seed + num_seeds - 1``
(the same per-seed randomisation as ``lerobot-trajfm-record-fr3-kitchen`` and the
``fr3_kitchen_rgbd`` env) with the renderer off, and writes per seed: S1 (microwave open),
overall success (S1 then S2, the kettle placed and left alone for 1 s), the steps at which
they were reached, the final door angle and kettle pose, and the smoothness of the actions:
the largest action and the largest change of the action between consecutive steps
(translation m/step, rotation rad/step, gripper), next to the robot's per-step limits, and
how far the robot's IK falls behind each executed phase plan (:func:`~.expert.check_plan`).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import numpy as np

from ..robots.embodiments import FRANKA_FR3
from .expert import run_expert
from .fr3_kitchen import TASK, FR3KitchenSim, check_task


@dataclass
class EvaluateExpertConfig:
    task: str = TASK
    num_seeds: int = 50
    seed: int = 0  # first seed
    output: Path | None = None  # JSON report (e.g. docs/fr3_expert_50_seeds.json)

    def __post_init__(self):
        check_task(self.task)
        if self.num_seeds < 1:
            raise ValueError(f"--num_seeds must be >= 1, got {self.num_seeds}")


def smoothness(actions: np.ndarray) -> dict:
    """Largest action and largest step-to-step action change (translation, rotation, gripper)."""
    diff = np.diff(actions, axis=0)

    def norms(a: np.ndarray) -> dict:
        return {"translation_m": float(np.linalg.norm(a[:, :3], axis=1).max()),
                "rotation_rad": float(np.linalg.norm(a[:, 3:6], axis=1).max()),
                "gripper": float(np.abs(a[:, 6]).max())}  # fmt: skip

    return {"max_action": norms(actions), "max_action_change": norms(diff)}


def evaluate(cfg: EvaluateExpertConfig) -> dict:
    sim = FR3KitchenSim(cfg.task, render=False)
    episodes = []
    start = time.perf_counter()
    try:
        for seed in range(cfg.seed, cfg.seed + cfg.num_seeds):
            r = run_expert(sim, seed)
            episodes.append({
                "seed": seed, "s1": bool(r["s1"]), "success": bool(r["success"]), "steps": int(r["steps"]),
                "s1_step": r["s1_step"], "s2_step": r["s2_step"], "microwave_angle": round(r["microwave_angle"], 4),
                "kettle_pose": [round(v, 4) for v in r["kettle_pose"]], **smoothness(r["actions"]),
                "plan_ik_error_m": {phase: round(c.position_error, 4) for phase, c in r["plan_checks"].items()},
            })  # fmt: skip
    finally:
        sim.close()
    wall = time.perf_counter() - start
    n = len(episodes)
    s1 = sum(e["s1"] for e in episodes)
    ok = sum(e["success"] for e in episodes)
    worst_change = {k: max(e["max_action_change"][k] for e in episodes) for k in ("translation_m", "rotation_rad", "gripper")}
    report = {
        "command": f"python -m lerobot_trajfm.sim.evaluate_expert --task={cfg.task} --num_seeds={cfg.num_seeds} --seed={cfg.seed}",
        "task": cfg.task,
        "seeds": [cfg.seed, cfg.seed + cfg.num_seeds - 1],
        "s1_rate": s1 / n,
        "s2_given_s1_rate": ok / s1 if s1 else 0.0,
        "success_rate": ok / n,
        "failed_seeds": [e["seed"] for e in episodes if not e["success"]],
        "mean_steps_successful": float(np.mean([e["steps"] for e in episodes if e["success"]])) if ok else None,
        "largest_action_change_over_all_seeds": worst_change,
        "largest_plan_ik_error_m": max(max(e["plan_ik_error_m"].values()) for e in episodes),
        "action_limits": {"translation_m_per_axis": float(FRANKA_FR3.action_high[0]),
                          "rotation_rad_per_axis": float(FRANKA_FR3.action_high[3])},  # fmt: skip
        "wall_clock_s": round(wall, 1),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "per_seed": episodes,
    }
    return report


def main() -> None:
    cfg = draccus.parse(EvaluateExpertConfig)
    report = evaluate(cfg)
    print(
        f"{cfg.task}: S1 {100 * report['s1_rate']:.0f}% | S2 given S1 {100 * report['s2_given_s1_rate']:.0f}% | "
        f"overall {100 * report['success_rate']:.0f}% over {cfg.num_seeds} seeds (failed: {report['failed_seeds']}); "
        f"largest action change per step {report['largest_action_change_over_all_seeds']}; {report['wall_clock_s']} s"
    )
    if cfg.output is not None:
        Path(cfg.output).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.output).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {cfg.output}")


if __name__ == "__main__":
    main()
