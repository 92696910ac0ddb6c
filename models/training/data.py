"""Training data: scenes -> keyframe sequences -> per-frame records -> batched torch tensors.

A *sequence* is one scene walked at 2 Hz from one of the 5 keyframe offsets of a 10 Hz
source (``frames.keyframe_steps(scene, offset=k)``), built with the model's frame
capacities (``cfg.frame_config()``). Its inputs are either exact (the oracle) or the
camera-like perception stand-in with a seed that varies with the offset
(:class:`DataConfig` says which); the ground truth is always the recorded truth of
``frame.gt``. Each keyframe becomes a *record*: flat numpy arrays of the model inputs (as
``runtime.feeds.frame_feeds`` gives them) plus the training targets, with the future
instances already aligned to the current slots:

- agents by track identity: slot s at horizon h is supervised by the box of the same track
  in ``gt.future_agents[h]`` (current ego frame); no such box (the agent leaves the
  perceived range, or slot s is a false positive) means a confidence target of 0;
- map elements by matched polylines: a current element and a future element of the same
  class match when at least half of the points of one lie within ``MAP_MATCH_DISTANCE`` of
  the other polyline (so a line that is cut shorter or extended as the ego moves still
  matches); pairs are taken greedily by that overlap, one to one. The future element is
  the target of its slot; an unmatched slot has a confidence target of 0.

Built sequences are cached on disk (one ``.npz`` per sequence, keyed by the scene file,
its size and time, the frame and noise settings) so an epoch after the first is cheap.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sparseworld.runtime.config import ModelConfig
from sparseworld.runtime.contracts import CONTRACTS
from sparseworld.runtime.errors import SparseWorldError
from sparseworld.runtime.feeds import frame_feeds
from sparseworld.runtime.frames import Frame, build_frame, keyframe_steps, keyframe_stride
from sparseworld.runtime.noise import NoiseConfig
from sparseworld.runtime.polylines import point_to_polyline
from sparseworld.runtime.scenes import load_scene, scene_files
from sparseworld.runtime.spec import FORECAST_STEPS

CACHE_VERSION = 2
MAP_MATCH_DISTANCE = 1.0  # m: a point this close to the other polyline overlaps it
MAP_MATCH_OVERLAP = 0.5  # fraction of the points of one polyline that must overlap the other

# Fields of a record that the models take as inputs: the baseline head's current-frame inputs
# (runtime.feeds.frame_feeds names)
INPUT_FIELDS = tuple(n for n in CONTRACTS["baseline_head"].input_names if not n.startswith("past_"))


@dataclass(frozen=True)
class DataConfig:
    """Which keyframe offsets are built and which of them see the perception stand-in.

    Offsets in ``oracle_offsets`` get exact inputs; the others camera-like noise
    (``NoiseConfig.camera_like``) with seed ``noise_seed + offset``.
    """

    offsets: tuple[int, ...] = (0, 1, 2, 3, 4)
    oracle_offsets: tuple[int, ...] = (0, 2)
    noise_seed: int = 100

    def noise(self, offset: int) -> NoiseConfig:
        return NoiseConfig() if offset in self.oracle_offsets else NoiseConfig.camera_like(self.noise_seed + offset)


@dataclass(frozen=True)
class SequenceKey:
    """One scene walked from one keyframe offset."""

    file: str
    offset: int


def discover(sources: list[str | Path]) -> list[Path]:
    """Scene files of the sources (folders of ``*.pkl`` or single files), sorted per source, deduplicated."""
    out: list[Path] = []
    for src in sources:
        p = Path(src)
        files = [p] if p.is_file() else scene_files(p)
        out += [f.resolve() for f in files]
    if not out:
        raise SparseWorldError("no training scenes: pass folders or *.pkl files")
    return list(dict.fromkeys(out))


def sequence_keys(files: list[Path], data: DataConfig, cfg: ModelConfig) -> list[SequenceKey]:
    """A key per scene and offset (offsets beyond a scene's stride, e.g. for 2 Hz sources, are skipped)."""
    keys = []
    fc = cfg.frame_config()
    for f in files:
        stride = _stride_of(f, fc)
        keys += [SequenceKey(str(f), k) for k in data.offsets if k < stride]
    return keys


_STRIDES: dict[str, int] = {}


def _stride_of(file: Path, fc) -> int:
    if str(file) not in _STRIDES:
        _STRIDES[str(file)] = keyframe_stride(load_scene(file), fc)
    return _STRIDES[str(file)]


# --------------------------------------------------------------------------------------
# one frame -> one record


def frame_record(frame: Frame, cfg: ModelConfig) -> dict[str, np.ndarray]:
    """The inputs and aligned targets of one keyframe (numpy, no batch axis)."""
    if frame.gt is None:
        raise SparseWorldError(f"scene {frame.scene_id} step {frame.step}: training needs the ground truth "
                               "(FrameConfig(ground_truth=True))")
    rec = {k: v[0] for k, v in frame_feeds(frame, cfg).items()}
    gt = frame.gt
    rec.update(
        track_id=frame.agents.track_id.astype(np.int64), pose=frame.ego.pose.astype(np.float64),
        time=np.float64(frame.timestamp), ego_size=frame.ego.size[:2].astype(np.float32),
        center_offset=np.float32(frame.ego.center_offset),
        agent_future=gt.agent_future.astype(np.float32), agent_future_mask=gt.agent_future_mask.astype(bool),
        ego_future=gt.ego_future[:, :2].astype(np.float32), ego_future_mask=gt.ego_future_mask.astype(bool),
        ego_future_pose=gt.ego_future[:FORECAST_STEPS].astype(np.float32),
        future_valid=gt.future_valid.astype(bool))
    a, m, q = cfg.num_agents, cfg.num_map, cfg.map_points
    agent_target = np.zeros((FORECAST_STEPS, a, frame.agents.anchors.shape[1]), np.float32)
    agent_found = np.zeros((FORECAST_STEPS, a), bool)
    map_target = np.zeros((FORECAST_STEPS, m, q, 2), np.float32)
    map_found = np.zeros((FORECAST_STEPS, m), bool)
    fa, fm = gt.future_agents, gt.future_map
    cur_tracks = frame.agents.track_id
    for h in range(FORECAST_STEPS):
        if not gt.future_valid[h]:
            continue
        where = {int(t): i for i, t in enumerate(fa.track_id[h]) if fa.mask[h, i] and t >= 0}
        for s in np.flatnonzero(frame.agents.mask & (cur_tracks >= 0)):
            i = where.get(int(cur_tracks[s]))
            if i is not None:
                agent_target[h, s], agent_found[h, s] = fa.anchors[h, i], True
        pairs = match_map(frame.map.points, frame.map.cls, frame.map.mask, fm.points[h], fm.cls[h], fm.mask[h])
        for s, g in pairs:
            map_target[h, s], map_found[h, s] = fm.points[h, g], True
    rec.update(agent_target=agent_target, agent_found=agent_found, map_target=map_target, map_found=map_found)
    return rec


def match_map(cur: np.ndarray, cur_cls: np.ndarray, cur_mask: np.ndarray, fut: np.ndarray, fut_cls: np.ndarray,
              fut_mask: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one (current slot, future slot) pairs of overlapping polylines of the same class."""
    ci, fi = np.flatnonzero(cur_mask), np.flatnonzero(fut_mask)
    if len(ci) == 0 or len(fi) == 0:
        return []
    c, f = cur[ci].astype(np.float64), fut[fi].astype(np.float64)
    # candidate pairs: same class and bounding boxes within the match distance
    c_lo, c_hi, f_lo, f_hi = c.min(1), c.max(1), f.min(1), f.max(1)
    near = ((f_lo[:, None] <= c_hi[None] + MAP_MATCH_DISTANCE)
            & (c_lo[None] <= f_hi[:, None] + MAP_MATCH_DISTANCE)).all(-1)
    g_idx, s_idx = np.nonzero(near & (fut_cls[fi][:, None] == cur_cls[ci][None, :]))
    if len(g_idx) == 0:
        return []
    frac_fc = (point_to_polyline(f[g_idx], c[s_idx]) <= MAP_MATCH_DISTANCE).mean(1)
    frac_cf = (point_to_polyline(c[s_idx], f[g_idx]) <= MAP_MATCH_DISTANCE).mean(1)
    overlap = np.maximum(frac_fc, frac_cf)
    pairs, used_c, used_f = [], set(), set()
    for k in np.argsort(-overlap, kind="stable"):
        if overlap[k] < MAP_MATCH_OVERLAP:
            break
        g, s = int(g_idx[k]), int(s_idx[k])
        if g in used_f or s in used_c:
            continue
        used_f.add(g)
        used_c.add(s)
        pairs.append((int(ci[s]), int(fi[g])))
    return pairs


# --------------------------------------------------------------------------------------
# sequences, cached on disk


def build_sequence(key: SequenceKey, cfg: ModelConfig, data: DataConfig) -> dict[str, np.ndarray]:
    """The records of every keyframe of a sequence, stacked along a leading axis."""
    scene = load_scene(key.file)
    fc = cfg.frame_config()
    noise = data.noise(key.offset)
    records = [frame_record(build_frame(scene, int(s), fc, noise), cfg) for s in keyframe_steps(scene, fc, key.offset)]
    if not records:
        return {}
    return {k: np.stack([r[k] for r in records]) for k in records[0]}


class SequenceStore:
    """Sequences by key: built once, cached as ``.npz`` under ``root``, a few kept in memory."""

    def __init__(self, root: str | Path, cfg: ModelConfig, data: DataConfig = DataConfig(), keep: int = 64):
        self.cfg, self.data = cfg, data
        settings = json.dumps({"v": CACHE_VERSION, "frame": asdict(cfg.frame_config()), "model": cfg.to_dict(),
                               "data": asdict(data)}, sort_keys=True, default=str)
        self.root = Path(root) / hashlib.sha1(settings.encode()).hexdigest()[:12]
        self.keep = keep
        self._mem: OrderedDict[SequenceKey, dict] = OrderedDict()
        self.built = 0  # sequences built (not found in the cache) by this store

    def path(self, key: SequenceKey) -> Path:
        st = os.stat(key.file)
        ident = f"{key.file}|{st.st_size}|{st.st_mtime_ns}|{key.offset}"
        return self.root / f"{Path(key.file).stem}-o{key.offset}-{hashlib.sha1(ident.encode()).hexdigest()[:10]}.npz"

    def get(self, key: SequenceKey) -> dict[str, np.ndarray]:
        if key in self._mem:
            self._mem.move_to_end(key)
            return self._mem[key]
        path = self.path(key)
        if path.is_file():
            with np.load(path) as z:
                seq = {k: z[k] for k in z.files}
        else:
            seq = build_sequence(key, self.cfg, self.data)
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
            np.savez_compressed(tmp, **seq)
            os.replace(tmp, path)
            self.built += 1
        self._mem[key] = seq
        while len(self._mem) > self.keep:
            self._mem.popitem(last=False)
        return seq


def length(seq: dict[str, np.ndarray]) -> int:
    return 0 if not seq else int(seq["time"].shape[0])


def record_at(seq: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i] for k, v in seq.items()}


def collate(records: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """Records -> a batch of torch tensors of the records' dtypes (``record_at`` builds them in
    float32, but for the float64 poses and times)."""
    out = {}
    for k in records[0]:
        arr = np.stack([r[k] for r in records])
        out[k] = torch.from_numpy(np.ascontiguousarray(arr))
    return out
