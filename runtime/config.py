"""Model configurations: the one home of every size (tiny, small, paper).

Plain dataclass of ints, floats and one switch, torch-free: the models are built from it,
export writes it into the manifest, and the runtime reads it back with
:func:`ModelConfig.from_dict`, which refuses unknown keys.
"""
from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, fields

from .errors import SparseWorldError
from .frames import FrameConfig
from .spec import (AGENT_CLASSES, COMMANDS, FORECAST_STEPS, KEYFRAME_DT, MAP_CLASSES, MAP_POINTS, MOTION_STEPS,
                   PLAN_STEPS)


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the SparseWorld stages (SparseDrive-S names in the comments)."""

    name: str
    embed_dims: int  # D
    num_heads: int
    ffn_dims: int
    num_agents: int  # agent slots (SparseDrive: 900 anchors)
    num_map: int  # map slots (100)
    cache_frames: int  # m: cached frames in the Instance Memory Queue
    future_steps: int  # f: rollout length of the Sparse Dreamer
    planner_layers: int  # motion planner layers (3)
    decoder_layers: int  # SparseWorld decoder layers N (3)
    refiner_layers: int
    topk_agents: int  # agent-agent attention keys (50)
    topk_map: int  # agent-map attention keys (10)
    fourier_bands: int  # frequencies of the action-condition embedding
    motion_modes: int = 6
    motion_steps: int = MOTION_STEPS
    plan_modes: int = 6
    plan_steps: int = PLAN_STEPS
    map_points: int = MAP_POINTS
    num_agent_classes: int = len(AGENT_CLASSES)
    num_map_classes: int = len(MAP_CLASSES)
    num_commands: int = len(COMMANDS)
    dt: float = KEYFRAME_DT
    ego_length: float = 4.08  # the fixed ego anchor's box (nuScenes' Renault Zoe)
    ego_width: float = 1.85
    ego_height: float = 1.56
    # the decoder's refinement of forecast map polylines on top of Global Instance Alignment
    # (ego motion, edge-cut polylines continued); off in `small`, whose forecast map is better
    # without it on both held-out sets (README, Evaluation)
    map_refine: bool = True
    # the motion refiner's modes include each agent's own forecast of the rollout (continued at
    # its last step's displacement), in place of its least likely mode (README, Evaluation)
    forecast_mode: bool = True
    # the planning refiner layer-normalises the future instance features it attends (keys and
    # values): the world model's features are 30-250x the ego feature's norm, so that its
    # zero-initialised residual, once trained, swamped the ego feature (checkpoints/README.md);
    # off in checkpoints made before it existed (on in every preset)
    plan_memory_norm: bool = False

    def __post_init__(self):
        if self.embed_dims % self.num_heads:
            raise SparseWorldError(f"config {self.name}: embed_dims {self.embed_dims} not divisible by "
                                   f"num_heads {self.num_heads}")
        if self.future_steps > FORECAST_STEPS * 2 or self.future_steps < 1:
            raise SparseWorldError(f"config {self.name}: future_steps must be in [1, {FORECAST_STEPS * 2}]")
        if self.motion_steps < self.future_steps:
            raise SparseWorldError(f"config {self.name}: motion_steps ({self.motion_steps}) must be at least "
                                   f"future_steps ({self.future_steps})")
        if min(self.topk_agents, self.topk_map, self.cache_frames) < 1:
            raise SparseWorldError(f"config {self.name}: topk_agents, topk_map and cache_frames must be >= 1")

    @property
    def num_instances(self) -> int:
        """Tokens of one frame in the cache: agents, map elements and the ego."""
        return self.num_agents + self.num_map + 1

    def frame_config(self, **overrides) -> FrameConfig:
        """The frame builder's settings for this model's capacities."""
        return FrameConfig(num_agent_slots=self.num_agents, num_map_slots=self.num_map,
                           map_points=self.map_points, keyframe_dt=self.dt, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SparseWorldError(f"model config: unknown keys {unknown}")
        missing = sorted(f.name for f in fields(cls) if f.name not in d and f.default is MISSING)
        if missing:
            raise SparseWorldError(f"model config: missing keys {missing}")
        return cls(**d)


CONFIGS = {
    # tests and CI: a forward pass in well under a second on CPU
    "tiny": ModelConfig(name="tiny", embed_dims=32, num_heads=2, ffn_dims=64, num_agents=64, num_map=16,
                        cache_frames=2, future_steps=2, planner_layers=1, decoder_layers=2, refiner_layers=1,
                        topk_agents=8, topk_map=4, fourier_bands=4, plan_memory_norm=True),
    # the model we train on this CPU and ship
    "small": ModelConfig(name="small", embed_dims=128, num_heads=4, ffn_dims=256, num_agents=256, num_map=64,
                         cache_frames=4, future_steps=4, planner_layers=2, decoder_layers=2, refiner_layers=1,
                         topk_agents=50, topk_map=10, fourier_bands=6, map_refine=False,
                         plan_memory_norm=True),
    # SparseWorld on SparseDrive-S: what the benchmarks measure
    "paper": ModelConfig(name="paper", embed_dims=256, num_heads=8, ffn_dims=1024, num_agents=900, num_map=100,
                         cache_frames=4, future_steps=4, planner_layers=3, decoder_layers=3, refiner_layers=1,
                         topk_agents=50, topk_map=10, fourier_bands=8, plan_memory_norm=True),
}


def get_config(name: str) -> ModelConfig:
    """A preset by name, with an error listing the presets."""
    if name not in CONFIGS:
        raise SparseWorldError(f"unknown config '{name}': choose one of {', '.join(CONFIGS)}")
    return CONFIGS[name]
