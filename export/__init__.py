"""sparseworld.export: per-stage ONNX export, the manifest and the validation ladder."""
