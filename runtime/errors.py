"""Typed errors raised at the runtime's boundaries. Each names what was wrong and where."""
from __future__ import annotations


class SparseWorldError(Exception):
    """Base class of every error this package raises on bad input or artifacts."""


class SceneError(SparseWorldError):
    """A scene file is unsafe, malformed or inconsistent.

    The message names the scene (file), the field and the fault.
    """

    def __init__(self, scene: str, field: str, fault: str):
        self.scene, self.field, self.fault = scene, field, fault
        super().__init__(f"scene {scene}: {field}: {fault}")


class FrameError(SparseWorldError):
    """A frame cannot be built or is malformed (field and fault in the message)."""

    def __init__(self, field: str, fault: str):
        self.field, self.fault = field, fault
        super().__init__(f"frame: {field}: {fault}")


class ArtifactError(SparseWorldError):
    """Exported artifacts (manifest, ONNX files) are missing, corrupt or do not match.

    The message names the file and the field.
    """

    def __init__(self, file: str, field: str, fault: str):
        self.file, self.field, self.fault = file, field, fault
        super().__init__(f"artifact {file}: {field}: {fault}")
