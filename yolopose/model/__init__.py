"""The model: backbone -> transformer -> heads (box, class, keypoints, centroid, depth) -> RotEst."""

from yolopose.model.detector import ModelConfig, YOLOPose, build_model, postprocess

__all__ = ["ModelConfig", "YOLOPose", "build_model", "postprocess"]
