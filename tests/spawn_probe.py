"""Runs inside a spawned DataLoader worker; deliberately imports nothing of lerobot_trajfm."""


def assert_column_cache_installed(worker_id: int) -> None:
    from lerobot.datasets.dataset_reader import DatasetReader

    if not getattr(DatasetReader, "_trajfm_column_cache_installed", False):
        raise RuntimeError("the trajfm column cache is not installed in this spawned worker")
