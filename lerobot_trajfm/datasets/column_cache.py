"""A column-wise, in-memory read path for LeRobot datasets (works around LeRobot issue #2895).

Why: LeRobot 0.6.1 gives its ``hf_dataset`` a custom transform (``hf_transform_to_torch``).
Since datasets 4.4 a dataset with a custom format has no lazy per-column path, so each
delta-timestamp query (``hf_dataset[rows][key]``) formats *every* column of its rows through
Python lists. A trajfm sample queries 2 observation steps x 3 features + 16 actions = 22 rows
on top of its own, and each formatted row carries two (N, 6) point clouds: ~44 ms of CPU per
sample here, as much as the model's own step.

What: :class:`ColumnCache` reads every fixed-shape numeric column (scalars, vectors, point
clouds) once, in bulk, into numpy arrays already converted the way ``hf_transform_to_torch``
converts them (floats -> torch's default float dtype, integers -> int64, booleans -> bool),
and :func:`install` makes LeRobot's ``DatasetReader`` serve rows and delta queries of those
columns from it. Columns it cannot hold (images, strings, ragged lists) and video frames go
through LeRobot's own code, unchanged. Items are identical to LeRobot's (a test compares them
for every index, dtypes included).

Which datasets: by default the ones this plugin writes (any ``observation.point_cloud.*``
feature), so no other dataset is read differently; ``LEROBOT_TRAJFM_COLUMN_CACHE=all`` uses it
for every dataset, ``=off`` disables it. A dataset whose cacheable columns exceed
``LEROBOT_TRAJFM_COLUMN_CACHE_MAX_MB`` (default 4096) is read the LeRobot way. The cache is
built lazily in the process that reads (each DataLoader worker builds its own; ~11 MB and
~0.1 s for the main job's 894 frames x 2 x 256 x 6 clouds) and is never pickled. lerobot-train
starts its workers with "spawn", which imports nothing of this plugin by itself: every reader
therefore carries a small marker whose unpickling imports this module and installs the cache in
the worker too.
"""

from __future__ import annotations

import logging
import os

import numpy as np
import torch

logger = logging.getLogger(__name__)

ENV_MODE = "LEROBOT_TRAJFM_COLUMN_CACHE"  # auto (default) | all | off
ENV_MAX_MB = "LEROBOT_TRAJFM_COLUMN_CACHE_MAX_MB"
POINT_CLOUD_PREFIX = "observation.point_cloud."

_ORIGINAL: dict[str, object] = {}
_ATTR = "_trajfm_column_cache"


class ColumnCache:
    """Fixed-shape numeric columns of a ``datasets.Dataset`` as torch tensors, in row order.

    ``hf_dataset`` may be a filtered or shuffled view (an indices mapping); rows are read through
    it, so row ``i`` here is row ``i`` of ``hf_dataset[i]``.
    """

    def __init__(self, hf_dataset, columns: list[str] | None = None):
        names = list(hf_dataset.column_names) if columns is None else list(columns)
        self.num_rows = len(hf_dataset)
        self.columns: dict[str, torch.Tensor] = {}
        candidates = [name for name in names if _is_numeric_feature(hf_dataset.features[name])]
        if candidates and self.num_rows:
            raw = hf_dataset.with_format("numpy", columns=candidates)[:]
            for name in candidates:
                tensor = _as_transform_tensor(raw[name])
                if tensor is not None and tensor.shape[0] == self.num_rows:
                    self.columns[name] = tensor
        self.uncached = [name for name in names if name not in self.columns]

    @property
    def covers_all_columns(self) -> bool:
        return not self.uncached

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.columns.values())

    def __contains__(self, key: str) -> bool:
        return key in self.columns

    def row(self, idx: int) -> dict[str, torch.Tensor]:
        """One row, as ``hf_dataset[idx]`` gives it (0-d tensors for scalars)."""
        return {name: column[idx].clone() for name, column in self.columns.items()}

    def rows(self, key: str, indices: list[int]) -> torch.Tensor:
        """``torch.stack(hf_dataset[indices][key])``."""
        return self.columns[key][torch.as_tensor(indices, dtype=torch.long)]


def _is_numeric_feature(feature) -> bool:
    """Value / List / Sequence / ArrayND of numbers or booleans (not images, strings, dicts)."""
    import datasets

    if isinstance(feature, datasets.Value):
        return feature.dtype == "bool" or feature.dtype.startswith(("int", "uint", "float"))
    if isinstance(feature, (datasets.Array2D, datasets.Array3D, datasets.Array4D, datasets.Array5D)):
        return feature.dtype == "bool" or feature.dtype.startswith(("int", "uint", "float"))
    inner = getattr(feature, "feature", None)
    list_types = tuple(t for t in (getattr(datasets, "List", None), getattr(datasets, "Sequence", None)) if t)
    if isinstance(feature, list_types) and inner is not None:
        return _is_numeric_feature(inner)
    return False


def _as_transform_tensor(array) -> torch.Tensor | None:
    """A column as ``hf_transform_to_torch`` would make each of its values (``torch.tensor`` of
    Python numbers): floats -> default float dtype, integers -> int64, booleans -> bool."""
    if not isinstance(array, np.ndarray) or array.dtype == object:
        return None  # ragged lists or None values: leave to LeRobot
    if array.dtype == np.bool_:
        return torch.from_numpy(np.ascontiguousarray(array))
    if np.issubdtype(array.dtype, np.integer):
        return torch.from_numpy(np.ascontiguousarray(array.astype(np.int64, copy=False)))
    if np.issubdtype(array.dtype, np.floating):
        return torch.from_numpy(np.ascontiguousarray(array)).to(torch.get_default_dtype())
    return None


def _mode() -> str:
    mode = os.environ.get(ENV_MODE, "auto").strip().lower()
    if mode not in ("auto", "all", "off"):
        raise ValueError(f"{ENV_MODE} must be 'auto', 'all' or 'off', got {mode!r}")
    return mode


def _wanted(reader) -> bool:
    mode = _mode()
    if mode == "off":
        return False
    return mode == "all" or any(key.startswith(POINT_CLOUD_PREFIX) for key in reader._meta.features)


def cache_for(reader) -> ColumnCache | None:
    """The reader's cache for its current ``hf_dataset`` (built on first use), or None."""
    hf_dataset = getattr(reader, "hf_dataset", None)
    if hf_dataset is None:
        return None
    held = reader.__dict__.get(_ATTR)
    if held is not None and held[0] is hf_dataset and held[1] is not None and held[1].num_rows == len(hf_dataset):
        return held[1]
    if held is not None and held[0] is hf_dataset and held[1] is None:
        return None  # decided against caching this dataset
    cache = None
    if _wanted(reader):
        budget = float(os.environ.get(ENV_MAX_MB, "4096")) * 2**20
        try:
            estimate = hf_dataset.data.nbytes  # the Arrow table (memory-mapped), an upper bound
        except Exception:  # noqa: BLE001
            estimate = 0
        if estimate > budget:
            logger.info("trajfm column cache: dataset (%.0f MB) exceeds %s; reading it the LeRobot way", estimate / 2**20, ENV_MAX_MB)
        else:
            cache = ColumnCache(hf_dataset)
            logger.debug("trajfm column cache: %d columns, %.1f MB", len(cache.columns), cache.nbytes / 2**20)
    reader.__dict__[_ATTR] = (hf_dataset, cache)
    return cache


# ----- the DatasetReader methods it replaces (installed by `install`) -----


def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
    cache = cache_for(self)
    if cache is None:
        return _ORIGINAL["_query_hf_dataset"](self, query_indices)
    result, rest = {}, {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        if key in cache:
            relative = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
            result[key] = cache.rows(key, relative)
        else:
            rest[key] = q_idx
    if rest:
        result.update(_ORIGINAL["_query_hf_dataset"](self, rest))
    return {key: result[key] for key in query_indices if key in result}  # LeRobot's key order


def _get_query_timestamps(self, current_ts: float, query_indices: dict[str, list[int]] | None = None) -> dict:
    cache = cache_for(self)
    if cache is None or "timestamp" not in cache:
        return _ORIGINAL["_get_query_timestamps"](self, current_ts, query_indices)
    query_timestamps = {}
    for key in self._meta.video_keys:
        if query_indices is not None and key in query_indices:
            relative = query_indices[key]
            if self._absolute_to_relative_idx is not None:
                relative = [self._absolute_to_relative_idx[i] for i in relative]
            query_timestamps[key] = cache.rows("timestamp", relative).tolist()
        else:
            query_timestamps[key] = [current_ts]
    return query_timestamps


def _get_item(self, idx) -> dict:
    cache = cache_for(self)
    # Only datasets whose every column is cached and that have no videos take the short path;
    # the others keep LeRobot's get_item (whose delta queries still use the cache above).
    if cache is None or not cache.covers_all_columns or self._meta.video_keys:
        return _ORIGINAL["get_item"](self, idx)
    idx = int(idx)
    if not -cache.num_rows <= idx < cache.num_rows:
        raise IndexError(f"Index {idx} is out of range for a dataset of {cache.num_rows} frames")
    item = cache.row(idx % cache.num_rows)
    ep_idx = item["episode_index"].item()
    abs_idx = item["index"].item()
    if self.delta_indices is not None:
        query_indices, padding = self._get_query_indices(abs_idx, ep_idx)
        query_result = self._query_hf_dataset(query_indices)
        item = {**item, **padding}
        for key, val in query_result.items():
            item[key] = val
    task_idx = item["task_index"].item()
    item["task"] = self._meta.tasks.iloc[task_idx].name
    return item


class _InstallInWorker:
    """Held by every DatasetReader: unpickled in a spawned DataLoader worker, it installs the cache there."""

    def __reduce__(self):
        return (_install_and_mark, ())


def _install_and_mark() -> _InstallInWorker:
    install()
    return _InstallInWorker()


def _init(self, *args, **kwargs) -> None:
    _ORIGINAL["__init__"](self, *args, **kwargs)
    self._trajfm_install_in_worker = _InstallInWorker()


def _getstate(self) -> dict:
    state = self.__dict__.copy()
    state.pop(_ATTR, None)  # each process builds its own cache
    return state


def install() -> None:
    """Make LeRobot's ``DatasetReader`` use the column cache (idempotent; see module docstring)."""
    from lerobot.datasets import dataset_reader

    cls = dataset_reader.DatasetReader
    if getattr(cls, "_trajfm_column_cache_installed", False):
        return
    if "__getstate__" in vars(cls):
        raise RuntimeError("lerobot's DatasetReader defines __getstate__; the trajfm column cache needs updating")
    for name, replacement in (
        ("__init__", _init),
        ("__getstate__", _getstate),
        ("_query_hf_dataset", _query_hf_dataset),
        ("_get_query_timestamps", _get_query_timestamps),
        ("get_item", _get_item),
    ):
        _ORIGINAL[name] = getattr(cls, name)
        setattr(cls, name, replacement)
    cls._trajfm_column_cache_installed = True


def uninstall() -> None:
    """Restore LeRobot's own methods (tests compare both paths)."""
    from lerobot.datasets import dataset_reader

    cls = dataset_reader.DatasetReader
    if not getattr(cls, "_trajfm_column_cache_installed", False):
        return
    for name, original in _ORIGINAL.items():
        setattr(cls, name, original)
    del cls.__getstate__  # LeRobot's class has none (checked at install)
    cls._trajfm_column_cache_installed = False
