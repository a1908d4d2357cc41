"""Attach camera calibrations to a dataset recorded through ``franka_fr3`` / ``spot``.

    lerobot-trajfm-attach-calibration --root=data/rollout_fr3 --from_dataset=data/fr3_synthetic

LeRobot's recorders (``lerobot-rollout``, ``lerobot-record``) write a robot's depth
cameras as ``observation.images.<cam>_depth`` with ``is_depth_map`` and ``depth_unit`` but
no camera calibration, so such a dataset cannot be turned into point clouds yet. This
command copies each camera's calibration from a dataset that has one (the replayed source
dataset, or any dataset of the same robot and image size) into the recorded dataset's
``meta/info.json``; afterwards ``lerobot-trajfm-build-point-clouds`` and training work on it.

Recorded datasets carry no per-frame camera pose (LeRobot 0.6 robots cannot stream a 4x4
feature), so a per-frame (``"base"``) eye-in-hand calibration is attached without its
``pose_feature``: the cloud builder and the policy's cloud step then derive the camera pose
of every frame from the state (``hand_eye`` and ``link_pose_index``).
Only ``meta/info.json`` of ``--root`` changes, replaced atomically; the source is only read.
Existing calibrations are kept unless ``--overwrite=true``.
"""

from __future__ import annotations

import copy
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import draccus

from ..datasets.io import write_json_atomic
from ..geometry.pointcloud import CameraCalibration
from .dataset_format import DEPTH, DatasetFormatError
from .embodiments import EMBODIMENTS, embodiment

logger = logging.getLogger(__name__)


@dataclass
class AttachCalibrationConfig:
    root: Path | None = None  # the recorded dataset (its meta/info.json is updated)
    from_dataset: Path | None = None  # a dataset with calibrations (read only)
    robot: str | None = None  # default: the recorded dataset's robot_type
    overwrite: bool = False  # replace calibrations already in --root


def state_derived_form(calibration: dict) -> dict:
    """A per-frame eye-in-hand calibration whose pose comes from the state, not a pose feature."""
    if calibration.get("pose_feature") is None:
        return dict(calibration)
    if calibration.get("hand_eye") is None or calibration.get("link_pose_index") is None:
        raise DatasetFormatError(
            "the calibration needs a per-frame pose feature and has no hand_eye / link_pose_index to derive it"
        )
    return {**calibration, "pose_feature": None}


def _info(root: Path) -> dict:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    return json.loads(path.read_text())


def attach_calibration(cfg: AttachCalibrationConfig) -> dict[str, dict]:
    if cfg.root is None or cfg.from_dataset is None:
        raise ValueError("--root (the recorded dataset) and --from_dataset (a dataset with calibrations) are required")
    root, source = Path(cfg.root).resolve(), Path(cfg.from_dataset).resolve()
    if root == source:
        raise ValueError(f"--root and --from_dataset are the same dataset ({root})")
    info, source_info = _info(root), _info(source)
    robot = cfg.robot or info.get("robot_type")
    if robot not in EMBODIMENTS:
        raise ValueError(f"{root}: robot_type {robot!r} is not one of {sorted(EMBODIMENTS)}; pass --robot")
    emb = embodiment(robot)
    features, source_features = info["features"], source_info["features"]
    attached: dict[str, dict] = {}
    for cam in emb.camera_names:
        key = DEPTH.format(camera=cam)
        if key not in features:
            raise DatasetFormatError(f"{root}: no depth feature '{key}' for camera '{cam}'")
        if key not in source_features or not (source_features[key].get("info") or {}).get("calibration"):
            raise DatasetFormatError(f"{source}: '{key}' has no calibration to copy")
        if tuple(features[key]["shape"][:2]) != tuple(source_features[key]["shape"][:2]):
            raise DatasetFormatError(
                f"camera '{cam}': {root} has {tuple(features[key]['shape'][:2])} depth frames, {source} "
                f"{tuple(source_features[key]['shape'][:2])}; intrinsics are only valid for their image size"
            )
        existing = (features[key].get("info") or {}).get("calibration")
        if existing and not cfg.overwrite:
            raise FileExistsError(f"{root}: '{key}' already has a calibration; pass --overwrite=true to replace it")
        calibration = copy.deepcopy(source_features[key]["info"]["calibration"])
        pose_key = calibration.get("pose_feature")
        if pose_key is not None and pose_key not in features:
            calibration = state_derived_form(calibration)
        CameraCalibration.from_dict(calibration)  # validates shapes
        attached[cam] = calibration
    for cam, calibration in attached.items():
        features[DEPTH.format(camera=cam)].setdefault("info", {})["calibration"] = calibration
    path = root / "meta" / "info.json"
    write_json_atomic(path, info, indent=4)
    logger.info("Attached the calibrations of %s (from %s) to %s", sorted(attached), source, path)
    return attached


def main() -> None:
    from lerobot.utils.utils import init_logging

    init_logging()  # LeRobot's console logging (INFO), as its own CLIs
    attach_calibration(draccus.parse(AttachCalibrationConfig))


if __name__ == "__main__":
    main()
