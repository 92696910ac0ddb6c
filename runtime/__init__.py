"""sparseworld.runtime: the embedded, torch-free side (numpy + onnxruntime + python-fcl).

Scene loading, the ego-frame sparse scene representation and geometry live here so that
training, evaluation and the runtime share one implementation.
"""
from .errors import FrameError, SceneError, SparseWorldError
from .scenes import Scene, iter_scenes, load_scene, scene_files

__all__ = ["FrameError", "Scene", "SceneError", "SparseWorldError", "iter_scenes", "load_scene", "scene_files"]
