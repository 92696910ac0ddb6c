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


class RuntimeFault(SparseWorldError):
    """A stage (or the trajectory selection) produced values the runtime will not return.

    Raised instead of handing back a non-finite plan or forecast, or when a stage fails on
    inputs that passed the frame checks. The runtime has reset its cache (the next result
    says so in ``StepResult.reset``). The message names the stage and the output.
    """

    def __init__(self, stage: str, output: str, fault: str):
        self.stage, self.output, self.fault = stage, output, fault
        super().__init__(f"runtime: stage {stage}: {output}: {fault}; the cache was reset")


class ConcurrentUseError(SparseWorldError):
    """A Runtime was called from a second thread while a ``step`` or ``reset`` was running.

    A runtime holds one stream's cache; the second call is refused (nothing is changed)
    rather than interleaved. Use one runtime per thread, or serialise the calls.
    """

    def __init__(self, method: str):
        self.method = method
        super().__init__(f"Runtime.{method}: refused, another step() or reset() of this runtime is running in "
                         "another thread; a runtime holds one stream's cache: use one runtime per thread or "
                         "serialise the calls")
