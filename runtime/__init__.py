"""sparseworld.runtime: the embedded, torch-free side (numpy + onnxruntime + python-fcl).

Scene loading, the ego-frame sparse scene representation and geometry live here so that
training, evaluation and the runtime share one implementation. The entry point of a
driving stack is ``Runtime.from_artifacts(path).step(frame)``.
"""
from .errors import ArtifactError, FrameError, SceneError, SparseWorldError
from .frames import Frame, FrameConfig, build_frame, keyframe_steps
from .noise import NoiseConfig
from .runtime import Runtime, StepResult
from .scenes import Scene, load_scene, scene_files

__all__ = ["ArtifactError", "Frame", "FrameConfig", "FrameError", "NoiseConfig", "Runtime", "Scene", "SceneError",
           "SparseWorldError", "StepResult", "build_frame", "keyframe_steps", "load_scene",
           "scene_files"]
