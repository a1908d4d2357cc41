"""Safe local I/O: load a dataset by path; write a dataset or a JSON file under a hidden name and
move it into place only when it is complete, so an interrupted writer never leaves a file or
directory that looks finished."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def write_json_atomic(path: Path, obj, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` through a hidden temporary sibling and an atomic rename:
    readers see the old file or the whole new one, never half of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps(obj, indent=indent))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_local_dataset(root: Path, repo_id: str | None = None, **kwargs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    return LeRobotDataset(repo_id or f"local/{root.name}", root=root, **kwargs)


def prepare_output_dir(output_root: Path, *, overwrite: bool, protect: tuple[Path, ...] = ()) -> Path:
    """Check the destination and return the hidden partial directory to write into."""
    output_root = Path(output_root).resolve()
    for path in protect:
        if output_root == Path(path).resolve():
            raise ValueError(f"output {output_root} is the source dataset; refusing to write into it")
    if output_root.exists() and not overwrite:
        raise FileExistsError(f"{output_root} already exists; pass --overwrite=true to replace it")
    partial = output_root.parent / f".{output_root.name}.partial-{os.getpid()}"
    if partial.exists():
        shutil.rmtree(partial)
    output_root.parent.mkdir(parents=True, exist_ok=True)
    return partial


def commit_output_dir(partial: Path, output_root: Path) -> None:
    """Move a completed dataset into place (replacing an old one only now)."""
    output_root = Path(output_root).resolve()
    if output_root.exists():
        shutil.rmtree(output_root)
    partial.rename(output_root)


@contextmanager
def atomic_dataset_dir(output_root: Path, *, overwrite: bool, protect: tuple[Path, ...] = ()) -> Iterator[Path]:
    """Write a dataset into a hidden sibling directory; move it into place only if the block
    completes, delete it if the block raises. An existing dataset is replaced only with
    ``overwrite`` and only at the very end."""
    partial = prepare_output_dir(output_root, overwrite=overwrite, protect=protect)
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    commit_output_dir(partial, output_root)
