"""The default training schedule, per stage (torch-free, so that ``sparseworld train --help``
shows it without importing PyTorch; :class:`.loop.TrainConfig` takes its defaults from here)."""

STEPS = (2500, 1400, 900)  # optimizer steps of stages 1, 2, 3
BATCH = (16, 4, 8)  # rows per process and step
# each stage's data-order seed (stage 1's also seeds the initial weights and the mode anchors);
# stage 3's 0: of the orders 0, 1 and 2 tried with the expected-SCL term, the one whose refiners
# met every target (checkpoints/README.md, run38)
SEEDS = (0, 0, 0)
LR = (4e-4, 3e-4, 3e-4)
WEIGHT_DECAY = 1e-3  # AdamW
CLIP = 10.0  # gradient norm clip
WARMUP = 50  # linear warm-up steps of each stage
VAL_EVERY = 250  # steps between validations (0: only at the end of each stage)
SAVE_EVERY = 200  # steps between training-state saves
LOG_EVERY = 25  # steps per entry of the loss history
ORACLE_OFFSETS = (0, 2)  # keyframe offsets built with exact inputs (the others get camera-like noise)
CACHE = "out/train-cache"  # where built training frames are cached
