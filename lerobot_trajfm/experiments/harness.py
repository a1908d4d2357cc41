"""A resumable experiment harness: grids of (task x method x training seed) cells, each one a
real ``lerobot-train`` + ``lerobot-eval``, written as one JSON per finished cell.

    lerobot-trajfm-experiment --grid=smoke                    # a 2-cell sanity grid (minutes)
    lerobot-trajfm-experiment --grid=metaworld_cpu            # assembly / bin-picking / drawer-open
    lerobot-trajfm-experiment --grid=fr3_long_horizon_cpu     # the two-phase FR3 kitchen task
    lerobot-trajfm-experiment --grid=metaworld_cpu --preset=paper --device=cuda --steps=20000
    # closed-loop success vs NFE on the grid's trainings (reused): one RK4 step, four Euler steps
    lerobot-trajfm-experiment --grid=metaworld_cpu --methods='[trajfm@rk4_1,trajfm@euler_4]' \
        --cells='[assembly-v3__trajfm@rk4_1__seed0,assembly-v3__trajfm@euler_4__seed0]'
    # success vs training time along one run: its checkpoints at 800 and 1600 steps evaluated too
    lerobot-trajfm-experiment --grid=fr3_long_horizon_cpu --steps=2400 --eval_checkpoints='[800,1600]'
    # 20-episode cells grown to 50 from their kept checkpoints (seeds 100020.. added, 0-19 kept)
    lerobot-trajfm-experiment --grid=fr3_long_horizon_cpu --steps=2400 --eval_episodes=50 --grow_eval=true
    # ... the ablation cells too (their count is --ablation_eval_episodes, the grid's 20)
    lerobot-trajfm-experiment --grid=fr3_long_horizon_cpu --steps=2400 --ablation_eval_episodes=50 --grow_eval=true
    # ... also cells whose checkpoints went with another machine: trained again, checked to be the same
    lerobot-trajfm-experiment --grid=metaworld_cpu --steps=2400 --eval_episodes=50 --grow_eval=true --grow_retrain=true
    # ... and cells that cannot grow here trained anew (the old cell's file kept under superseded/)
    lerobot-trajfm-experiment --grid=metaworld_cpu --steps=2400 --eval_episodes=50 --grow_eval=true --grow_supersede=true

How it accumulates: a cell's result lands in ``<results_dir>/<cell>.json`` only when its
training and evaluation both finished (written to a temporary file and renamed), so a grid can be
interrupted, resumed, and split across runs and machines: finished cells are skipped, an
interrupted cell leaves no JSON and is redone (its half-written training directory is removed
first). A finished cell counts only at the budget it ran with: resuming a results dir with another
value of any :data:`RESUME_FIELDS` (steps, demos, points, batch, preset, seeds, extra args) or other
evaluation episodes is refused before anything runs (:func:`resume_conflicts`); with
``--grow_eval=true``, cells with fewer episodes than asked get the missing ones from their kept
checkpoint instead (:func:`grow_cell`: the JSON is replaced only once the added episodes finished);
``--grow_retrain=true`` also grows cells whose checkpoint went with another machine, by training them
again and adding episodes only if the new checkpoint is provably the cell's own
(:func:`retrain_for_growth`); ``--grow_supersede=true`` trains a cell that can do neither anew, on all
the episodes, keeping the old cell's file under ``<results_dir>/superseded/`` (:func:`supersede_cell`).
Demos and clouds are recorded once per task into ``<work_dir>/data``; cells whose training
flags are identical (a method and its inference-only ablations, e.g. Euler at eval) share one
training run. Checkpoints stay in ``work_dir`` (outside git); commit only ``results_dir``.

What is evaluated is fixed before looking: the last checkpoint, on evaluation seeds
``eval_seed, eval_seed + 1, ...`` (lerobot-eval seeds episode i with ``--seed`` + i), distinct from
the demos' seeds; every method of a grid gets the same demos, training steps and evaluation seeds.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import draccus

from ..datasets.io import write_json_atomic
from .report import differing_cloud_channels

logger = logging.getLogger(__name__)

_FLOWPOLICY = ("--policy.objective=consistency_fm", "--policy.cfm_segments=2", "--policy.cfm_delta=0.01",
               "--policy.cfm_alpha=1e-5", "--policy.cfm_eps=0.01")  # fmt: skip

# method name -> (lerobot-train flags, lerobot-eval flags). Ablations of section VI-D.
METHODS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "trajfm": ((), ()),
    "consistency_fm": (("--policy.objective=consistency_fm",), ()),
    "ddpm": (("--policy.objective=ddpm",), ()),
    # Consistency FM with FlowPolicy's published hyperparameters (its config/flowpolicy.yaml: K = 2,
    # delta = 1e-2, alpha = 1e-5, eps = 1e-2, one Euler step) instead of the values the paper states
    # for it (delta = 0.7, alpha = 0.8, which `consistency_fm` and trajfm's L_CFM use), with
    # Consistency-FM's stop-gradient target; `flowpolicy_code` also as FlowPolicy's code computes
    # the loss (gradient through both branches, the velocity-term mask).
    "flowpolicy": (_FLOWPOLICY, ()),
    "flowpolicy_code": ((*_FLOWPOLICY, "--policy.cfm_stop_gradient=false", "--policy.cfm_velocity_mask=true"), ()),
    # trajfm whose L_CFM term takes FlowPolicy's hyperparameters (the four added terms unchanged)
    "trajfm_flowpolicy_cfm": (_FLOWPOLICY[1:], ()),
    "no_multistep": (("--policy.lambda_multistep=0",), ()),
    "no_vel": (("--policy.lambda_vel=0",), ()),
    "shared_pointnet": (("--policy.share_point_encoders=true",), ()),  # one PointNet, each view apart
    "merged_cloud": (("--policy.merge_point_clouds=true",), ()),  # the paper's single merged-cloud encoder
    # Euler inference of the full model: at RK4-30's step count, and at its NFE budget (120).
    "euler_same_steps": ((), ("--policy.solver=euler", "--policy.num_inference_steps=30")),
    "euler_same_nfe": ((), ("--policy.solver=euler", "--policy.num_inference_steps=120")),
}


_VARIANT = re.compile(r"^(rk4|euler|ddim)_([1-9][0-9]*)$")


def method_flags(method: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(lerobot-train flags, lerobot-eval flags) of a method name: one of :data:`METHODS`, or
    ``<method>@<solver>_<steps>`` for the same training evaluated with another sampler, e.g.
    ``trajfm@rk4_1`` (one RK4 step, 4 network calls), ``trajfm@euler_4``, ``ddpm@ddim_4``:
    the inference-budget (NFE) study in closed loop, sharing the method's training."""
    base, _, variant = method.partition("@")
    if base not in METHODS:
        raise ValueError(f"unknown method {base!r} in {method!r}; known: {sorted(METHODS)}")
    train_flags, eval_flags = METHODS[base]
    if not variant:
        return train_flags, eval_flags
    match = _VARIANT.match(variant)
    if match is None:
        raise ValueError(f"method {method!r}: the part after '@' must be <rk4|euler|ddim>_<steps>, e.g. rk4_1")
    solver, steps = match.groups()
    if (solver == "ddim") != ("--policy.objective=ddpm" in train_flags):
        raise ValueError(f"method {method!r}: ddim samples the ddpm objective only, rk4/euler the flow objectives")
    return train_flags, (f"--policy.solver={solver}", f"--policy.num_inference_steps={steps}")


@dataclass(frozen=True)
class GridSpec:
    """A grid: tasks x methods x training seeds, and the budget every cell gets."""

    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    num_demos: int = 10
    demo_seed: int = 0
    num_points: int = 256
    steps: int = 800
    batch_size: int = 32
    preset: str = "cpu"
    aux_batch_fraction: float = 0.25
    eval_episodes: int = 50
    eval_seed: int = 100_000
    eval_batch_size: int = 10
    extra_train_args: tuple[str, ...] = ()
    extra_eval_args: tuple[str, ...] = ()
    ablations: tuple[str, ...] = ()  # methods run at the first seed only
    ablation_eval_episodes: int = 20
    # Training steps (< steps) whose checkpoints are also evaluated, for the methods' cells (not the
    # ablations'): success against training time along one run (its schedule unchanged), each in a
    # cell of its own, ``<cell>__step<N>``. Empty: only the last checkpoint.
    eval_checkpoints: tuple[int, ...] = ()


GRIDS: dict[str, GridSpec] = {
    # Two tiny cells: checks the machinery end to end, says nothing about the methods.
    "smoke": GridSpec(
        tasks=("drawer-open-v3",), methods=("trajfm", "consistency_fm"), seeds=(0,), num_demos=2,
        num_points=64, steps=4, batch_size=4, eval_episodes=2, eval_batch_size=2,
        extra_train_args=("--policy.down_dims=[32,64]", "--policy.num_inference_steps=2"),
        extra_eval_args=("--env.episode_length=20",),
    ),  # fmt: skip
    "metaworld_cpu": GridSpec(
        tasks=("assembly-v3", "bin-picking-v3", "drawer-open-v3"), methods=("trajfm", "consistency_fm", "ddpm"),
        seeds=(0, 1, 2), extra_eval_args=("--env.full_episodes=true",),  # DP3's reward protocol
    ),  # fmt: skip
    "fr3_long_horizon_cpu": GridSpec(
        tasks=("microwave-kettle",), methods=("trajfm", "consistency_fm", "ddpm"), seeds=(0, 1, 2),
        ablations=("no_multistep", "no_vel", "euler_same_steps", "euler_same_nfe", "merged_cloud"),
    ),  # fmt: skip
}


@dataclass(frozen=True)
class EvalRuntime:
    """How an evaluation runs, not what it measures: every setting here gives the same episodes and
    results (tested), so cells evaluated either way compare as they are.

    Args:
        async_envs: step the environments in worker processes (LeRobot's ``--eval.use_async_envs``).
        video_from_observation: lerobot-eval's videos film the observation's first-camera colour frame
            (``--env.video_from_observation``, at the camera's image size) instead of rendering a
            256 x 256 frame per step, which costs about as much as the observation's own renders.
    """

    async_envs: bool = False
    video_from_observation: bool = True

    def lerobot_eval_args(self) -> list[str]:
        return [f"--eval.use_async_envs={str(self.async_envs).lower()}",
                f"--env.video_from_observation={str(self.video_from_observation).lower()}"]  # fmt: skip


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    seed: int
    eval_episodes: int
    checkpoint: int | None = None  # the training step evaluated; None: the last checkpoint

    @property
    def name(self) -> str:
        name = f"{self.task}__{self.method}__seed{self.seed}"
        return name if self.checkpoint is None else f"{name}__step{self.checkpoint}"


@dataclass
class ExperimentConfig:
    grid: str = "smoke"
    results_dir: Path | None = None  # default docs/results/<grid>
    work_dir: Path | None = None  # default outputs/experiments/<grid> (checkpoints, datasets)
    cells: list[str] = field(default_factory=list)  # run only these cell names (default: all)
    # Overrides of the grid's budget (None: the grid's value); results record what ran.
    steps: int | None = None
    # Demos recorded per task (None: the grid's). Another count gets its own data directory and
    # trainings, so cells of different demo counts in one work_dir never share either.
    num_demos: int | None = None
    batch_size: int | None = None
    preset: str | None = None
    # Points per view in the built clouds (None: the grid's, 256). Another count gets its own clouds
    # (and trainings), so cells of different counts in one work_dir never share them.
    num_points: int | None = None
    # Share of each batch for L_multistep, L_vel, L_action (None: the grid's 0.25, a CPU speed option;
    # 1.0 is the paper's: pass it with --preset=paper on a GPU).
    aux_batch_fraction: float | None = None
    eval_episodes: int | None = None
    # Evaluation episodes of the ablation cells (None: the grid's, 20); --eval_episodes sets the
    # methods' cells only, so with --grow_eval=true this is the flag that grows an ablation cell.
    ablation_eval_episodes: int | None = None
    # The grid's methods instead of its own (None: the grid's), e.g. '[trajfm@rk4_1,trajfm@euler_4]'
    # for the closed-loop NFE study on the grid's trainings (same work_dir: trainings are reused).
    methods: list[str] | None = None
    # Training seeds instead of the grid's (None: the grid's), e.g. '[3,4]' to add seeds to a grid;
    # the ablations run at the first of them.
    seeds: list[int] | None = None
    # Also evaluate these intermediate checkpoints of each method's training (None: the grid's),
    # e.g. '[800,1600]' with --steps=2400: success vs training time along one run.
    eval_checkpoints: list[int] | None = None
    device: str = "cpu"
    # Step each evaluation's environments in worker processes (LeRobot's --eval.use_async_envs):
    # the same episodes and results. On 2 cores it paid off on full 400-step FR3 episodes only
    # (~1.4x, docs/results.md); off: one process, as every committed cell ran.
    eval_async_envs: bool = False
    # lerobot-eval's videos reuse the observation's colour frame (96 x 128 on FR3, 128 x 128 on
    # MetaWorld) instead of a 256 x 256 render per step: the same results, less evaluation time
    # (EvalRuntime, docs/results.md); false: LeRobot's 256 x 256 videos, as cells before 2026-12-18.
    eval_video_from_observation: bool = True
    dry_run: bool = False  # list the cells, whether finished (with --grow_eval: how each would grow here); run nothing
    # Finished cells with fewer evaluation episodes than --eval_episodes get the missing ones (the
    # next seeds) from their kept checkpoint, appended to their JSON (grow_cell); without it such a
    # results dir is refused as another budget.
    grow_eval: bool = False
    # With --grow_eval: a cell whose checkpoint is not on this machine is trained again from its
    # recorded command on its recorded demos, and gets the missing episodes only if the retrained
    # checkpoint is the cell's own (retrain_for_growth: the same demos, loss curve and weights or
    # first evaluation batch); otherwise refused, the cell's JSON left as it was.
    grow_retrain: bool = False
    # With --grow_eval: a cell whose own training cannot give the missing episodes here (its checkpoint
    # is not on this machine and it is not retrained: --grow_retrain off, or its retraining refused
    # before anything runs, as for trajfm cells before TRAJFM_REPRODUCIBLE_SINCE) is trained anew by
    # its command and evaluated on all the episodes (supersede_cell); the old cell's file is kept, byte
    # for byte, under <results_dir>/superseded/, and the new cell and the report name it.
    grow_supersede: bool = False


def check_spec(spec: GridSpec) -> None:
    """Every budget and name of a grid (with its command-line overrides), checked before anything
    runs, with the flag to fix in the error."""
    for method in (*spec.methods, *spec.ablations):
        method_flags(method)  # a clear error for an unknown name
    for name in ("num_demos", "steps", "batch_size", "eval_episodes", "ablation_eval_episodes", "num_points"):
        if getattr(spec, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(spec, name)}")
    if not spec.seeds or len(set(spec.seeds)) != len(spec.seeds) or any(s < 0 for s in spec.seeds):
        raise ValueError(f"--seeds must be distinct training seeds >= 0, at least one, got {list(spec.seeds)}")
    if not 0 < spec.aux_batch_fraction <= 1:
        raise ValueError(f"--aux_batch_fraction must lie in (0, 1], got {spec.aux_batch_fraction}")
    bad = [c for c in spec.eval_checkpoints if not 0 < c < spec.steps]
    if bad:
        raise ValueError(f"--eval_checkpoints {bad}: each must lie strictly between 0 and the {spec.steps} training steps")


# The budget a finished cell's numbers depend on. Resuming a results dir with other values would
# put cells of two budgets under one name in one report, so it is refused.
RESUME_FIELDS = ("num_demos", "demo_seed", "num_points", "steps", "batch_size", "preset", "aux_batch_fraction",
                 "eval_seed", "extra_train_args", "extra_eval_args")  # fmt: skip


def resume_conflicts(path: Path, spec: GridSpec, cell: Cell, grow: bool = False) -> list[str]:
    """How the finished cell at ``path`` was run differently from what ``spec`` asks now
    ("field: recorded X, asked Y"), or [] if it is the same cell. Fields a cell predates are not
    compared. With ``grow``, fewer evaluation episodes than asked is no conflict (:func:`grow_cell`
    adds the missing ones); more is. An unreadable cell file is an error naming it (never treated as
    to-do and overwritten)."""
    try:
        recorded = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: a finished cell's file that cannot be read ({err}); move it away to rerun the cell") from err
    if not isinstance(recorded, dict):
        raise ValueError(f"{path}: not a cell result (a JSON object); move it away to rerun the cell")
    recorded_as = {**recorded.get("grid", {}), "eval_episodes": recorded.get("cell", {}).get("eval_episodes")}
    asked = json.loads(json.dumps({**asdict(spec), "eval_episodes": cell.eval_episodes}))  # as the JSON holds it
    out = []
    for name in (*RESUME_FIELDS, "eval_episodes"):
        if recorded_as.get(name) is not None and recorded_as[name] != asked[name]:
            if grow and name == "eval_episodes" and recorded_as[name] < asked[name]:
                continue
            label = "eval_episodes (--ablation_eval_episodes)" if name == "eval_episodes" and cell.method in spec.ablations else name
            out.append(f"{label}: recorded {recorded_as[name]!r}, asked {asked[name]!r}")
    return out


def grid_cells(spec: GridSpec) -> list[Cell]:
    check_spec(spec)
    cells = [Cell(t, m, s, spec.eval_episodes, c) for t in spec.tasks for m in spec.methods for s in spec.seeds
             for c in (*sorted(set(spec.eval_checkpoints)), None)]  # fmt: skip
    cells += [Cell(t, m, spec.seeds[0], spec.ablation_eval_episodes) for t in spec.tasks for m in spec.ablations]
    return cells


def _save_freq(spec: GridSpec) -> int:
    """lerobot-train saves every ``save_freq`` steps and at the end: every checkpoint asked for."""
    return math.gcd(spec.steps, *spec.eval_checkpoints)


def _bin(name: str) -> str:
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def _env() -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    return env


_WATCH_EVERY_S = 10.0


def _run(cmd: list[str], log: Path, watch=None) -> float:
    """Run ``cmd`` with its output in ``log``; its wall-clock. ``watch(log_text)``, if given, is called
    every few seconds on the complete lines logged so far: a message back stops the process and is
    raised (a retraining that already differs from the cell it redoes, :func:`retrain_for_growth`)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    logger.info("$ %s", " ".join(cmd))
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=_env())
        try:
            while True:
                try:
                    proc.wait(timeout=_WATCH_EVERY_S if watch is not None else None)
                    break
                except subprocess.TimeoutExpired:
                    text = log.read_text(errors="replace")
                    stop = watch(text[: text.rfind("\n") + 1])
                    if stop:
                        raise RuntimeError(f"{stop} (stopped {Path(cmd[0]).name} early; log {log})") from None
        except BaseException:  # a refusal, an error in the watcher, Ctrl-C: the command does not run on
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            raise
    if proc.returncode != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{Path(cmd[0]).name} failed (exit {proc.returncode}); log {log}:\n{tail}")
    return time.perf_counter() - start


def data_dir(spec: GridSpec, task: str, work: Path) -> Path:
    """Where the demos (``demos_rgbd``) and clouds (``demos_pointclouds``, :func:`_clouds_name`) of ``task`` live."""
    return work / "data" / _data_name(spec, task)


def prepare_data(spec: GridSpec, task: str, work: Path) -> tuple[Path, dict]:
    """Demos and clouds of ``task``, once per grid work dir (atomic: the writers move into place)."""
    from ..scripts.main_job import FR3_KITCHEN_CROP_MAX, FR3_KITCHEN_CROP_MIN, is_fr3_kitchen_task

    data = data_dir(spec, task, work)
    demos, clouds = data / "demos_rgbd", data / _clouds_name(spec)
    times = {}
    fr3 = is_fr3_kitchen_task(task)
    if not demos.exists():
        recorder = "lerobot-trajfm-record-fr3-kitchen" if fr3 else "lerobot-trajfm-record-metaworld"
        times["record_s"] = _run(
            [_bin(recorder), f"--task={task}", f"--num_episodes={spec.num_demos}", f"--root={demos}",
             f"--seed={spec.demo_seed}"], data / "record.log",
        )  # fmt: skip
    if not clouds.exists():
        if fr3:
            crop_min, crop_max = FR3_KITCHEN_CROP_MIN, FR3_KITCHEN_CROP_MAX
        else:
            from ..envs.metaworld_rgbd import WORKSPACE_CROP_MAX as crop_max, WORKSPACE_CROP_MIN as crop_min
        times["build_point_clouds_s"] = _run(
            [_bin("lerobot-trajfm-build-point-clouds"), f"--root={demos}", f"--output_root={clouds}",
             f"--num_points={spec.num_points}", f"--crop_min=[{','.join(map(str, crop_min))}]",
             f"--crop_max=[{','.join(map(str, crop_max))}]"], data / "build_point_clouds.log",
        )  # fmt: skip
    return clouds, times


_DEFAULT_POINTS = GridSpec.__dataclass_fields__["num_points"].default
_DEFAULT_DATA = (GridSpec.__dataclass_fields__["num_demos"].default, GridSpec.__dataclass_fields__["demo_seed"].default)


def _data_name(spec: GridSpec, task: str) -> str:
    """``<task>`` for the default demos (10, seeds from 0: the names earlier runs used), else
    ``<task>__<N>demos_seed<S>``."""
    if (spec.num_demos, spec.demo_seed) == _DEFAULT_DATA:
        return task
    return f"{task}__{spec.num_demos}demos_seed{spec.demo_seed}"


def _clouds_name(spec: GridSpec) -> str:
    """The clouds' directory beside the demos: ``demos_pointclouds`` at the default 256 points per
    view (the name earlier runs used), else ``demos_pointclouds_<P>pts`` (the same demos, other clouds)."""
    return "demos_pointclouds" if spec.num_points == _DEFAULT_POINTS else f"demos_pointclouds_{spec.num_points}pts"


def _train_key(spec: GridSpec, cell: Cell) -> str:
    flags = (*method_flags(cell.method)[0], *spec.extra_train_args, spec.preset, spec.steps, spec.batch_size,
             spec.aux_batch_fraction, spec.num_points)  # fmt: skip
    if (spec.num_demos, spec.demo_seed) != _DEFAULT_DATA:  # the default's keys stay those of earlier runs
        flags = (*flags, _data_name(spec, cell.task))
    if spec.eval_checkpoints:  # the same weights, but a training saved only at its end lacks the others
        flags = (*flags, f"save_freq={_save_freq(spec)}")
    return hashlib.sha256(json.dumps([str(f) for f in flags]).encode()).hexdigest()[:10]


_LOG_FIELD = re.compile(r"\b(step|loss|lr|grdn|loss_[a-z_]+):(\S+)")
_SUFFIX = {"K": 1e3, "M": 1e6, "B": 1e9}


def _number(text: str) -> float:
    if text[-1:] in _SUFFIX:
        return float(text[:-1]) * _SUFFIX[text[-1]]
    return float(text)


def training_curve(log_text: str, log_freq: int) -> list[dict]:
    """The loss curve lerobot-train logged every ``log_freq`` steps: one row per logged line (loss,
    lr, grad norm and each objective term, e.g. ``loss_cfm``, each averaged over the steps since the
    previous line), read from its ``step:... loss:...`` lines. The step is the line's index times
    ``log_freq``: lerobot prints it rounded (2400 as "2K")."""
    rows = []
    for line in log_text.splitlines():
        if " step:" not in line or " loss:" not in line:
            continue
        row = {}
        for key, value in _LOG_FIELD.findall(line):
            try:
                row[key] = _number(value)
            except ValueError:
                continue
        if "loss" in row:
            row["step"] = (len(rows) + 1) * log_freq
            rows.append(row)
    return rows


def _read_train_done(done: Path) -> dict | None:
    """The record of a finished training, or None when there is none or it cannot be read (a marker
    left half-written by a run of an older version): that training is then done again, not trusted."""
    if not done.is_file():
        return None
    try:
        record = json.loads(done.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        logger.warning("%s is unreadable: training %s again", done, done.parent.name)
        return None
    return record if isinstance(record, dict) and "seconds" in record else None


def train_command(spec: GridSpec, cell: Cell, clouds: Path, work: Path, device: str) -> tuple[Path, list[str]]:
    """The training directory of ``cell`` (shared by every cell with the same training flags) and
    the ``lerobot-train`` command that fills it."""
    out = work / "train" / cell.task / f"{_train_key(spec, cell)}_seed{cell.seed}"
    log_freq = max(1, spec.steps // 20)
    cmd = [
        _bin("lerobot-train"), "--policy.type=trajfm", f"--policy.preset={spec.preset}", f"--policy.device={device}",
        f"--policy.aux_batch_fraction={spec.aux_batch_fraction}", "--policy.push_to_hub=false",
        # the CPU budgets' few thousand steps get a warm-up of 50; other presets keep the policy's (DP3's 500)
        *(["--policy.scheduler_warmup_steps=50"] if spec.preset == "cpu" else []),
        f"--dataset.repo_id=local/{cell.task}_pointclouds",
        f"--dataset.root={clouds}", f"--output_dir={out}", f"--steps={spec.steps}", f"--batch_size={spec.batch_size}",
        f"--save_freq={_save_freq(spec)}", f"--log_freq={log_freq}", "--num_workers=0", f"--seed={cell.seed}",
        *method_flags(cell.method)[0], *spec.extra_train_args,
    ]  # fmt: skip
    return out, cmd


def cell_checkpoint(spec: GridSpec, cell: Cell, train_dir: Path) -> Path:
    """The checkpoint of ``train_dir`` that ``cell`` evaluates: the last, or the one saved at step
    ``cell.checkpoint`` (``--eval_checkpoints``)."""
    if cell.checkpoint is None:
        return train_dir / "checkpoints" / "last" / "pretrained_model"
    from lerobot.common.train_utils import get_step_identifier

    return train_dir / "checkpoints" / get_step_identifier(cell.checkpoint, spec.steps) / "pretrained_model"


def checkpoint_digest(checkpoint: Path) -> str | None:
    """sha256 (16 hex digits) of a checkpoint's weights (``model.safetensors``), or None without
    them. lerobot-train writes the same bytes for the same weights, so two trainings gave the same
    policy iff their digests are equal (cells from 2026-12-20 on record it)."""
    weights = Path(checkpoint) / "model.safetensors"
    if not weights.is_file():
        return None
    digest = hashlib.sha256()
    with open(weights, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def train(
    spec: GridSpec, cell: Cell, clouds: Path, work: Path, device: str, retrained_for: str | None = None,
    watch=None, superseding: dict | None = None,
) -> tuple[Path, dict, list[str]]:
    """Train (or reuse a finished training with identical flags); returns the checkpoint and the
    training's record (its own wall-clock and loss curve, kept with it, so a reusing cell reports them
    too, with ``reused: true``). ``retrained_for``: the finished cell this training redoes
    (:func:`retrain_for_growth`), kept in its record so that episodes are never added to that cell
    from it unchecked. ``watch``: see :func:`_run`. ``superseding``: the supersede this training
    belongs to (:func:`supersede_cell`), kept in its record so that a resumed one keeps its reason."""
    out, cmd = train_command(spec, cell, clouds, work, device)
    done = out / "trajfm_train_done.json"
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    log_freq = max(1, spec.steps // 20)
    record = _read_train_done(done) if checkpoint.exists() else None
    if record is not None:
        return checkpoint, {**record, "reused": True}, cmd  # shared with an earlier cell (or run)
    if out.exists():
        shutil.rmtree(out)  # an interrupted training: start it again
    log = work / "logs" / cell.task / f"{out.name}_train.log"  # named like the training, not the cell
    seconds = _run(cmd, log, watch=watch)
    record = {"seconds": seconds, "command": cmd, "curve": training_curve(log.read_text(errors="replace"), log_freq)}
    if retrained_for is not None:
        record["retrained_for_growth"] = retrained_for
    if superseding is not None:
        record["superseding"] = superseding
    write_json_atomic(done, record, indent=None)  # the marker appears whole or not at all
    return checkpoint, {**record, "reused": False}, cmd


def evaluate(
    spec: GridSpec, cell: Cell, checkpoint: Path, work: Path, device: str, first: int = 0,
    runtime: EvalRuntime = EvalRuntime(),
) -> tuple[dict, float, list[str]]:
    """``lerobot-eval`` of ``checkpoint`` on the cell's episodes from the ``first``-th on (seeds
    ``eval_seed + first``, ...): all of them by default; ``first > 0`` adds episodes to a cell
    (:func:`grow_cell`). ``runtime``: how it runs (worker processes, video frames), not what it measures."""
    from ..scripts.main_job import is_fr3_kitchen_task

    fr3 = is_fr3_kitchen_task(cell.task)
    n = cell.eval_episodes - first
    env_args = ["--env.type=fr3_kitchen_rgbd" if fr3 else "--env.type=metaworld_rgbd", f"--env.task={cell.task}"]
    cmd = [
        _bin("lerobot-eval"), f"--policy.path={checkpoint}", f"--policy.device={device}", *env_args,
        f"--eval.n_episodes={n}", f"--eval.batch_size={min(spec.eval_batch_size, n)}",
        *runtime.lerobot_eval_args(), f"--seed={spec.eval_seed + first}",
        *method_flags(cell.method)[1], *spec.extra_eval_args,
    ]  # fmt: skip
    # One directory (and log) per distinct evaluation, so cells of other budgets or grids that share
    # a cell name never overwrite each other's videos and logs.
    key = hashlib.sha256(json.dumps(cmd[1:]).encode()).hexdigest()[:10]
    out = work / "eval" / cell.task / f"{cell.name}__{key}"
    if out.exists():
        shutil.rmtree(out)  # an interrupted evaluation: start it again
    cmd.append(f"--output_dir={out}")
    seconds = _run(cmd, work / "logs" / cell.task / f"{cell.name}__{key}_eval.log")
    info = json.loads((out / "eval_info.json").read_text())
    episodes = []
    for task in info["per_task"]:
        m = task["metrics"]
        for sum_r, max_r, success in zip(m["sum_rewards"], m["max_rewards"], m["successes"], strict=True):
            row = {"seed": spec.eval_seed + first + len(episodes), "sum_reward": float(sum_r),
                   "max_reward": float(max_r), "success": bool(success)}  # fmt: skip
            if fr3:  # the env's reward is graded progress: >= 0.5 once S1 is reached, 1 at success
                row["s1_success"] = float(max_r) >= 0.5
                row["progress"] = float(max_r)  # the episode's best (cells before this field: phase steps only)
            episodes.append(row)
    return {"episodes": episodes, "overall": info["overall"]}, seconds, cmd


def git_commit(results: Path | None = None, root: Path | None = None) -> str | None:
    """HEAD of the checkout this package runs from (``root``), with "-dirty" for uncommitted changes
    to tracked files, or None. New untracked files do not count, nor do changes under ``results``
    (the results dir the harness itself writes: the previous cell's JSON, a regenerated report),
    unless that dir is the checkout itself or holds this package's code."""
    try:
        root = (root or Path(__file__).resolve().parents[2]).resolve()
        spec = []
        if results is not None:
            res = Path(results).resolve()
            package = Path(__file__).resolve().parent.parent
            if res.is_relative_to(root) and res != root and not package.is_relative_to(res):
                spec = ["--", ".", f":(exclude){res.relative_to(root).as_posix()}"]
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", *spec], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("torch", "lerobot", "lerobot_policy_trajfm", "mujoco", "metaworld", "gymnasium_robotics", "mink"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def table_fingerprint(dataset: Path) -> str:
    """sha256 (16 hex digits) of the content of a LeRobot dataset's frame tables
    (``data/**/*.parquet``): each table's columns and types in Arrow's IPC format, metadata dropped."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted((dataset / "data").rglob("*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no frame tables (data/**/*.parquet) under {dataset}: not a LeRobot dataset")
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.relative_to(dataset).as_posix().encode())
        parquet = pq.ParquetFile(path)
        schema = parquet.schema_arrow.remove_metadata()
        digest.update(schema.serialize())
        for batch in parquet.iter_batches(batch_size=256):
            digest.update(pa.RecordBatch.from_arrays(batch.columns, schema=schema).serialize())
    return digest.hexdigest()[:16]


def column_fingerprints(dataset: Path) -> dict[str, dict]:
    """Per column of a LeRobot dataset's frame tables: ``sha256`` (16 hex digits) of its values in
    Arrow's IPC format, and for numeric columns (states, actions, poses) ``mean``, the mean of
    each dimension over all frames (float64, 6 significant digits). Two recordings whose
    :func:`table_fingerprint` differ can then be told apart: which columns differ, and whether
    their means differ at the level of rounding noise or of different trajectories."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted((dataset / "data").rglob("*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no frame tables (data/**/*.parquet) under {dataset}: not a LeRobot dataset")
    digests: dict = {}
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for path in paths:
        parquet = pq.ParquetFile(path)
        schema = parquet.schema_arrow.remove_metadata()
        for batch in parquet.iter_batches(batch_size=256):
            for name, column in zip(schema.names, batch.columns, strict=True):
                field_schema = pa.schema([schema.field(name)])
                digests.setdefault(name, hashlib.sha256()).update(
                    pa.RecordBatch.from_arrays([column], schema=field_schema).serialize()
                )
                values = _numeric_rows(column)
                if values is not None:
                    sums[name] = sums.get(name, 0) + values.sum(axis=0)
                    counts[name] = counts.get(name, 0) + len(values)
    out = {}
    for name, digest in digests.items():
        out[name] = {"sha256": digest.hexdigest()[:16]}
        if counts.get(name):
            out[name]["mean"] = [float(f"{v:.6g}") for v in np.atleast_1d(sums[name] / counts[name])]
    return out


def cloud_channel_fingerprints(dataset: Path) -> dict[str, dict]:
    """Per point-cloud column (``observation.point_cloud.<camera>``, (frames, N, 3 | 6)) of a
    LeRobot dataset's frame tables: ``xyz`` and, where the clouds carry colour, ``rgb``, each the
    sha256 (16 hex digits) of those channels' float32 values and their mean per channel over all
    points (6 significant digits). Two builds of one recording's clouds whose
    :func:`table_fingerprint` differ can then be told apart: geometry (depth, calibration,
    sampling) or colour only (the RGB frames, which the recorder stores as video: another encoder
    or decoder gives other pixels from the same render)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from ..processors.rgbd_to_point_cloud import POINT_CLOUD_KEY

    prefix = POINT_CLOUD_KEY.format(camera="")
    paths = sorted((dataset / "data").rglob("*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no frame tables (data/**/*.parquet) under {dataset}: not a LeRobot dataset")
    digests: dict[tuple[str, str], "hashlib._Hash"] = {}
    sums: dict[tuple[str, str], np.ndarray] = {}
    counts: dict[str, int] = {}
    for path in paths:
        parquet = pq.ParquetFile(path)
        names = [n for n in parquet.schema_arrow.names if n.startswith(prefix)]
        for batch in parquet.iter_batches(batch_size=256, columns=names):
            for name, column in zip(names, batch.columns, strict=True):
                if isinstance(column.type, pa.ExtensionType):  # e.g. the Hugging Face writer's Array2D
                    column = column.storage
                rows = pc.list_flatten(column)  # (frames, N, C) -> one row per point
                values = np.asarray(pc.list_flatten(rows).to_numpy(zero_copy_only=False), dtype=np.float32)
                points = values.reshape(len(rows), values.size // max(1, len(rows)))
                parts = {"xyz": points[:, :3]} | ({"rgb": points[:, 3:]} if points.shape[1] > 3 else {})
                for part, array in parts.items():
                    key = (name, part)
                    digests.setdefault(key, hashlib.sha256()).update(np.ascontiguousarray(array).tobytes())
                    sums[key] = sums.get(key, 0) + array.astype(np.float64).sum(axis=0)
                counts[name] = counts.get(name, 0) + len(points)
    out: dict[str, dict] = {}
    for (name, part), digest in digests.items():
        mean = sums[(name, part)] / max(1, counts[name])
        out.setdefault(name, {})[part] = {"sha256": digest.hexdigest()[:16], "mean": [float(f"{v:.6g}") for v in mean]}
    return out


def _clouds_differ(recorded: dict, clouds: Path) -> str:
    """Where a cell's record has :func:`cloud_channel_fingerprints` (cells from 2026-12-24 on): which
    channels of which clouds differ from those built here, as a clause for an error message."""
    then = recorded.get("demos_pointclouds_channels")
    if not then:
        return ""
    parts = differing_cloud_channels([then, cloud_channel_fingerprints(clouds)])
    return f" (clouds differ in: {', '.join(parts)})" if parts else " (the clouds' channels are equal)"


def _numeric_rows(column) -> "np.ndarray | None":
    """A numeric (or fixed-size list / nested list of numeric) Arrow column as (frames, dims)
    float64, or None for anything else (images, strings)."""
    import numpy as np
    import pyarrow as pa

    if isinstance(column.type, pa.ExtensionType):  # e.g. the Hugging Face writer's Array2D
        column = column.storage
    kind = column.type
    while pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind) or pa.types.is_large_list(kind):
        kind = kind.value_type
    if not (pa.types.is_floating(kind) or pa.types.is_integer(kind) or pa.types.is_boolean(kind)):
        return None
    try:
        rows = np.asarray(column.to_pylist(), dtype=np.float64)
    except ValueError:  # ragged lists
        return None
    return rows.reshape(len(rows), -1)


def data_fingerprint(data: Path, clouds: str = "demos_pointclouds") -> dict:
    """sha256 of the frame tables (``data/**/*.parquet``: states, actions, depth, clouds) of the
    demos and of their clouds, so that cells run on other machines or days can be checked to have
    trained on the same demos (the recorders are seeded; videos are left out, as encoders may differ).
    The same seeds recorded on CPUs of another make can still differ in content (seen for the FR3
    recorder: an Intel and an AMD VM, same packages, same episode lengths and phase steps); the
    report names such recordings (``report.demo_recordings``).

    What is hashed is each table's content (its columns and their types, in Arrow's IPC format),
    not the file's bytes: the Hugging Face writer stamps a random ``fingerprint`` into every
    parquet file's metadata, so two recordings of the same seeds differ in bytes but not in
    content. (Cells written before 2026-12-17 hashed the bytes; ``fingerprint_of`` says which.)
    ``demos_rgbd_columns`` (:func:`column_fingerprints`; cells from 2026-12-19 on) says, for two
    recordings that differ, in which columns and by how much."""
    out = {"demos_rgbd": table_fingerprint(data / "demos_rgbd"), "demos_pointclouds": table_fingerprint(data / clouds)}
    out["fingerprint_of"] = "table content"
    out["demos_rgbd_columns"] = column_fingerprints(data / "demos_rgbd")
    out["demos_pointclouds_channels"] = cloud_channel_fingerprints(data / clouds)
    return out


def run_cell(
    spec: GridSpec, cell: Cell, results: Path, work: Path, device: str, runtime: EvalRuntime = EvalRuntime(),
    extra: dict | None = None, superseding: dict | None = None,
) -> dict:
    """Train (or reuse the training of) ``cell``, evaluate it and write its JSON, with ``extra``
    fields (e.g. :func:`supersede_cell`'s ``supersedes``) added to the record; ``superseding``: see
    :func:`train`."""
    from ..scripts.benchmark import machine

    from ..scripts.main_job import kept_demo_seeds
    from .initial_states import held_out_report

    commit = git_commit(results)  # the code that runs this cell (HEAD may move while it runs)
    clouds, data_times = prepare_data(spec, cell.task, work)
    checkpoint, training, train_cmd = train(spec, cell, clouds, work, device, superseding=superseding)
    train_s = training.get("seconds")
    if cell.checkpoint is not None:
        checkpoint = cell_checkpoint(spec, cell, checkpoint.parents[2])
        if not checkpoint.exists():
            raise FileNotFoundError(f"{cell.name}: its training saved no checkpoint at step {cell.checkpoint}: {checkpoint}")
        # steps cost the same throughout a run: the wall-clock up to this checkpoint, pro rata
        train_s = None if train_s is None else train_s * cell.checkpoint / spec.steps
    evaluation, eval_s, eval_cmd = evaluate(spec, cell, checkpoint, work, device, runtime=runtime)
    demo_seeds = kept_demo_seeds(clouds.parent / "demos_rgbd", cell.task)
    eval_seeds = [e["seed"] for e in evaluation["episodes"]]
    result = {
        "cell": asdict(cell) | {"name": cell.name},
        "grid": asdict(spec),
        "device": device,
        "git_commit": commit,
        "machine": machine(),
        "versions": _versions(),
        # train_s: the training's own wall-clock, also when this cell reused it (older trainings
        # recorded none: then None)
        # (for an intermediate checkpoint: the training's wall-clock up to it, pro rata by steps)
        "wall_clock_s": {**data_times, "train_s": train_s, "eval_s": eval_s},
        "train_shared_with_earlier_cell": training["reused"],
        "train_curve": training.get("curve", []),
        "commands": {"train": train_cmd, "eval": eval_cmd},
        "checkpoint_evaluated": "last" if cell.checkpoint is None else cell.checkpoint,
        "checkpoint_sha256": checkpoint_digest(checkpoint),
        "demo_seeds": demo_seeds,
        "data_fingerprint": data_fingerprint(clouds.parent, clouds.name),
        "held_out": held_out_report(cell.task, demo_seeds, eval_seeds),
        **evaluation,
        **(extra or {}),
    }
    results.mkdir(parents=True, exist_ok=True)
    write_json_atomic(results / f"{cell.name}.json", result, indent=2)  # only now does the cell look finished
    return result


def _evaluation_record(result: dict) -> dict:
    """One ``lerobot-eval`` run of a cell: which episodes, what ran, where and how long."""
    seeds = [e["seed"] for e in result["episodes"]]
    return {"first_seed": seeds[0] if seeds else None, "episodes": len(seeds),
            "eval_s": result["wall_clock_s"]["eval_s"], "command": result["commands"]["eval"],
            "git_commit": result["git_commit"], "machine": result["machine"], "versions": result["versions"],
            "overall": result["overall"]}  # fmt: skip


_EPISODE_FIELDS = ("seed", "sum_reward", "max_reward", "success")


def _first_batch_size(recorded: dict, spec: GridSpec) -> int:
    """How many episodes the cell's first ``lerobot-eval`` ran together (its ``--eval.batch_size``):
    the policy's noise for those depends on the batch, so only that whole batch can be re-evaluated
    to the same numbers."""
    runs = recorded.get("evaluations") or [{"command": (recorded.get("commands") or {}).get("eval") or []}]
    for arg in runs[0].get("command") or []:
        if arg.startswith("--eval.batch_size="):
            return int(arg.split("=", 1)[1])
    return min(spec.eval_batch_size, len(recorded.get("episodes") or []))


def retrain_for_growth(
    spec: GridSpec, cell: Cell, recorded: dict, work: Path, device: str, runtime: EvalRuntime = EvalRuntime(),
    results: Path | None = None,
) -> tuple[Path, dict]:
    """Train a finished cell again on this machine (its checkpoint went with another one) and prove
    that the new checkpoint is the cell's own before any episode is added to it; returns the
    checkpoint and a record of the retraining and of each check (kept in the cell's ``retrainings``).
    A retraining already here (kept from an earlier try) is reused, and checked again.

    The checks, each refusing with what differs (the cell's JSON is not touched; a finished new
    training stays in the work dir, where a rerun into another ``--results_dir`` reuses it):

    1. the demos: this machine's recording has the table fingerprints the cell trained on (cells
       that hashed file bytes, before 2026-12-17, cannot be compared here: checks 2-3 decide);
    2. the loss curve: every value lerobot-train logged equals the recorded one, compared while it
       trains (a training that differs is stopped at its first differing line, not run to the end);
    3. the policy: the weights' sha256 equals the recorded ``checkpoint_sha256``, or, for cells that
       predate it, the cell's first evaluation batch (the episodes its first ``lerobot-eval`` ran
       together) evaluated again gives the same episodes, reward for reward, to the last digit.

    Training is deterministic on one CPU model with the same packages (seen: the assembly ddpm cell
    rerun on another Intel VM, the smoke grid retrained here, drawer-open flowpolicy seed 1 retrained
    on a VM of its CPU model), not across models (two AMD EPYC VMs of other CPU models: the same
    logged losses, grad norms apart from step 480 of 2400; cells record ``machine.cpu_id`` from
    2026-12-20); trajfm-objective trainings only from :data:`TRAJFM_REPRODUCIBLE_SINCE` on (earlier
    cells of theirs are refused before anything runs). Where it is not, the checks say so instead of
    mixing two policies' episodes in one cell."""
    name = cell.name
    clouds, data_times = prepare_data(spec, cell.task, work)
    fingerprint = recorded.get("data_fingerprint") or {}
    checks = []
    if fingerprint.get("fingerprint_of") == "table content":
        here = {"demos_rgbd": table_fingerprint(clouds.parent / "demos_rgbd"), "demos_pointclouds": table_fingerprint(clouds)}
        there = {k: fingerprint.get(k) for k in here}
        if here != there:
            raise ValueError(
                f"{name}: the demos on this machine ({here}) are not the ones it trained on ({there}){_clouds_differ(fingerprint, clouds)}: "
                f"a training on them would be another cell; rerun it into another --results_dir (report: 'Demo recordings')"
            )
        checks.append("demos: same table fingerprints")
    recorded_curve = recorded.get("train_curve") or []
    log_freq = max(1, spec.steps // 20)

    def differs(curve: list[dict], then_: str = "the cell is left as it was") -> str | None:
        for now, then in zip(curve, recorded_curve):
            if any(now.get(k) != v for k, v in then.items()):
                return (f"{name}: retrained, but its loss curve differs from the cell's at step {then.get('step')} "
                        f"(recorded {then}, now {now}): training does not reproduce on this machine; {then_}")  # fmt: skip
        return None

    # compared line by line while it trains: a training that differs is stopped at its first differing line
    watch = (lambda text: differs(training_curve(text, log_freq))) if recorded_curve else None
    checkpoint, training, train_cmd = train(spec, cell, clouds, work, device, retrained_for=name, watch=watch)
    kept = f"the new training stays in {checkpoint.parents[2]}; the cell is left as it was"
    curve = training.get("curve") or []
    if recorded_curve:
        if len(curve) != len(recorded_curve):
            raise RuntimeError(f"{name}: retrained, but lerobot-train logged {len(curve)} loss lines, the cell {len(recorded_curve)}; {kept}")
        if (why := differs(curve, kept)) is not None:  # e.g. the last lines, logged after the last look
            raise RuntimeError(why)
        checks.append(f"loss curve: {len(curve)} logged lines equal")
    record = {"train_s": training.get("seconds"), "train_reused": training["reused"], "train_command": train_cmd,
              "data_s": data_times, "git_commit": git_commit(results), "checks": checks}  # fmt: skip
    digest, wanted = checkpoint_digest(checkpoint), recorded.get("checkpoint_sha256")
    if wanted is not None:
        if digest != wanted:
            raise RuntimeError(f"{name}: retrained, but its weights' sha256 {digest} is not the cell's {wanted}; {kept}")
        checks.append(f"weights: sha256 {digest} equal")
    else:
        have = recorded.get("episodes") or []
        k = min(_first_batch_size(recorded, spec), len(have))
        again, eval_s, eval_cmd = evaluate(spec, replace(cell, eval_episodes=k), checkpoint, work, device, runtime=runtime)
        for now, then in zip(again["episodes"], have[:k], strict=True):
            if any(now.get(f) != then.get(f) for f in _EPISODE_FIELDS):
                raise RuntimeError(
                    f"{name}: retrained, but its first evaluation batch differs at seed {then.get('seed')} "
                    f"(recorded {[then.get(f) for f in _EPISODE_FIELDS]}, now {[now.get(f) for f in _EPISODE_FIELDS]}): "
                    f"not the cell's policy; {kept}"
                )
        checks.append(f"first evaluation batch: {k} episodes equal")
        record["first_batch_eval"] = {"episodes": k, "eval_s": eval_s, "command": eval_cmd}
    from ..scripts.benchmark import machine

    record.update(machine=machine(), checkpoint_sha256=digest)
    logger.info("%s: retrained checkpoint is the cell's own (%s)", name, "; ".join(checks))
    return checkpoint, record


_DIR_FLAGS = ("--output_dir=", "--dataset.root=")


def _same_dirs(args: list[str]) -> list[str]:
    """``args`` with the directories of :data:`_DIR_FLAGS` resolved against the current directory,
    so that a training recorded as ``--output_dir=outputs/...`` is the one ``--work_dir=/abs/outputs/...``
    names from the same place."""
    out = []
    for arg in args:
        flag = next((f for f in _DIR_FLAGS if arg.startswith(f)), None)
        out.append(arg if flag is None else flag + str(Path(arg[len(flag):]).resolve()))
    return out


# The first commit whose trajfm training reproduces itself on CPU (objectives.select_rows). Before it,
# the backward of the per-query condition gather added with parallel atomics, so a trajfm-objective
# training (trajfm, its ablations, trajfm_flowpolicy_cfm) differed from its own rerun on one VM within
# a few hundred steps: no retraining can be such a cell.
TRAJFM_REPRODUCIBLE_SINCE = "ca0e6cbfd9ea5c8faa4a95663dd7505baf87073a"


class RetrainingRefused(ValueError):
    """A grow refused before anything runs because no retraining can reproduce the cell on any
    machine (:func:`retraining_refusal`)."""


class NotItsTraining(FileNotFoundError):
    """The cell's own training is not on this machine: none is there, or (``other_here``) the finished
    training in its directory is another one (its loss curve is not the one the cell recorded, e.g. a
    training that superseded another cell of the same training, :func:`supersede_cell`), whose record
    (``trajfm_train_done.json``) is ``kept``."""

    def __init__(self, message: str, other_here: bool = False, kept: dict | None = None):
        super().__init__(message)
        self.other_here = other_here
        self.kept = kept or {}


def _same_curve(now: list[dict], recorded: list[dict]) -> bool:
    """Whether a training's logged curve is the one a cell recorded: as many lines, each value the
    cell has equal (a newer harness may read more fields from the same lines)."""
    return len(now) == len(recorded) and all(all(n.get(k) == v for k, v in r.items()) for n, r in zip(now, recorded))


def _lacks_commit(commit: str | None, since: str) -> bool | None:
    """Whether the history of ``commit`` (a cell's ``git_commit``, "-dirty" allowed) lacks ``since``;
    None where this checkout's git cannot tell (no git, an unknown commit)."""
    if not commit:
        return None
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "merge-base", "--is-ancestor", since, commit.removesuffix("-dirty")],
                             cwd=root, capture_output=True)  # fmt: skip
    except OSError:
        return None
    return {0: False, 1: True}.get(out.returncode)


def retraining_refusal(method: str, recorded: dict) -> str | None:
    """Why no retraining can reproduce a cell of ``method`` whatever the machine, or None: a
    trajfm-objective cell recorded at a commit without :data:`TRAJFM_REPRODUCIBLE_SINCE`."""
    train_flags = method_flags(method)[0]
    if "--policy.objective=consistency_fm" in train_flags or "--policy.objective=ddpm" in train_flags:
        return None
    commit = recorded.get("git_commit")
    if not _lacks_commit(commit, TRAJFM_REPRODUCIBLE_SINCE):
        return None
    return (f"it trained at {commit[:7]}, before {TRAJFM_REPRODUCIBLE_SINCE[:7]}, when a trajfm training did not "
            "reproduce itself on CPU (the condition gather's backward added with parallel atomics): a retraining "
            "would be another policy")  # fmt: skip


def _grow_source(
    spec: GridSpec, cell: Cell, recorded: dict, work: Path, device: str, retrain: bool
) -> tuple[Path, bool]:
    """What :func:`grow_cell` checks before it runs anything (and ``--dry_run`` with it): the checkpoint
    of the training the cell recorded, and whether it must first be retrained and proved the cell's
    own (its checkpoint is not here, or is a retraining's). Raises what a grow refuses."""
    name = cell.name
    seeds = [e.get("seed") for e in recorded.get("episodes") or []]
    if seeds != list(range(spec.eval_seed, spec.eval_seed + len(seeds))):
        raise ValueError(
            f"{name}: its episodes' seeds are not {spec.eval_seed}, {spec.eval_seed + 1}, ...; cannot add to them"
        )
    clouds = data_dir(spec, cell.task, work) / _clouds_name(spec)
    out, train_cmd = train_command(spec, cell, clouds, work, device)
    recorded_train = (recorded.get("commands") or {}).get("train") or []
    # the binary's path may differ between checkouts; a directory is the same given relative or absolute
    if _same_dirs(recorded_train[1:]) != _same_dirs(train_cmd[1:]):
        wanted = next((a for a in recorded_train if a.startswith("--output_dir=")), "none recorded")
        raise ValueError(
            f"{name}: it was evaluated from another training ({wanted}) than this command names "
            f"(--output_dir={out}); pass the flags it ran with (e.g. --eval_checkpoints, --steps, --work_dir)"
        )
    checkpoint = cell_checkpoint(spec, cell, out)
    marker = _read_train_done(out / "trajfm_train_done.json") if checkpoint.exists() else None
    recorded_curve = recorded.get("train_curve") or []
    if marker is not None and recorded_curve and marker.get("curve") and not _same_curve(marker["curve"], recorded_curve):
        raise NotItsTraining(
            f"{name}: the training kept in {out} is another one than the cell was evaluated from (its loss curve "
            "differs from the cell's); move it away to retrain the cell, --grow_supersede=true evaluates it as the "
            "cell anew (the old cell kept under superseded/), or rerun the cell into another --results_dir",
            other_here=True, kept=marker,
        )
    if marker is None and not retrain:
        raise NotItsTraining(
            f"{name}: cannot add episodes, its training's checkpoint {checkpoint} is not on this machine (or its "
            "training never finished here); --grow_retrain=true trains it again and adds episodes only if it "
            "reproduces the cell, --grow_supersede=true trains it anew (the old cell kept under superseded/), "
            "or rerun the cell into another --results_dir"
        )
    needs_retraining = marker is None or bool(marker.get("retrained_for_growth"))
    if needs_retraining and cell.checkpoint is not None:
        raise ValueError(f"{name}: an intermediate checkpoint's cell is not retrained; grow its training's last-checkpoint cell")
    if needs_retraining and retrain and (refusal := retraining_refusal(cell.method, recorded)):
        raise RetrainingRefused(f"{name}: {refusal}; --grow_supersede=true trains it anew here (the old cell kept "
                                "under superseded/), or rerun the cell into another --results_dir")  # fmt: skip
    return checkpoint, needs_retraining


SUPERSEDED_DIR = "superseded"


def _superseded_copy(results: Path, cell: Cell, data: bytes | None = None) -> Path:
    """Where :func:`supersede_cell` keeps the finished file of ``cell`` it replaces (named by the sha256
    of its bytes, ``data``, read from the file where not given)."""
    if data is None:
        data = (results / f"{cell.name}.json").read_bytes()
    return results / SUPERSEDED_DIR / f"{cell.name}__{hashlib.sha256(data).hexdigest()[:12]}.json"


def supersede_reason(
    spec: GridSpec, cell: Cell, recorded: dict, work: Path, device: str, retrain: bool, results: Path
) -> str | None:
    """Why ``--grow_supersede=true`` trains ``cell`` anew instead of growing it, or None where it grows
    (from its checkpoint here, or by the retraining ``--grow_retrain`` asks for). Only a cell whose own
    training cannot give the episodes here is superseded: its training is not on this machine and is
    not retrained (``retrain`` off, or its retraining refused before anything runs). What else a grow
    refuses (another training directory, other seeds, an intermediate checkpoint's cell: supersede its
    training's last-checkpoint cell, or rerun it into another results dir) is raised as it is.

    A supersede interrupted after its new training finished is resumed with the reason it started
    with (its training's record keeps it), not with "the training kept here is another one": that
    training is the supersede's own (``results``: the cell's results dir, where its copy would be kept)."""
    try:
        _grow_source(spec, cell, recorded, work, device, retrain)
    except NotItsTraining as missing:
        if cell.checkpoint is not None:
            raise ValueError(f"{cell.name}: an intermediate checkpoint's cell is not superseded; rerun it into "
                             "another --results_dir") from missing  # fmt: skip
        if not missing.other_here:
            return "its training is not on this machine" + ("" if retrain else " and --grow_retrain is off")
        kept = missing.kept
        began = kept.get("superseding") or {}
        if began.get("file") == str(_superseded_copy(results, cell).relative_to(results)):
            return began["why"]  # this cell's own supersede (its copy is named by cell and file), resumed
        if kept.get("retrained_for_growth"):
            raise ValueError(f"{cell.name}: the training kept in its directory is a retraining for another cell's "
                             "growth; move it away to supersede the cell") from missing  # fmt: skip
        refusal = retraining_refusal(cell.method, recorded)
        return ("the training kept here is another one than the cell was evaluated from"
                + ("" if refusal is None else f", and no retraining can reproduce the cell's: {refusal}"))  # fmt: skip
    except RetrainingRefused:
        return f"no retraining can reproduce it: {retraining_refusal(cell.method, recorded)}"
    return None


def _superseded_record(recorded: dict, kept: Path, results: Path, why: str) -> dict:
    episodes = recorded.get("episodes") or []
    machine = recorded.get("machine") or {}
    return {"file": str(kept.relative_to(results)), "why": why, "episodes": len(episodes),
            "successes": sum(bool(e.get("success")) for e in episodes),
            "seeds": [e.get("seed") for e in episodes], "git_commit": recorded.get("git_commit"),
            "checkpoint_sha256": recorded.get("checkpoint_sha256"),
            "machine": {k: machine.get(k) for k in ("processor", "cpu_id")},
            "train_s": (recorded.get("wall_clock_s") or {}).get("train_s")}  # fmt: skip


def supersede_cell(
    spec: GridSpec, cell: Cell, recorded: dict, results: Path, work: Path, device: str, why: str,
    runtime: EvalRuntime = EvalRuntime(),
) -> dict:
    """A finished cell with fewer episodes than ``cell.eval_episodes`` whose own training cannot give
    them here (:func:`supersede_reason`, the ``why``), trained anew by its command and evaluated on all
    the episodes (:func:`run_cell`). The old episodes are another training's, so none is kept in the
    new cell: the old file is copied, byte for byte, to ``<results>/superseded/<cell>__<sha256[:12]>.json``
    before anything runs (an interruption leaves the old cell in place and its copy, and a rerun
    copies nothing again), and the new cell names it, with its result, under ``supersedes``. The
    report lists each superseded cell beside its successor, so a result is never replaced unseen."""
    data = (results / f"{cell.name}.json").read_bytes()
    kept = _superseded_copy(results, cell, data)
    if not kept.exists():
        kept.parent.mkdir(parents=True, exist_ok=True)
        tmp = kept.with_suffix(".json.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, kept)
    logger.info("%s: superseded (%s); the old cell kept as %s, trained anew", cell.name, why, kept)
    superseding = {"file": str(kept.relative_to(results)), "why": why}
    return run_cell(spec, cell, results, work, device, runtime, superseding=superseding,
                    extra={"supersedes": _superseded_record(recorded, kept, results, why)})  # fmt: skip


def retraining_outlook(recorded: dict, cpu_id: str | None) -> str:
    """Whether a retraining on a machine with ``cpu_id`` (``machine.cpu_id``) can be expected to give a
    cell's weights, for ``--dry_run``: training reproduced on one CPU model and not across models (see
    :func:`retrain_for_growth`). The CPU models known to give them are the cell's machine's and those of
    its retrainings, each of which passed the checks."""
    machines = [recorded.get("machine") or {}, *((r or {}).get("machine") or {} for r in recorded.get("retrainings") or [])]
    known = sorted({m["cpu_id"] for m in machines if m.get("cpu_id")})
    if cpu_id is not None and cpu_id in known:
        return f"it trained on this CPU model ({cpu_id}): a retraining here is expected to reproduce it"
    if known:
        return (f"it trained on {' and '.join(known)}, this machine is {cpu_id or 'of unknown CPU model'}: "
                "retrainings on another CPU model have not reproduced a cell so far")  # fmt: skip
    processor = (recorded.get("machine") or {}).get("processor") or "an unrecorded CPU"
    return f"it trained on {processor!r} before CPU models were recorded: only a retraining's checks can tell"


def grow_outlook(spec: GridSpec, cell: Cell, recorded: dict, work: Path, device: str, retrain: bool) -> str:
    """How ``--grow_eval=true`` would add episodes to a cell on this machine, said by ``--dry_run``
    without running anything: from the checkpoint here, by retraining it first (and whether that can
    be expected to reproduce the cell), or refused, and why."""
    from ..scripts.benchmark import _cpu_id

    try:
        checkpoint, needs_retraining = _grow_source(spec, cell, recorded, work, device, retrain)
    except NotItsTraining as missing:
        if missing.other_here:
            return f"refused: {str(missing).removeprefix(cell.name + ': ')}"
        return f"its checkpoint is not here: pass --grow_retrain=true to retrain it; {retraining_outlook(recorded, _cpu_id())}"
    except ValueError as refused:
        return f"refused: {str(refused).removeprefix(cell.name + ': ')}"
    if not needs_retraining:
        return "from its checkpoint here"
    if checkpoint.exists():
        how = "from the retraining kept here, checked again first"
    else:
        demos = data_dir(spec, cell.task, work) / _clouds_name(spec)
        how = "retrained first, and checked" + ("" if demos.is_dir() else ", after its demos are recorded here")
    return f"{how}; {retraining_outlook(recorded, _cpu_id())}"


def grow_cell(
    spec: GridSpec, cell: Cell, recorded: dict, results: Path, work: Path, device: str,
    runtime: EvalRuntime = EvalRuntime(), retrain: bool = False,
) -> dict:
    """A finished cell with fewer evaluation episodes than ``cell.eval_episodes``, given the missing
    ones: its kept checkpoint evaluated on the next seeds (``eval_seed + n``, ...), the episodes
    appended, the summaries (``overall``, ``held_out``, eval wall-clock) redone over all of them, and
    each ``lerobot-eval`` run listed under ``evaluations``. The episodes it has are not evaluated again.

    The added episodes come from another ``lerobot-eval`` process: their initial states are those of
    their seeds, as in one longer evaluation, but the policy's noise is drawn from that process's own
    seeded stream, so they are not bit-identical to a single evaluation of all the episodes (equally
    valid samples; the same command twice gives the same ones).

    Refused, with the cell's JSON left as it was, when the training the cell recorded is not the one
    this command's flags name, or its checkpoint is no longer on this machine and ``retrain`` is off
    (``--grow_retrain=true``: :func:`retrain_for_growth` trains it again and checks that it is the
    cell's own; else rerun the cell into another ``--results_dir``)."""
    from .initial_states import held_out_report

    name = cell.name
    have = recorded.get("episodes") or []
    checkpoint, needs_retraining = _grow_source(spec, cell, recorded, work, device, retrain)
    retraining = None
    if needs_retraining:  # not the training that made the cell: check it
        checkpoint, retraining = retrain_for_growth(spec, cell, recorded, work, device, runtime, results)
        digest = retraining["checkpoint_sha256"]
    else:
        digest = checkpoint_digest(checkpoint)
        if recorded.get("checkpoint_sha256") not in (None, digest):
            raise RuntimeError(
                f"{name}: the checkpoint here ({checkpoint}) has other weights than the cell recorded "
                f"(sha256 {digest}, recorded {recorded['checkpoint_sha256']}); the cell is left as it was"
            )
    commit = git_commit(results)
    evaluation, eval_s, eval_cmd = evaluate(
        spec, cell, checkpoint, work, device, first=len(have), runtime=runtime
    )
    from ..scripts.benchmark import machine

    added = {"episodes": evaluation["episodes"], "wall_clock_s": {"eval_s": eval_s}, "commands": {"eval": eval_cmd},
             "git_commit": commit, "machine": machine(), "versions": _versions(), "overall": evaluation["overall"]}  # fmt: skip
    runs = recorded.get("evaluations") or [_evaluation_record(recorded)]
    episodes = [*have, *evaluation["episodes"]]
    n = len(episodes)
    result = {
        **recorded,
        "cell": {**recorded["cell"], "eval_episodes": n},
        "wall_clock_s": {**recorded.get("wall_clock_s", {}), "eval_s": sum(r["eval_s"] or 0 for r in runs) + eval_s},
        "evaluations": [*runs, _evaluation_record(added)],
        # the weights evaluated (cells before this field get it here, from the checkpoint they were grown from)
        "checkpoint_sha256": recorded.get("checkpoint_sha256") or digest,
        **({"retrainings": [*recorded.get("retrainings", []), retraining]} if retraining else {}),
        "held_out": held_out_report(cell.task, recorded["demo_seeds"], [e["seed"] for e in episodes]),
        "episodes": episodes,
        "overall": {"n_episodes": n, "pc_success": 100 * sum(e["success"] for e in episodes) / n,
                    "avg_sum_reward": sum(e["sum_reward"] for e in episodes) / n,
                    "avg_max_reward": sum(e["max_reward"] for e in episodes) / n},  # fmt: skip
    }
    write_json_atomic(results / f"{name}.json", result, indent=2)  # the old file stays whole until now
    return result


def run(cfg: ExperimentConfig) -> dict[str, str]:
    if cfg.grid not in GRIDS:
        raise ValueError(f"unknown --grid={cfg.grid!r}; choose one of {sorted(GRIDS)}")
    spec = GRIDS[cfg.grid]
    if cfg.grow_retrain and not cfg.grow_eval:
        raise ValueError("--grow_retrain=true retrains cells to add episodes to them: pass it with --grow_eval=true")
    if cfg.grow_supersede and not cfg.grow_eval:
        raise ValueError("--grow_supersede=true trains anew cells that cannot grow: pass it with --grow_eval=true")
    overrides = {
        "steps": cfg.steps, "num_demos": cfg.num_demos, "batch_size": cfg.batch_size, "preset": cfg.preset,
        "num_points": cfg.num_points, "aux_batch_fraction": cfg.aux_batch_fraction, "eval_episodes": cfg.eval_episodes,
        "ablation_eval_episodes": cfg.ablation_eval_episodes,
        "methods": None if cfg.methods is None else tuple(cfg.methods),
        "seeds": None if cfg.seeds is None else tuple(cfg.seeds),
        "eval_checkpoints": None if cfg.eval_checkpoints is None else tuple(cfg.eval_checkpoints),
    }  # fmt: skip
    overrides = {k: v for k, v in overrides.items() if v is not None}
    spec = replace(spec, **overrides)
    results = Path(cfg.results_dir or f"docs/results/{cfg.grid}")
    work = Path(cfg.work_dir or f"outputs/experiments/{cfg.grid}")
    cells = grid_cells(spec)
    if cfg.cells:
        names = {c.name for c in cells}
        unknown = [n for n in cfg.cells if n not in names]
        if unknown:
            raise ValueError(f"unknown --cells {unknown}; this grid has {sorted(names)}")
        cells = [c for c in cells if c.name in cfg.cells]
    conflicts = {c.name: resume_conflicts(results / f"{c.name}.json", spec, c, grow=cfg.grow_eval)
                 for c in cells if (results / f"{c.name}.json").exists()}  # fmt: skip
    conflicts = {name: why for name, why in conflicts.items() if why}
    if conflicts:
        details = "; ".join(f"{name} ({', '.join(why)})" for name, why in sorted(conflicts.items()))
        raise ValueError(
            f"{results} already holds cells run with another budget than this command asks: {details}. "
            "Pass another --results_dir for this budget (lerobot-trajfm-experiment-report --include puts "
            "them side by side), or the recorded values to resume this one"
            + ("" if cfg.grow_eval else " (--grow_eval=true adds evaluation episodes to finished cells)") + "."
        )
    runtime = EvalRuntime(cfg.eval_async_envs, cfg.eval_video_from_observation)
    status = {}
    for i, cell in enumerate(cells, 1):
        path = results / f"{cell.name}.json"
        recorded = json.loads(path.read_text()) if path.exists() else None
        have = None if recorded is None else len(recorded.get("episodes") or [])
        if recorded is not None and cfg.grow_eval and have < cell.eval_episodes:
            why = None
            if cfg.grow_supersede:
                try:
                    why = supersede_reason(spec, cell, recorded, work, cfg.device, cfg.grow_retrain, results)
                except ValueError as refused:
                    if not cfg.dry_run:
                        raise
                    refused = str(refused).removeprefix(cell.name + ": ")
                    status[cell.name] = f"to grow ({have} of {cell.eval_episodes} episodes; refused: {refused})"
                    continue
            if why is not None:
                if cfg.dry_run:
                    status[cell.name] = (f"to supersede ({have} of {cell.eval_episodes} episodes; {why}: trained anew "
                                         f"and evaluated on all {cell.eval_episodes}, the old cell kept under "
                                         f"{SUPERSEDED_DIR}/)")  # fmt: skip
                    continue
                logger.info("[%d/%d] %s: %d episodes, cannot grow here (%s): superseding it ...", i, len(cells),
                            cell.name, have, why)  # fmt: skip
                result = supersede_cell(spec, cell, recorded, results, work, cfg.device, why, runtime)
                successes = sum(e["success"] for e in result["episodes"])
                logger.info("[%d/%d] %s: %d/%d successes (it had %d/%d)", i, len(cells), cell.name, successes,
                            len(result["episodes"]), sum(e["success"] for e in recorded["episodes"]), have)  # fmt: skip
                status[cell.name] = "superseded"
                continue
            if cfg.dry_run:
                outlook = grow_outlook(spec, cell, recorded, work, cfg.device, cfg.grow_retrain)
                status[cell.name] = f"to grow ({have} of {cell.eval_episodes} episodes; {outlook})"
                continue
            logger.info("[%d/%d] %s: %d episodes, adding %d ...", i, len(cells), cell.name, have,
                        cell.eval_episodes - have)  # fmt: skip
            result = grow_cell(spec, cell, recorded, results, work, cfg.device, runtime, retrain=cfg.grow_retrain)
            successes = sum(e["success"] for e in result["episodes"])
            logger.info("[%d/%d] %s: %d/%d successes", i, len(cells), cell.name, successes, len(result["episodes"]))
            status[cell.name] = "grew"
            continue
        if recorded is not None:
            status[cell.name] = "finished earlier"
            logger.info("[%d/%d] %s: finished earlier, skipped", i, len(cells), cell.name)
            if cfg.grow_eval and cell.method in spec.ablations and have < spec.eval_episodes:
                logger.info("  %s is an ablation cell: its episodes are --ablation_eval_episodes (%d), not "
                            "--eval_episodes; pass --ablation_eval_episodes=%d to grow it", cell.name,
                            spec.ablation_eval_episodes, spec.eval_episodes)  # fmt: skip
            continue
        if cfg.dry_run:
            status[cell.name] = "to do"
            continue
        logger.info("[%d/%d] %s ...", i, len(cells), cell.name)
        result = run_cell(spec, cell, results, work, cfg.device, runtime)
        successes = sum(e["success"] for e in result["episodes"])
        logger.info("[%d/%d] %s: %d/%d successes", i, len(cells), cell.name, successes, len(result["episodes"]))
        status[cell.name] = "ran"
    print("\n".join(f"{name}: {state}" for name, state in status.items()))
    return status


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()
    run(draccus.parse(ExperimentConfig))


if __name__ == "__main__":
    main()
