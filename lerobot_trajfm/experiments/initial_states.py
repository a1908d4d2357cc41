"""Are the evaluation episodes held out? What each reset seed randomises, compared with the demos.

An evaluation only measures generalisation if its episodes start in states no demonstration
started in. Seeds alone do not say that, so this module compares what the seeds *draw*:

- MetaWorld (LeRobot's ``MetaworldEnv``, seeded random vectors): the environment's random
  vector ``_last_rand_vec`` after ``reset(seed)``: the object and goal positions the task
  randomises (metres; which of them depends on the task: assembly-v3 moves its peg, not its
  nut, so the nut's position alone would call every seed "the same");
- the FR3 kitchen: :func:`lerobot_trajfm.sim.fr3_kitchen.sample_task`'s kettle x, y (m), yaw
  (rad), the microwave's shift (m) and its door angle (rad).

:func:`held_out_report` gives how many distinct initial states the evaluation covered, how many
of them equal a demo's (within ``atol``), and the smallest distance to a demo's.
"""

from __future__ import annotations

import numpy as np

SAME_STATE_ATOL = 1e-6


def initial_state_vectors(task: str, seeds: list[int]) -> np.ndarray:
    """(len(seeds), d): what each reset seed randomises in ``task``."""
    from ..scripts.main_job import is_fr3_kitchen_task

    if is_fr3_kitchen_task(task):
        from ..sim.fr3_kitchen import sample_task

        params = [sample_task(seed) for seed in seeds]
        return np.array([[*p.kettle_xy, p.kettle_yaw, p.microwave_shift, p.microwave_angle] for p in params])
    from ..envs.metaworld_rgbd import MetaworldRGBDEnv

    env = MetaworldRGBDEnv(task, image_size=16, cameras=("corner2",))
    try:
        vectors = []
        for seed in seeds:
            env.reset(seed=seed)
            vectors.append(np.asarray(env._env._last_rand_vec, dtype=np.float64).copy())
        return np.stack(vectors)
    finally:
        env.close()


def held_out_report(task: str, demo_seeds: list[int], eval_seeds: list[int], *, atol: float = SAME_STATE_ATOL) -> dict:
    """Distinct evaluation initial states, how many equal a demo's, and the closest one."""
    demos = initial_state_vectors(task, demo_seeds)
    evals = initial_state_vectors(task, eval_seeds)
    return compare_initial_states(demos, evals, atol=atol)


def compare_initial_states(demos: np.ndarray, evals: np.ndarray, *, atol: float = SAME_STATE_ATOL) -> dict:
    distance = np.linalg.norm(evals[:, None] - demos[None], axis=-1)  # (eval, demo)
    closest = distance.min(axis=1)
    distinct = len(np.unique(np.round(evals / atol).astype(np.int64), axis=0))
    return {
        "eval_initial_states": int(len(evals)),
        "distinct_eval_initial_states": int(distinct),
        "eval_states_equal_to_a_demo": int((closest <= atol).sum()),
        "min_distance_to_a_demo": float(closest.min()),
        "median_distance_to_closest_demo": float(np.median(closest)),
    }
