"""The default training schedule, per stage (torch-free, so that ``sparseworld train --help``
shows it without importing PyTorch; :class:`.loop.TrainConfig` takes its defaults from here)."""

STEPS = (2500, 700, 900)  # optimizer steps of stages 1, 2, 3
BATCH = (16, 8, 8)  # rows per process and step
LR = (4e-4, 3e-4, 3e-4)
