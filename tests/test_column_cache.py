"""The column cache serves exactly what LeRobot's own dataset reader serves, only faster."""

from __future__ import annotations

import pytest
import torch

import lerobot_trajfm  # noqa: F401  (installs the column cache)
from lerobot_trajfm.datasets import column_cache


def _delta_timestamps(meta, n_obs: int = 2, horizon: int = 16) -> dict:
    dt = 1.0 / meta.fps
    keys = [k for k in meta.features if k.startswith("observation.")]
    out = {k: [i * dt for i in range(1 - n_obs, 1)] for k in keys}
    out["action"] = [i * dt for i in range(1 - n_obs, horizon - n_obs + 1)]
    return out


def _items(root, indices=None, **kwargs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = LeRobotDataset("local/toy_pointcloud", root=root).meta
    ds = LeRobotDataset("local/toy_pointcloud", root=root, delta_timestamps=_delta_timestamps(meta), **kwargs)
    indices = range(len(ds)) if indices is None else indices
    return [ds[i] for i in indices]


def assert_identical(reference: list[dict], fast: list[dict]) -> None:
    assert len(reference) == len(fast)
    for i, (a, b) in enumerate(zip(reference, fast, strict=True)):
        assert list(a) == list(b), f"item {i}: keys differ"
        for key, value in a.items():
            other = b[key]
            if isinstance(value, torch.Tensor):
                assert isinstance(other, torch.Tensor), (i, key)
                assert value.dtype == other.dtype and value.shape == other.shape, (i, key, value.dtype, other.dtype)
                assert torch.equal(value, other), (i, key)
            else:
                assert value == other, (i, key)


@pytest.fixture
def lerobot_reader():
    """LeRobot's own methods for the duration of a block, then the cache again."""
    column_cache.uninstall()
    try:
        yield
    finally:
        column_cache.install()


def test_every_item_is_identical_to_lerobots_own(toy_dataset_root, lerobot_reader):
    reference = _items(toy_dataset_root)
    column_cache.install()
    fast = _items(toy_dataset_root)
    assert_identical(reference, fast)
    # the items really came through the cache (not LeRobot's path by accident)
    from lerobot.datasets.dataset_reader import DatasetReader

    assert DatasetReader.get_item is column_cache._get_item


def test_episode_subsets_map_absolute_to_relative_rows(toy_dataset_root, lerobot_reader):
    reference = _items(toy_dataset_root, episodes=[1])
    column_cache.install()
    assert_identical(reference, _items(toy_dataset_root, episodes=[1]))


def test_off_switch_and_scope(toy_dataset_root, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    ds[0]
    assert column_cache.cache_for(ds.reader) is not None  # a point-cloud dataset: cached by default
    monkeypatch.setenv(column_cache.ENV_MODE, "off")
    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    ds[0]
    assert column_cache.cache_for(ds.reader) is None
    monkeypatch.setenv(column_cache.ENV_MODE, "sometimes")
    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root)
    with pytest.raises(ValueError, match=column_cache.ENV_MODE):
        ds[0]


def test_cache_converts_like_lerobots_transform():
    """dtype rules of hf_transform_to_torch: floats -> float32, ints -> int64, bools stay bool."""
    import datasets
    import numpy as np

    from lerobot.datasets.io_utils import hf_transform_to_torch

    features = datasets.Features(
        {
            "f64": datasets.Value("float64"),
            "u8": datasets.List(datasets.Value("uint8"), length=2),
            "flag": datasets.Value("bool"),
            "grid": datasets.Array2D((2, 3), "float32"),
            "name": datasets.Value("string"),
        }
    )
    rows = {
        "f64": [0.1, 1e-9],
        "u8": [[1, 2], [3, 255]],
        "flag": [True, False],
        "grid": [np.arange(6, dtype=np.float32).reshape(2, 3)] * 2,
        "name": ["a", "b"],
    }
    hf = datasets.Dataset.from_dict(rows, features=features)
    cache = column_cache.ColumnCache(hf)
    assert cache.uncached == ["name"] and not cache.covers_all_columns
    hf.set_transform(hf_transform_to_torch)
    for i in range(2):
        expected = hf[i]
        got = cache.row(i)
        for key, tensor in got.items():
            assert tensor.dtype == expected[key].dtype and torch.equal(tensor, expected[key]), key


def test_cached_dataset_never_formats_rows_through_lerobots_path(toy_dataset_root, monkeypatch):
    calls = []
    for name in ("get_item", "_query_hf_dataset"):
        original = column_cache._ORIGINAL[name]
        monkeypatch.setitem(column_cache._ORIGINAL, name, lambda *a, _o=original, _n=name, **k: calls.append(_n) or _o(*a, **k))
    items = _items(toy_dataset_root, indices=range(0, 48, 5))
    assert len(items) == 10 and calls == []
    monkeypatch.setenv(column_cache.ENV_MODE, "off")
    _items(toy_dataset_root, indices=[0])
    assert calls == ["get_item", "_query_hf_dataset"]


def test_spawned_dataloader_workers_use_the_cache(toy_dataset_root):
    """lerobot-train starts workers with "spawn": the reader's marker installs the cache there."""
    import sys
    from pathlib import Path

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sys.path.insert(0, str(Path(__file__).parent))
    from spawn_probe import assert_column_cache_installed

    meta = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root).meta
    ds = LeRobotDataset("local/toy_pointcloud", root=toy_dataset_root, delta_timestamps=_delta_timestamps(meta))
    ds[0]  # a cache in the parent must not be pickled into the worker
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, num_workers=1, multiprocessing_context="spawn", worker_init_fn=assert_column_cache_installed
    )
    batch = next(iter(loader))
    expected = torch.utils.data.default_collate([ds[i] for i in range(4)])
    assert torch.equal(batch["observation.point_cloud.wrist"], expected["observation.point_cloud.wrist"])
    assert torch.equal(batch["action"], expected["action"])
