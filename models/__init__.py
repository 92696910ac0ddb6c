"""sparseworld.models: the PyTorch stages (baseline head, Sparse Dreamer step, FMP, refiners)."""
