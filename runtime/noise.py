"""The perception stand-in: recorded boxes and maps turned into detections by seeded noise.

No camera images exist in this project, so the paper's camera backbone is replaced by a
documented noise model applied to the recorded ground truth:

- agents: position jitter (Gaussian, sigma growing linearly with distance from the ego),
  log-size jitter, yaw jitter, velocity jitter; missed detections (probability growing
  linearly from ``miss_rate`` at the ego to ``miss_rate_far`` at the range edge); false
  positives (Poisson count per frame, uniform in the range, class-typical sizes, at rest);
  confidence scores: true detections ``1 - p_miss(d) - |N(0, score_sigma)|`` (clipped to
  [0.05, 1]), false positives uniform in [0.05, 0.5];
- map elements: point jitter and missed elements, scores like true agent detections.

``NoiseConfig()`` (all zeros) is the oracle: every box exactly as recorded, score 1.
The random stream depends only on ``(seed, scene id, step)``, so a frame is reproducible
whatever order frames are built in.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from .errors import FrameError
from .spec import AGENT_CLASSES

# Typical (length, width, height) per class for false positives.
_CLASS_SIZE = {"VEHICLE": (4.5, 1.9, 1.6), "PEDESTRIAN": (0.7, 0.7, 1.75), "CYCLIST": (1.8, 0.7, 1.6),
               "TRAFFIC_CONE": (0.4, 0.4, 0.9), "TRAFFIC_BARRIER": (2.0, 0.5, 1.0), "OTHER": (1.0, 1.0, 1.0)}
_FP_CLASS_P = {"VEHICLE": 0.5, "PEDESTRIAN": 0.3, "CYCLIST": 0.05, "TRAFFIC_CONE": 0.1,
               "TRAFFIC_BARRIER": 0.05, "OTHER": 0.0}


_PROBABILITIES = ("miss_rate", "miss_rate_far", "map_miss_rate")


@dataclass(frozen=True)
class NoiseConfig:
    """Parameters of the perception stand-in (all zero: the oracle)."""

    seed: int = 0
    position_sigma: float = 0.0  # m at the ego
    position_sigma_per_m: float = 0.0  # m of sigma per m of distance
    size_sigma: float = 0.0  # sigma of log size
    yaw_sigma: float = 0.0  # rad
    velocity_sigma: float = 0.0  # m/s
    miss_rate: float = 0.0  # probability at the ego
    miss_rate_far: float = 0.0  # probability at the range edge
    false_positives: float = 0.0  # expected false detections per frame
    score_sigma: float = 0.0
    map_point_sigma: float = 0.0  # m
    map_miss_rate: float = 0.0

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name == "seed":
                continue
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise FrameError(f"noise.{name}", f"must be a finite number >= 0, got {v!r}")
            if name in _PROBABILITIES and v > 1:
                raise FrameError(f"noise.{name}", f"is a probability, got {v!r}")

    @classmethod
    def camera_like(cls, seed: int = 0) -> "NoiseConfig":
        """Errors of roughly the size a camera-only detector makes (SparseDrive-S scale)."""
        return cls(seed=seed, position_sigma=0.15, position_sigma_per_m=0.01, size_sigma=0.05,
                   yaw_sigma=0.05, velocity_sigma=0.3, miss_rate=0.05, miss_rate_far=0.3,
                   false_positives=3.0, score_sigma=0.1, map_point_sigma=0.1, map_miss_rate=0.05)

    @property
    def is_oracle(self) -> bool:
        return all(getattr(self, f) == 0 for f in self.__dataclass_fields__ if f != "seed")

    def rng(self, scene_id: str, step: int) -> np.random.Generator:
        """The random stream of one frame."""
        return np.random.default_rng([self.seed, zlib.crc32(scene_id.encode()), step])


@dataclass
class Detections:
    """Agent boxes in the ego frame (float64), before they are put into fixed slots."""

    center: np.ndarray  # [K, 3]
    size: np.ndarray  # [K, 3]
    yaw: np.ndarray  # [K]
    velocity: np.ndarray  # [K, 2]
    cls: np.ndarray  # [K] int64
    track: np.ndarray  # [K] int64, row in the scene's tracks; -1 for a false positive
    score: np.ndarray  # [K]

    def select(self, idx: np.ndarray) -> "Detections":
        return Detections(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def detect_agents(truth: Detections, cfg: NoiseConfig, rng: np.random.Generator,
                  bounds: tuple[float, float, float, float]) -> tuple[Detections, int, int]:
    """Apply the noise model. Returns (detections, missed count, false-positive count)."""
    if cfg.is_oracle:
        return truth, 0, 0
    k = len(truth.score)
    x_min, x_max, y_min, y_max = bounds
    reach = max(abs(x_min), abs(x_max), abs(y_min), abs(y_max))
    frac = np.clip(np.linalg.norm(truth.center[:, :2], axis=1) / reach, 0.0, 1.0)
    p_miss = cfg.miss_rate + (cfg.miss_rate_far - cfg.miss_rate) * frac
    sigma = cfg.position_sigma + cfg.position_sigma_per_m * frac * reach
    det = Detections(
        center=truth.center + rng.normal(size=(k, 3)) * sigma[:, None] * np.array([1.0, 1.0, 0.3]),
        size=truth.size * np.exp(rng.normal(scale=cfg.size_sigma, size=(k, 3))),
        yaw=truth.yaw + rng.normal(scale=cfg.yaw_sigma, size=k),
        velocity=truth.velocity + rng.normal(scale=cfg.velocity_sigma, size=(k, 2)),
        cls=truth.cls, track=truth.track,
        score=np.clip(1.0 - p_miss - np.abs(rng.normal(scale=cfg.score_sigma, size=k)), 0.05, 1.0),
    )
    kept = rng.random(k) >= p_miss
    det = det.select(kept)
    n_fp = int(rng.poisson(cfg.false_positives))
    names = list(_FP_CLASS_P)
    fp_cls = rng.choice(len(names), size=n_fp, p=list(_FP_CLASS_P.values()))
    fp_size = np.array([_CLASS_SIZE[names[c]] for c in fp_cls]).reshape(n_fp, 3)
    fp = Detections(
        center=np.stack([rng.uniform(x_min, x_max, n_fp), rng.uniform(y_min, y_max, n_fp),
                         fp_size[:, 2] / 2], axis=1),
        size=fp_size, yaw=rng.uniform(-np.pi, np.pi, n_fp), velocity=np.zeros((n_fp, 2)),
        cls=np.array([AGENT_CLASSES.index(names[c]) for c in fp_cls], dtype=np.int64),
        track=np.full(n_fp, -1, dtype=np.int64), score=rng.uniform(0.05, 0.5, n_fp),
    )
    merged = Detections(*(np.concatenate([getattr(det, f), getattr(fp, f)]) for f in det.__dataclass_fields__))
    return merged, int((~kept).sum()), n_fp


def detect_map(points: np.ndarray, cfg: NoiseConfig,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise on map polylines ``[P, n, 2]``. Returns (points, scores, kept mask)."""
    p = len(points)
    if cfg.is_oracle:
        return points, np.ones(p), np.ones(p, dtype=bool)
    noisy = points + rng.normal(scale=cfg.map_point_sigma, size=points.shape)
    scores = np.clip(1.0 - cfg.map_miss_rate - np.abs(rng.normal(scale=cfg.score_sigma, size=p)), 0.05, 1.0)
    kept = rng.random(p) >= cfg.map_miss_rate
    return noisy, scores, kept
