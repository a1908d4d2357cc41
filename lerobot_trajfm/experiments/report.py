"""The experiment report: tables with intervals, paired differences and a bar chart, from the
cell JSONs that ``lerobot-trajfm-experiment`` writes.

    lerobot-trajfm-experiment-report --results_dir=docs/results/metaworld_cpu
    # a training-budget sweep: cells of several results dirs (one per budget) in one report
    lerobot-trajfm-experiment-report --results_dir=docs/results/budget_assembly-v3 \
        --include='[docs/results/metaworld_cpu_20eps,docs/results/metaworld_cpu_20eps_2400steps]'

Per task, method and training budget (steps, and demos where cells trained on different sets),
pooled over training seeds: success rate with its Wilson 95% interval, mean episode reward with a
bootstrap 95% interval, first-phase (S1) success where the task has phases (and graded progress
where the cells carry it), and the paired difference to ``trajfm`` (success, and S1 and progress
where there are) and the ratio of mean rewards ``trajfm / this`` (the comparison that survives
MetaWorld v3's reward scale being not the paper's) on the same (training seed, evaluation seed)
episodes at the same budget; below it, the same for every pair of methods, and each method against
itself at another budget (more demos or steps, or a later checkpoint). With more than one training
seed, a row also gives each seed's success and a two-stage (seeds, then episodes) bootstrap
interval, which carries the seed-to-seed variation that the pooled Wilson interval leaves out; the
paired differences are then bootstrapped the same way. Every cell evaluates its last checkpoint,
never the best of several evaluations. Where the cells of one task and demo count trained on
different recordings of the same demo seeds (their content fingerprints differ), the report names
them under "Demo recordings". Writes ``report.md``, ``report.json`` and ``success.png``
into the results directory; where a task has cells at more than one budget, also
``success_vs_steps.png``, and where cells carry their training's loss curve, ``train_loss.png``.
"""

from __future__ import annotations

import json
import logging
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from .stats import (
    bootstrap_mean_interval,
    cluster_bootstrap_mean_interval,
    paired_difference,
    paired_ratio_of_means,
    wilson_interval,
)

logger = logging.getLogger(__name__)

REFERENCE = "trajfm"


@dataclass
class ReportConfig:
    # Where the report is written; its cell JSONs (if any) are part of it.
    results_dir: Path = Path("docs/results/smoke")
    # More results dirs whose cells join the report, e.g. the same grid run at other training
    # budgets (``--steps``): rows are kept apart by their training steps.
    include: list[Path] = field(default_factory=list)
    plot: bool = True
    # Also write the table between ``<!-- trajfm-benchmark:experiments -->`` and
    # ``<!-- /trajfm-benchmark:experiments -->`` in this file (the README's headline table).
    readme: Path | None = None


README_SECTION = "experiments"


def load_cells(results_dir: Path) -> list[dict]:
    """The cell results (``<cell>.json``) in ``results_dir``. Other JSON files there (the report's own,
    a recording's column fingerprints, notes) are left out with a log line; a cell file missing what
    every cell has is an error naming it."""
    cells = []
    for path in sorted(Path(results_dir).glob("*.json")):
        if path.name == "report.json":
            continue
        try:
            cell = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: not readable as JSON ({err})") from err
        if not isinstance(cell, dict) or "cell" not in cell:
            logger.info("%s: not a cell result (no 'cell' field), left out of the report", path)
            continue
        missing = [k for k in ("grid", "episodes") if k not in cell]
        if missing or not isinstance(cell["cell"], dict) or not {"task", "method", "seed"} <= cell["cell"].keys():
            raise ValueError(f"{path}: a cell result without {missing or ['cell.task/method/seed']}; move it away or rerun the cell")
        cell["_path"] = str(path)
        cells.append(cell)
    return cells


RECORDING_COLUMNS_FILE = "demos_columns.json"


def load_recording_columns(results_dir: Path) -> dict[str, dict]:
    """Column fingerprints of recordings, from ``demos_columns.json`` in ``results_dir`` (written
    where a recording was made again, or before its cells carried them: ``{"data_fingerprint":
    {"demos_rgbd": ..., "fingerprint_of": "table content", "demos_rgbd_columns": {...}}, ...}``),
    keyed by the recording's table fingerprint; empty if there is none. A recording's columns
    follow from its table content, so they stand for every cell with that fingerprint."""
    path = Path(results_dir) / RECORDING_COLUMNS_FILE
    if not path.exists():
        return {}
    try:
        fp = json.loads(path.read_text()).get("data_fingerprint") or {}
    except (OSError, json.JSONDecodeError, AttributeError) as err:
        raise ValueError(f"{path}: not a recording's column file ({err})") from err
    if fp.get("fingerprint_of") != "table content" or not fp.get("demos_rgbd") or not fp.get("demos_rgbd_columns"):
        raise ValueError(f"{path}: no data_fingerprint with demos_rgbd, fingerprint_of='table content' and demos_rgbd_columns")
    return {fp["demos_rgbd"]: fp["demos_rgbd_columns"]}


def _demos(cell: dict) -> tuple[int, int]:
    """(number of demos, demo seed) the cell trained on: cells on other demos are other data.
    0 demos: a cell written before the harness recorded them (shown as "?")."""
    return int(cell["grid"].get("num_demos", 0)), int(cell["grid"].get("demo_seed", 0))


def _key(cell: dict) -> tuple[str, str, int, int, tuple[int, int]]:
    """(task, method, steps trained when evaluated, steps of the run, demos): an intermediate checkpoint
    (``--eval_checkpoints``) is a row of its own, apart from a run of that length, and so is a cell
    trained on another set of demos (``--num_demos``, ``--demo_seed``)."""
    run_steps = int(cell["grid"]["steps"])
    steps = int(cell["cell"].get("checkpoint") or run_steps)
    return cell["cell"]["task"], cell["cell"]["method"], steps, run_steps, _demos(cell)


def _steps_label(row: dict) -> str:
    steps, run = row["train_steps"], row["run_steps"]
    return str(steps) if run == steps else f"{steps} of {run}"


def _demos_label(row: dict) -> str:
    count = str(row["num_demos"]) if row["num_demos"] else "?"
    return count + (f" (demo seed {row['demo_seed']})" if row["demo_seed"] else "")


def _budget_label(row: dict, demos: bool) -> str:
    """The row's steps, with its demos where the report has several sets of demos."""
    return _steps_label(row) + (f", {_demos_label(row)} demos" if demos else "")


def _several_demo_sets(rows: list[dict]) -> bool:
    return len({(r["num_demos"], r["demo_seed"]) for r in rows}) > 1


def _recording(cell: dict) -> str:
    """The demos a cell trained on, as their rgbd fingerprint (content or, before 2026-12-17,
    bytes): two cells of one training seed on different recordings are different trainings."""
    return str((cell.get("data_fingerprint") or {}).get("demos_rgbd") or "?")


def _replicate_labels(members: list[dict]) -> list[str]:
    """A label per cell of a row naming its training: the training seed, and where the row has
    that seed on several recordings of the demos (e.g. re-recorded on another CPU), the seed with
    the recording's first 8 characters, ``"0 (demos 33ca8324)"``."""
    recordings: dict[int, set[str]] = defaultdict(set)
    for c in members:
        recordings[c["cell"]["seed"]].add(_recording(c))
    return [str(c["cell"]["seed"]) if len(recordings[c["cell"]["seed"]]) == 1
            else f"{c['cell']['seed']} (demos {_recording(c)[:8]})" for c in members]  # fmt: skip


def _per_training(
    episodes: list[tuple[str, dict]], labels: list[str], key: str
) -> tuple[dict[str, float], list[float] | None]:
    """Percent of episodes with ``key`` (``success``, ``s1_success``) per training label, in the
    order of ``labels``, and where there are several trainings the two-stage (trainings, then
    their episodes) bootstrap interval of the mean, in percent; None for one training."""
    by_label: dict[str, list[float]] = {label: [] for label in labels}
    for label, e in episodes:
        by_label[label].append(float(e[key]))
    by_label = {label: v for label, v in by_label.items() if v}
    pct = {label: 100 * sum(v) / len(v) for label, v in by_label.items()}
    if len(by_label) < 2:
        return pct, None
    low, high = cluster_bootstrap_mean_interval(list(by_label.values()))
    return pct, [100 * low, 100 * high]


def summarise(cells: list[dict], recording_columns: dict[str, dict] | None = None) -> dict:
    """The report's rows, pairs of methods, budget pairs and demo recordings over ``cells``;
    ``recording_columns`` (:func:`load_recording_columns`) supplies column fingerprints for
    recordings whose cells carry none."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    seen: dict[tuple, str] = {}
    for cell in cells:
        ident = (*_key(cell), cell["cell"]["seed"], _recording(cell))
        if ident in seen:  # the same training evaluated twice would count its episodes twice
            raise ValueError(
                f"two results for task={ident[0]} method={ident[1]} steps={ident[2]}"
                f"{'' if ident[2] == ident[3] else f' (of {ident[3]})'} seed={ident[5]} demos={ident[4][0]} "
                f"(recording {ident[6]}): {seen[ident]} and {cell.get('_path', '?')}; keep one of them out of the report"
            )
        seen[ident] = cell.get("_path", "?")
        groups[_key(cell)].append(cell)
    rows = {}
    for (task, method, steps, run_steps, demos), members in sorted(groups.items()):
        members = sorted(members, key=lambda c: (c["cell"]["seed"], _recording(c)))
        labels = _replicate_labels(members)
        episodes = [(label, e) for label, c in zip(labels, members) for e in c["episodes"]]
        n = len(episodes)
        k = sum(e["success"] for _, e in episodes)
        low, high = wilson_interval(k, n)
        rewards = [e["sum_reward"] for _, e in episodes]
        r_low, r_high = bootstrap_mean_interval(rewards)
        row = {
            "task": task, "method": method, "training_seeds": [c["cell"]["seed"] for c in members],
            "trainings": labels,
            "episodes": n, "successes": k, "success_pct": 100 * k / n,
            "success_ci_pct": [100 * low, 100 * high],
            "reward_mean": sum(rewards) / n, "reward_ci": [r_low, r_high],
            "distinct_eval_seeds": len({e["seed"] for _, e in episodes}),
            "train_steps": steps,
            "run_steps": run_steps,  # > train_steps: an intermediate checkpoint of a longer run
            "num_demos": demos[0], "demo_seed": demos[1],
            "train_s": [c["wall_clock_s"].get("train_s") for c in members],
            "train_curves": {label: c["train_curve"] for label, c in zip(labels, members) if c.get("train_curve")},
        }  # fmt: skip
        row["success_pct_by_seed"], ci = _per_training(episodes, labels, "success")
        row["episodes_by_seed"] = dict(Counter(label for label, _ in episodes))  # in the trainings' order
        if ci:
            row["success_ci_seeds_pct"] = ci
        if all("s1_success" in e for _, e in episodes):
            s1 = sum(e["s1_success"] for _, e in episodes)
            s1_low, s1_high = wilson_interval(s1, n)
            row.update(s1_pct=100 * s1 / n, s1_ci_pct=[100 * s1_low, 100 * s1_high])
            row["s1_pct_by_seed"], ci = _per_training(episodes, labels, "s1_success")
            if ci:
                row["s1_ci_seeds_pct"] = ci
        if all("progress" in e for _, e in episodes):  # FR3 cells since the env's graded reward
            progress = [e["progress"] for _, e in episodes]
            row.update(progress_mean=sum(progress) / n, progress_ci=list(bootstrap_mean_interval(progress)))
        row["_by_episode"] = {(label, e["seed"]): e for label, e in episodes}
        row["_trainings"] = {label: (c["cell"]["seed"], _recording(c), (c.get("machine") or {}).get("processor"))
                             for label, c in zip(labels, members)}  # fmt: skip
        rows[(task, method, steps, run_steps, demos)] = row
    pairs = []
    for (task, steps, run_steps, demos), members in _by_budget(rows).items():
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                compared = _compare(a, b)
                if not compared:
                    continue
                pairs.append({"task": task, "train_steps": steps, "run_steps": run_steps,
                              "num_demos": demos[0], "demo_seed": demos[1],
                              "a": a["method"], "b": b["method"], **compared})  # fmt: skip
                if a["method"] == REFERENCE:  # the main table's trajfm columns
                    b.update({f"trajfm_{name}": value for name, value in compared.items()})
    budget_pairs = []
    for (task, method), members in _by_method(rows).items():
        for i, b in enumerate(members):
            for a in members[i + 1:]:
                if (a["num_demos"], a["demo_seed"], a["train_steps"]) == (b["num_demos"], b["demo_seed"], b["train_steps"]):
                    continue  # a run of N steps and step N of a longer run: neither is the larger budget
                compared = _compare(a, b)
                if compared:
                    budget_pairs.append({"task": task, "method": method, "a": _budget(a), "b": _budget(b), **compared})
    for row in rows.values():
        del row["_by_episode"], row["_trainings"]
    return {"rows": list(rows.values()), "pairs": pairs, "budget_pairs": budget_pairs,
            "demo_recordings": demo_recordings(cells, recording_columns),
            "superseded": superseded_cells(cells)}  # fmt: skip


def _cpu_name(record: dict) -> str | None:
    """A cell's (or superseded cell's) CPU: its model (``machine.cpu_id``), else its processor name."""
    machine = record.get("machine") or {}
    return machine.get("cpu_id") or machine.get("processor")


def superseded_cells(cells: list[dict]) -> list[dict]:
    """The cells that replaced an older result of theirs (the harness's ``--grow_supersede=true``:
    trained anew where the old training could not give more episodes), each with the old result
    (kept under ``superseded/``) and the successes of both on the evaluation seeds they share, so
    that no result is replaced unseen."""
    out = []
    for cell in cells:
        old = cell.get("supersedes")
        if not old:
            continue
        episodes = cell["episodes"]
        shared = set(old.get("seeds") or []) & {e["seed"] for e in episodes}
        out.append({"cell": cell["cell"].get("name") or Path(cell.get("_path", "?")).stem,
                    "source": str(Path(cell.get("_path", ".")).parent), "file": old.get("file"), "why": old.get("why"),
                    "now": [sum(bool(e["success"]) for e in episodes), len(episodes)],
                    "now_on_shared_seeds": sum(bool(e["success"]) for e in episodes if e["seed"] in shared),
                    "then": [old.get("successes"), old.get("episodes")], "shared_seeds": len(shared),
                    "now_git_commit": cell.get("git_commit"), "then_git_commit": old.get("git_commit"),
                    "now_cpu": _cpu_name(cell), "then_cpu": _cpu_name(old)})  # fmt: skip
    return sorted(out, key=lambda r: (r["source"], r["cell"]))


def format_superseded_markdown(summary: dict) -> str:
    """A line per superseded cell: its result now and the one it replaced (empty if none)."""
    lines = []
    for r in summary.get("superseded", []):
        lines.append(f"- `{r['cell']}` ({r['source']}): now {r['now'][0]}/{r['now'][1]} (run at "
                     f"{(r['now_git_commit'] or '?')[:7]} on {r['now_cpu'] or '?'}); it replaced {r['then'][0]}/{r['then'][1]} "
                     f"(run at {(r['then_git_commit'] or '?')[:7]} on {r['then_cpu'] or '?'}; kept as `{r['file']}`), "
                     f"because {r['why']}. On the {r['shared_seeds']} evaluation seeds both have: "
                     f"{r['now_on_shared_seeds']} against {r['then'][0]} successes.")  # fmt: skip
    return "\n".join(lines)


def demo_recordings(cells: list[dict], recording_columns: dict[str, dict] | None = None) -> list[dict]:
    """The (task, demos) whose cells trained on more than one recording of the same demo seeds:
    their demos' frame tables differ in content (``data_fingerprint["demos_rgbd"]``; e.g. recorded
    on CPUs that round differently), so the report's pairs across them compare the same seeds, not
    the same data. One entry per such (task, demos), each recording with its fingerprint, the
    fingerprints of the clouds built from it (several for several point counts), cells and CPUs.
    Also one entry per (task, demos) where one recording's clouds were built more than once at
    one point count with other content (e.g. colour from the RGB videos decoded by another
    libavcodec): the recording's ``cloud_builds`` then lists, per such point count, each build's
    cloud fingerprint and cells, and the cloud channels that differ between the builds that
    record them (``demos_pointclouds_channels``, cells from 2026-12-24 on; None with fewer than
    two). Cells from before the content fingerprint (bytes hashed, which differ between any two
    recordings) are left out of the check. A recording's column fingerprints come from its cells,
    else from ``recording_columns`` (by table fingerprint)."""
    groups: dict[tuple, dict[tuple, dict]] = defaultdict(dict)
    for cell in cells:
        fp = cell.get("data_fingerprint") or {}
        if fp.get("fingerprint_of") != "table content":
            continue
        key = (cell["cell"]["task"], *_demos(cell))
        recording = groups[key].setdefault(
            fp["demos_rgbd"], {"demos_rgbd": fp["demos_rgbd"], "demos_pointclouds": set(), "cells": [], "processors": set()}
        )
        recording["demos_pointclouds"].add(fp["demos_pointclouds"])
        points = cell["grid"].get("num_points")  # unknown for a cell that did not record it: not compared
        if points is not None:
            build = recording.setdefault("_builds", {}).setdefault(int(points), {}).setdefault(
                fp["demos_pointclouds"], {"demos_pointclouds": fp["demos_pointclouds"], "cells": []})
            build["cells"].append(Path(cell.get("_path", cell["cell"].get("name", "?"))).stem)
            build["channels"] = build.get("channels") or fp.get("demos_pointclouds_channels")
        columns = fp.get("demos_rgbd_columns") or (recording_columns or {}).get(fp["demos_rgbd"])
        if columns and "columns" not in recording:
            recording["columns"] = columns
        recording["cells"].append(Path(cell.get("_path", cell["cell"].get("name", "?"))).stem)
        machine = cell.get("machine") or {}  # the CPU's family / model / flags where recorded (cells from 2026-12-20)
        recording["processors"].add(" ".join(filter(None, [machine.get("processor") or "?", machine.get("cpu_id")])))
    out = []
    for (task, num_demos, demo_seed), recordings in sorted(groups.items()):
        for r in recordings.values():
            r["cloud_builds"] = _cloud_builds(r.pop("_builds", {}))
        if len(recordings) > 1 or any(r["cloud_builds"] for r in recordings.values()):
            listed = [{**r, "demos_pointclouds": sorted(r["demos_pointclouds"]), "cells": sorted(r["cells"]),
                       "processors": sorted(r["processors"])} for r in recordings.values()]  # fmt: skip
            listed = sorted(listed, key=lambda r: (-len(r["cells"]), r["demos_rgbd"]))
            for r in listed:
                r.pop("columns", None)
            with_columns = sorted(rgbd for rgbd, r in recordings.items() if r.get("columns"))
            entry = {"task": task, "num_demos": num_demos, "demo_seed": demo_seed, "recordings": listed,
                     "differing_columns": differing_columns([recordings[rgbd]["columns"] for rgbd in with_columns])}
            if entry["differing_columns"] is not None and len(with_columns) < len(recordings):
                entry["columns_compared_between"] = with_columns  # the others predate column fingerprints
            out.append(entry)
    return out


def _cloud_builds(builds: dict[int, dict[str, dict]]) -> list[dict]:
    """Per point count with more than one cloud fingerprint (``{points: {fingerprint: build}}``
    from :func:`demo_recordings`): the builds, most cells first, and the cloud channels
    (``<column> xyz`` / ``<column> rgb``) whose sha256 differs between the builds that record
    channel fingerprints (None with fewer than two such builds)."""
    out = []
    for points, by_fp in sorted(builds.items()):
        if len(by_fp) < 2:
            continue
        listed = sorted(({"demos_pointclouds": b["demos_pointclouds"], "cells": sorted(b["cells"])} for b in by_fp.values()),
                        key=lambda b: (-len(b["cells"]), b["demos_pointclouds"]))  # fmt: skip
        channels = [b["channels"] for b in by_fp.values() if b.get("channels")]
        differing = differing_cloud_channels(channels) if len(channels) >= 2 else None
        out.append({"num_points": points, "builds": listed, "differing_channels": differing,
                    "channels_compared": len(channels)})  # fmt: skip
    return out


def differing_cloud_channels(builds: list[dict]) -> list[str]:
    """The cloud channels (``<column> xyz`` / ``<column> rgb``) whose sha256 differs between
    builds' ``demos_pointclouds_channels`` (``harness.cloud_channel_fingerprints``); a channel some
    build lacks counts as differing."""
    names = sorted(set().union(*builds))
    return [f"{name} {part}" for name in names for part in ("xyz", "rgb")
            if len({(b.get(name) or {}).get(part, {}).get("sha256") for b in builds}) > 1]  # fmt: skip


def differing_columns(recordings: list[dict | None]) -> dict[str, float | None] | None:
    """The columns whose content differs between recordings (their ``demos_rgbd_columns``), each
    with the largest difference between the recordings' per-dimension means (None for columns
    without means, e.g. depth images); None unless at least two recordings are given and each has
    column fingerprints (cells from before 2026-12-19 have none: :func:`demo_recordings` passes
    only the recordings that have them, and names them where others were left out)."""
    if len(recordings) < 2 or any(not r for r in recordings):
        return None
    out = {}
    for name in sorted(set().union(*recordings)):
        entries = [r.get(name) for r in recordings]
        if any(e is None for e in entries):
            out[name] = None  # a column some recordings lack
            continue
        if len({e["sha256"] for e in entries}) == 1:
            continue
        means = [e.get("mean") for e in entries]
        if all(m is not None and len(m) == len(means[0]) for m in means):
            out[name] = max(abs(a - b) for dims in zip(*means, strict=True) for a in dims for b in dims)
        else:
            out[name] = None
    return out


def format_recordings_markdown(summary: dict) -> str:
    """A warning per (task, demos) trained on several recordings of its demo seeds (empty if none)."""
    lines = []
    for group in summary.get("demo_recordings", []):
        demos = _demos_label(group)
        if len(group["recordings"]) > 1:
            lines.append(f"- **{group['task']}, {demos} demos: {len(group['recordings'])} recordings of the same demo seeds** "
                         "(their frame tables differ in content), so pairs across them compare the same seeds, not the same data:")  # fmt: skip
        else:
            lines.append(f"- **{group['task']}, {demos} demos: one recording whose clouds were built more than once with "
                         "other content**, so pairs across the builds compare the same frames, not the same clouds:")  # fmt: skip
        for r in group["recordings"]:
            lines.append(f"  - rgbd {r['demos_rgbd']}, clouds {', '.join(r['demos_pointclouds'])} (on {', '.join(r['processors'])}): "
                         f"{len(r['cells'])} cells ({', '.join(r['cells'])})")  # fmt: skip
            for b in r.get("cloud_builds", []):
                builds = "; ".join(f"clouds {x['demos_pointclouds']}: {len(x['cells'])} cells ({', '.join(x['cells'])})"
                                   for x in b["builds"])  # fmt: skip
                if b["differing_channels"] is not None:
                    verdict = f"channels that differ: {', '.join(b['differing_channels']) or 'none'}"
                else:
                    verdict = (f"channels not compared ({b['channels_compared']} of the builds record channel "
                               "fingerprints, cells from 2026-12-24 on)")  # fmt: skip
                lines.append(f"    - {b['num_points']} points, {len(b['builds'])} builds: {builds}; {verdict}")
        differing = group.get("differing_columns")
        if differing is not None:
            listed = ", ".join(name if gap is None else f"{name} (means up to {gap:.2g} apart)" if gap
                               else f"{name} (means equal to the 6 digits recorded)"
                               for name, gap in differing.items())  # fmt: skip
            between = group.get("columns_compared_between")
            scope = "" if not between else (f" (between the {len(between)} recordings with column fingerprints, rgbd "
                                            f"{', '.join(between)}; the others' cells predate them)")  # fmt: skip
            lines.append(f"  - columns that differ{scope}: {listed or 'none'}")
    return "\n".join(lines)


def _by_budget(rows: dict) -> dict[tuple, list[dict]]:
    """The rows of each (task, steps, run steps, demos), ``trajfm`` first, then by method name."""
    out: dict[tuple, list[dict]] = defaultdict(list)
    for (task, method, steps, run_steps, demos), row in sorted(rows.items()):
        out[(task, steps, run_steps, demos)].append(row)
    for members in out.values():
        members.sort(key=lambda r: (r["method"] != REFERENCE, r["method"]))
    return out


def _budget(row: dict) -> dict:
    return {k: row[k] for k in ("train_steps", "run_steps", "num_demos", "demo_seed")}


def _by_method(rows: dict) -> dict[tuple[str, str], list[dict]]:
    """The rows of each (task, method) from the smallest budget (demos, then steps) to the largest:
    the same method trained on more demos or for longer, compared on the episodes both have."""
    out: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for (task, method, steps, run_steps, demos), row in rows.items():
        out[(task, method)].append(row)
    for members in out.values():
        members.sort(key=lambda r: (r["num_demos"], r["demo_seed"], r["train_steps"], r["run_steps"]))
    return {k: v for k, v in sorted(out.items()) if len(v) > 1}


def match_trainings(a: dict, b: dict) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """Which trainings of row ``a`` are compared with which of row ``b``: each with the one of the
    same training seed, and where a row has that seed on several recordings of the demos, the one
    on the same recording, else on the same CPU make, else the only one left on each side. Where
    a seed still has trainings left on both sides with no unambiguous partner (e.g. one training
    on an Intel recording against two on two AMD recordings), all of them are compared as one
    group: each side's outcome on an evaluation seed is the mean over its trainings there, rather
    than dropping the episodes or picking a partner at will. Each entry is ``(a's labels, b's
    labels)``, one label each except for such a group; labels are the rows' ``trainings``."""
    out: list[tuple[tuple[str, ...], tuple[str, ...]]] = []
    seeds = {t[0] for t in a["_trainings"].values()} & {t[0] for t in b["_trainings"].values()}
    criteria = (lambda x, y: x[1] == y[1], lambda x, y: x[2] is not None and x[2] == y[2], lambda x, y: True)
    for seed in sorted(seeds):
        left_a = {la: t for la, t in a["_trainings"].items() if t[0] == seed}
        left_b = {lb: t for lb, t in b["_trainings"].items() if t[0] == seed}
        for same in criteria:
            paired: dict[str, str] = {}
            for la in sorted(left_a):  # pair la only where neither side has a second candidate
                partners = [lb for lb in left_b if same(left_a[la], left_b[lb])]
                if len(partners) == 1 and [o for o in left_a if same(left_a[o], left_b[partners[0]])] == [la]:
                    paired[la] = partners[0]
            out += [((la,), (lb,)) for la, lb in paired.items()]
            left_a = {la: t for la, t in left_a.items() if la not in paired}
            left_b = {lb: t for lb, t in left_b.items() if lb not in paired.values()}
        if left_a and left_b:
            out.append((tuple(sorted(left_a)), tuple(sorted(left_b))))
    return sorted(out)


def _group_outcomes(row: dict, labels: tuple[str, ...], outcome: str) -> dict[int, float]:
    """``outcome`` per evaluation seed, the mean over the trainings ``labels`` that have the seed."""
    values: dict[int, list[float]] = defaultdict(list)
    for (label, ev), e in row["_by_episode"].items():
        if label in labels:
            values[ev].append(float(e[outcome]))
    return {ev: sum(v) / len(v) for ev, v in values.items()}


def _compare(a: dict, b: dict) -> dict:
    """``a`` against ``b`` on the (training seed, evaluation seed) episodes both have, clustered
    by training (matched by :func:`match_trainings`, a group of them one cluster): success difference (and S1,
    progress where both have them) in points, and the ratio of mean rewards (``a / b``; the
    comparison item 4 of the protocol asks for, since MetaWorld v3's reward scale is not the
    paper's v2 one). Empty if they share no episode."""
    match = match_trainings(a, b)
    out = _compare_groups(a, b, match)
    if not out:
        return {}
    if any(len(ga) > 1 or len(gb) > 1 or a["_trainings"][ga[0]][1] != b["_trainings"][gb[0]][1] for ga, gb in match):
        out["trainings_paired"] = {" + ".join(ga): " + ".join(gb) for ga, gb in match}
    if len(match) > 1:  # each matched training (or group) alone: the per-seed numbers the pooled ones hide
        out["by_training"] = [{"a": " + ".join(ga), "b": " + ".join(gb), **compared}
                              for ga, gb in match if (compared := _compare_groups(a, b, [(ga, gb)]))]  # fmt: skip
    return out


def _compare_groups(a: dict, b: dict, match: list[tuple[tuple[str, ...], tuple[str, ...]]]) -> dict:
    """:func:`_compare`'s numbers on the episodes of the matched trainings ``match`` only (one entry:
    that training pair alone, an ordinary paired bootstrap over its evaluation seeds)."""

    def per_pair(row: dict, side: int, outcome: str) -> dict:
        return {(" + ".join(group[0]), ev): v for group in match
                for ev, v in _group_outcomes(row, group[side], outcome).items()}  # fmt: skip

    if not set(per_pair(a, 0, "success")) & set(per_pair(b, 1, "success")):
        return {}
    outcomes = {"success": "minus_this_success_pct"}
    if "s1_pct" in a and "s1_pct" in b:
        outcomes["s1_success"] = "minus_this_s1_pct"
    if "progress_mean" in a and "progress_mean" in b:
        outcomes["progress"] = "minus_this_progress_pct"  # in points of progress, x 100
    out = {}
    for outcome, name in outcomes.items():
        d = paired_difference(per_pair(a, 0, outcome), per_pair(b, 1, outcome), cluster=lambda key: key[0])
        out[name] = {k: (v if k.startswith("n_") else 100 * v) for k, v in d.items()}
    rewards = per_pair(a, 0, "sum_reward"), per_pair(b, 1, "sum_reward")
    ratio = paired_ratio_of_means(*rewards, cluster=lambda key: key[0])
    if ratio is not None:
        out["over_this_reward_ratio"] = ratio
    return out


def _diff(d: dict | None) -> str:
    if not d:
        return ""
    seeds = f", {d['n_clusters']} seeds" if d.get("n_clusters", 1) > 1 else ""
    return f"{d['mean']:+.0f} [{d['low']:+.0f}, {d['high']:+.0f}] ({d['n_pairs']} pairs{seeds})"


def _ratio(d: dict | None) -> str:
    return f"{d['ratio']:.2f} [{d['low']:.2f}, {d['high']:.2f}]" if d else ""


def format_pairs_markdown(summary: dict) -> str:
    """Every pair of methods at the same task and budget on the episodes both have (the main
    table compares each method with trajfm only): ``a - b`` in success points (and S1, progress
    where both have them) and the reward ratio ``a / b``. Empty where no two methods share episodes."""
    pairs = summary.get("pairs", [])
    if not pairs:
        return ""
    demos = _several_demo_sets(summary["rows"])
    return _pairs_table(pairs, ["task", "train steps" + (", demos" if demos else ""), "a", "b"],
                        lambda p: [p["task"], _budget_label(p, demos), p["a"], p["b"]])  # fmt: skip


def format_pairs_by_training_markdown(summary: dict) -> str:
    """The pairs of :func:`format_pairs_markdown` that span several training seeds, one line per
    matched training (``a``'s training / ``b``'s where their labels differ): each seed's own paired
    difference and reward ratio, over that seed's shared evaluation episodes only. Empty where no
    pair spans two trainings."""
    pairs = [p for p in summary.get("pairs", []) if p.get("by_training")]
    if not pairs:
        return ""
    demos = _several_demo_sets(summary["rows"])
    lines = [{**t, "_pair": p} for p in pairs for t in p["by_training"]]
    return _pairs_table(lines, ["task", "train steps" + (", demos" if demos else ""), "a", "b", "training"],
                        lambda t: [t["_pair"]["task"], _budget_label(t["_pair"], demos), t["_pair"]["a"],
                                   t["_pair"]["b"], t["a"] if t["a"] == t["b"] else f"{t['a']} / {t['b']}"])  # fmt: skip


def format_budget_pairs_markdown(summary: dict) -> str:
    """Each method against itself at another budget (more demos, more steps, or a later checkpoint
    of one run) on the (training seed, evaluation seed) episodes both have: ``a - b`` with ``a`` the
    larger budget. Empty where no method has two budgets that share episodes."""
    pairs = summary.get("budget_pairs", [])
    if not pairs:
        return ""
    demos = _several_demo_sets(summary["rows"])
    return _pairs_table(pairs, ["task", "method", "a: budget", "b: budget"],
                        lambda p: [p["task"], p["method"], _budget_label(p["a"], demos), _budget_label(p["b"], demos)])  # fmt: skip


def _pairs_table(pairs: list[dict], head: list[str], first_cols) -> str:
    phases = any("minus_this_s1_pct" in p for p in pairs)
    graded = any("minus_this_progress_pct" in p for p in pairs)
    head = [*head, "a - b, success points [95%]"]
    head += ["a - b, S1 points [95%]"] if phases else []
    head += ["a - b, progress points [95%]"] if graded else []
    head += ["a / b, reward [95%]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in pairs:
        cols = [*first_cols(p), _diff(p.get("minus_this_success_pct"))]
        if phases:
            cols.append(_diff(p.get("minus_this_s1_pct")))
        if graded:
            cols.append(_diff(p.get("minus_this_progress_pct")))
        cols.append(_ratio(p.get("over_this_reward_ratio")))
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)


def _seeds_label(row: dict) -> str:
    """How many training seeds, and how many trainings where a seed ran on several recordings."""
    seeds, trainings = len(set(row["training_seeds"])), len(row["training_seeds"])
    return str(seeds) if seeds == trainings else f"{seeds} ({trainings} trainings)"


def _episodes_label(row: dict) -> str:
    """The row's episodes; where its trainings were evaluated on different numbers of episodes
    (cells grown from 20 to 50), each training's count follows, in the per-seed column's order."""
    counts = list((row.get("episodes_by_seed") or {}).values())
    if len(set(counts)) > 1:
        return f"{row['episodes']} ({', '.join(map(str, counts))})"
    return str(row["episodes"])


def _per_seed(by_seed: dict[str, float] | None, ci: list[float] | None) -> str:
    """A row's per-training percentages in the order of its trainings, then the interval over
    seeds and episodes after a semicolon (so that it cannot be read as the last training's). Where
    a seed ran on several recordings every value names its training, ``"50 (seed 0, demos
    aaaaaaaa), 25 (seed 1)"``; otherwise the values are the seeds' in order, ``"50, 25"``."""
    if not by_seed:
        return ""
    named = not all(label.isdigit() for label in by_seed)
    values = ", ".join(f"{v:.0f} (seed {label.replace(' (', ', ').removesuffix(')')})" if named else f"{v:.0f}"
                       for label, v in by_seed.items())  # fmt: skip
    return values + (f"; [{ci[0]:.0f}, {ci[1]:.0f}]" if ci else "")


def format_markdown(summary: dict) -> str:
    """The report's table. The per-seed columns (success, and S1 where a task has phases) appear
    when some row has several training seeds, the demos column when rows trained on different sets
    of demos, the S1 columns when some task has phases, the progress columns when some row has
    graded progress (FR3: the episode's best, 0-1; shown x 100)."""
    rows = summary["rows"]
    demos = _several_demo_sets(rows)
    seeds = any(len(r["training_seeds"]) > 1 for r in rows)
    phases = any("s1_pct" in r for r in rows)
    graded = any("progress_mean" in r for r in rows)
    head = ["task", "method", "train steps", *(["demos"] if demos else []), "train min", "seeds", "episodes",
            "success % [95% Wilson]"]  # fmt: skip
    head += ["success % per seed [95% seeds + episodes bootstrap]"] if seeds else []
    head += ["S1 % [95%]"] if phases else []
    head += ["S1 % per seed [95% seeds + episodes bootstrap]"] if phases and seeds else []
    head += ["progress x 100 [95% bootstrap]"] if graded else []
    head += ["reward [95% bootstrap]", "trajfm - this, success points [95%]", "trajfm / this, reward [95%]"]
    head += ["trajfm - this, S1 points [95%]"] if phases else []
    head += ["trajfm - this, progress points [95%]"] if graded else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        minutes = ", ".join("?" if t is None else f"{t / 60:.1f}" for t in r["train_s"])
        cols = [r["task"], r["method"], _steps_label(r), *([_demos_label(r)] if demos else []), minutes,
                _seeds_label(r), _episodes_label(r),
                f"{r['success_pct']:.0f} [{r['success_ci_pct'][0]:.0f}, {r['success_ci_pct'][1]:.0f}]"]  # fmt: skip
        if seeds:
            cols.append(_per_seed(r.get("success_pct_by_seed"), r.get("success_ci_seeds_pct")))
        if phases:
            cols.append(f"{r['s1_pct']:.0f} [{r['s1_ci_pct'][0]:.0f}, {r['s1_ci_pct'][1]:.0f}]" if "s1_pct" in r else "")
            if seeds:
                cols.append(_per_seed(r.get("s1_pct_by_seed"), r.get("s1_ci_seeds_pct")))
        if graded:
            pm, pci = r.get("progress_mean"), r.get("progress_ci")
            cols.append(f"{100 * pm:.1f} [{100 * pci[0]:.1f}, {100 * pci[1]:.1f}]" if pm is not None else "")
        cols += [f"{r['reward_mean']:.1f} [{r['reward_ci'][0]:.1f}, {r['reward_ci'][1]:.1f}]",
                 _diff(r.get("trajfm_minus_this_success_pct")), _ratio(r.get("trajfm_over_this_reward_ratio"))]  # fmt: skip
        if phases:
            cols.append(_diff(r.get("trajfm_minus_this_s1_pct")))
        if graded:
            cols.append(_diff(r.get("trajfm_minus_this_progress_pct")))
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # legends placed outside the axes stay in the image
    plt.close(fig)
    return path


def _wilson_yerr(rows: list[dict], key: str = "success") -> list[list[float]]:
    """matplotlib's asymmetric error bars (below, above) of each row's Wilson interval of
    ``key`` (``success`` or ``s1``)."""
    pct, ci = f"{key}_pct", f"{key}_ci_pct"
    return [[r[pct] - r[ci][0] for r in rows], [r[ci][1] - r[pct] for r in rows]]


def _panels(rows: list[dict], tasks: list[str]) -> list[tuple[str, str]]:
    """(task, outcome) panels: overall success for every task, and S1 next to it for a task with
    phases (where overall success alone may be 0 for every method)."""
    panels = []
    for task in tasks:
        panels.append((task, "success"))
        if all("s1_pct" in r for r in rows if r["task"] == task):
            panels.append((task, "s1"))
    return panels


_OUTCOME_LABEL = {"success": "success", "s1": "S1 (first phase)"}


def plot_success(summary: dict, path: Path) -> Path:
    plt = _pyplot()

    rows = summary["rows"]
    panels = _panels(rows, sorted({r["task"] for r in rows}))
    fig, axes = plt.subplots(1, len(panels), figsize=(max(4, 3.5 * len(panels)), 3.5), squeeze=False)
    for ax, (task, outcome) in zip(axes[0], panels, strict=True):
        mine = [r for r in rows if r["task"] == task]
        demos = _several_demo_sets(mine)
        budgets = len({(r["train_steps"], r["run_steps"], r["num_demos"], r["demo_seed"]) for r in mine}) > 1
        x = range(len(mine))
        values = [r[f"{outcome}_pct"] for r in mine]
        ax.bar(x, values, yerr=_wilson_yerr(mine, outcome), capsize=3, color="tab:blue" if outcome == "success" else "tab:green")
        labels = [f"{r['method']} @{_budget_label(r, demos)}" if budgets else r["method"] for r in mine]
        ax.set_xticks(list(x), labels, rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(task if outcome == "success" else f"{task}: {_OUTCOME_LABEL[outcome]}", fontsize=9)
        ax.set_ylabel(f"{'S1' if outcome == 's1' else 'success'} % (Wilson 95%)")
    return _save(fig, path)


def _methods_and_colors(rows: list[dict]) -> dict[str, str]:
    methods = sorted({r["method"] for r in rows}, key=lambda m: (m != REFERENCE, m))
    return {m: f"C{i % 10}" for i, m in enumerate(methods)}


def _step_series(rows: list[dict], method: str) -> list[tuple[str, list[dict], bool]]:
    """A method's lines, per set of demos (a line never joins cells trained on other demos): its
    runs' last checkpoints across budgets, and for each run with intermediate checkpoints those plus
    its last one (label, rows by steps, is a checkpoint curve)."""
    demos = _several_demo_sets(rows)
    lines = []
    for demo_set in sorted({(r["num_demos"], r["demo_seed"]) for r in rows if r["method"] == method}):
        mine = [r for r in rows if r["method"] == method and (r["num_demos"], r["demo_seed"]) == demo_set]
        name = f"{method}, {_demos_label(mine[0])} demos" if demos else method
        finals = sorted((r for r in mine if r["run_steps"] == r["train_steps"]), key=lambda r: r["train_steps"])
        if finals:
            lines.append((name, finals, False))
        for run_steps in sorted({r["run_steps"] for r in mine if r["run_steps"] != r["train_steps"]}):
            curve = sorted((r for r in mine if r["run_steps"] == run_steps), key=lambda r: r["train_steps"])
            lines.append((f"{name}, checkpoints of one {run_steps}-step run", curve, True))
    return lines


def plot_success_vs_steps(summary: dict, path: Path) -> Path | None:
    """Success (Wilson 95%) against training steps for the tasks that have cells at more than one
    step count (and S1 in a panel of its own where the task has phases): per method, a solid line
    through the last checkpoints of runs of each length, and a dashed one through the evaluated
    checkpoints of one run (``--eval_checkpoints``). None (and no file) when no task has."""
    plt = _pyplot()

    rows = summary["rows"]
    tasks = sorted(t for t in {r["task"] for r in rows} if len({r["train_steps"] for r in rows if r["task"] == t}) > 1)
    if not tasks:
        return None
    panels = _panels(rows, tasks)
    colors = _methods_and_colors(rows)
    fig, axes = plt.subplots(1, len(panels), figsize=(max(4.5, 4.5 * len(panels)), 3.6), squeeze=False)
    for ax, (task, outcome) in zip(axes[0], panels, strict=True):
        mine = [r for r in rows if r["task"] == task]
        demo_sets = sorted({(r["num_demos"], r["demo_seed"]) for r in mine})  # one marker each
        for i, (method, color) in enumerate(colors.items()):
            for label, line, is_curve in _step_series(mine, method):
                x = [r["train_steps"] * (1 + 0.02 * (i - 1)) for r in line]  # small offsets: bars stay readable
                y = [r[f"{outcome}_pct"] for r in line]
                marker = "os^Dv"[demo_sets.index((line[0]["num_demos"], line[0]["demo_seed"])) % 5]
                ax.errorbar(x, y, yerr=_wilson_yerr(line, outcome), marker=marker, capsize=3, color=color,
                            linestyle="--" if is_curve else "-", label=label)  # fmt: skip
        ax.set_xscale("log")
        steps = sorted({r["train_steps"] for r in mine})
        ax.set_xticks(steps, [str(s) for s in steps])
        ax.set_xticks([], minor=True)  # no log-scale minor labels over the budgets
        ax.set_ylim(-2, 102)
        ax.set_xlabel("training steps (solid: runs of that length; dashed: along one run)", fontsize=7)
        ax.set_ylabel(f"{'S1' if outcome == 's1' else 'success'} % (Wilson 95%)")
        ax.set_title(task if outcome == "success" else f"{task}: {_OUTCOME_LABEL[outcome]}", fontsize=9)
    legend = {}  # one legend for all panels (they draw the same lines), below them: never over a point
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.tight_layout()
    fig.legend(legend.values(), legend.keys(), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=min(3, len(legend)))  # fmt: skip
    return _save(fig, path)


def plot_training_loss(summary: dict, path: Path) -> Path | None:
    """Each cell's training loss against steps (log scale), one panel per method: the objectives
    differ, so compare a curve's shape and budgets within a panel, not levels across panels.
    None (and no file) when no cell carries a curve."""
    plt = _pyplot()

    # a sampler variant (method@solver_steps) shares its method's training, and an intermediate
    # checkpoint its run's: each training drawn once
    rows = [r for r in summary["rows"]
            if r.get("train_curves") and "@" not in r["method"] and r["run_steps"] == r["train_steps"]]  # fmt: skip
    if not rows:
        return None
    methods = list(_methods_and_colors(rows))
    demos = _several_demo_sets(rows)
    fig, axes = plt.subplots(1, len(methods), figsize=(max(4.5, 4 * len(methods)), 3.4), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        for r in sorted((r for r in rows if r["method"] == method),
                        key=lambda r: (r["task"], r["num_demos"], r["demo_seed"], r["train_steps"])):  # fmt: skip
            for seed, curve in r["train_curves"].items():
                ax.plot([c["step"] for c in curve], [c["loss"] for c in curve],
                        label=f"{r['task']} {_steps_label(r)} steps{f', {_demos_label(r)} demos' if demos else ''}, seed {seed}")  # fmt: skip
        losses = [c["loss"] for r in rows if r["method"] == method for curve in r["train_curves"].values() for c in curve]
        if min(losses, default=1.0) > 0:
            ax.set_yscale("log")
        else:  # the log rounds to 3 decimals, so a small loss reads 0.000: linear below 1e-3
            ax.set_yscale("symlog", linthresh=1e-3)
            ax.set_ylim(bottom=0)  # a loss is never negative
        ax.set_xlabel("step")
        ax.set_ylabel("training loss (logged average, 3 decimals)")
        ax.set_title(method, fontsize=9)
        ax.legend(fontsize=6)
    return _save(fig, path)


def _readme_text(readme: Path) -> str:
    text = readme.read_text()
    marker = f"<!-- trajfm-benchmark:{README_SECTION} -->"
    if marker not in text or f"<!-- /trajfm-benchmark:{README_SECTION} -->" not in text:
        raise ValueError(f"--readme={readme}: no {marker} ... <!-- /trajfm-benchmark:{README_SECTION} --> section to fill")
    return text


def write_readme_table(readme: Path, markdown: str, sources: list[str]) -> None:
    """Put the report's table into ``readme`` between the experiments markers (which must exist:
    nothing else in the file changes)."""
    from ..scripts.benchmark_report import replace_sections

    text = _readme_text(readme)
    names = ", ".join(f"`{s}`" for s in sources)
    body = f"{markdown}\n\n(`lerobot-trajfm-experiment-report`, from the cells in {names}.)"
    readme.write_text(replace_sections(text, {README_SECTION: body}))


def run(cfg: ReportConfig) -> dict:
    if cfg.readme is not None:
        _readme_text(Path(cfg.readme))  # fail before writing anything
    cells = load_cells(cfg.results_dir)
    columns = load_recording_columns(cfg.results_dir)
    for extra in cfg.include:
        if not Path(extra).is_dir():
            raise FileNotFoundError(f"--include: no results directory {extra}")
        cells += load_cells(extra)
        columns.update(load_recording_columns(extra))
    if not cells:
        raise FileNotFoundError(f"no cell results (*.json) in {[cfg.results_dir, *cfg.include]}")
    summary = summarise(cells, columns)
    summary["sources"] = sorted({str(Path(c["_path"]).parent) for c in cells})
    markdown = format_markdown(summary)
    out = Path(cfg.results_dir)
    out.mkdir(parents=True, exist_ok=True)
    pairs = format_pairs_markdown(summary)
    text = markdown + "\n"
    if pairs:
        text += ("\n## Every pair of methods\n\nOn the (training seed, evaluation seed) episodes both have, "
                 "clustered by training seed.\n\n" + pairs + "\n")  # fmt: skip
    by_training = format_pairs_by_training_markdown(summary)
    if by_training:
        text += ("\n## Every pair of methods, per training seed\n\nThe pairs above that span several trainings, "
                 "each training against its partner alone, on that training's shared evaluation seeds (an "
                 "ordinary paired bootstrap over them; `a / b` where the partners' labels differ).\n\n"
                 + by_training + "\n")  # fmt: skip
    recordings = format_recordings_markdown(summary)
    if recordings:
        text += "\n## Demo recordings\n\n" + recordings + "\n"
    superseded = format_superseded_markdown(summary)
    if superseded:
        text += ("\n## Superseded cells\n\nCells trained anew because their old training could not give the "
                 "episodes asked for (`--grow_supersede=true`); only the new training counts above.\n\n"
                 + superseded + "\n")  # fmt: skip
    budget_pairs = format_budget_pairs_markdown(summary)
    if budget_pairs:
        text += ("\n## Each method at two budgets\n\nThe larger budget (a) against the smaller (b), on the "
                 "(training seed, evaluation seed) episodes both have, clustered by training seed.\n\n"
                 + budget_pairs + "\n")  # fmt: skip
    (out / "report.md").write_text(text)
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    if cfg.readme is not None:
        write_readme_table(Path(cfg.readme), markdown, summary["sources"])
    if cfg.plot:
        plot_success(summary, out / "success.png")
        plot_success_vs_steps(summary, out / "success_vs_steps.png")
        plot_training_loss(summary, out / "train_loss.png")
    print(markdown)
    return summary


def main() -> None:
    run(draccus.parse(ReportConfig))


if __name__ == "__main__":
    main()
