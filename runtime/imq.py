"""The Instance Memory Queue: a preallocated ring buffer of the last m frames' instances.

Each entry holds one frame: instance features ``[N, D]`` (agents, map, ego), agent anchors
and map polylines in that frame's own ego frame (float64), the token mask, agent track
ids, the frame's ego pose (float64, map frame) and its time. :meth:`feeds` turns the
buffer into the ``past_*`` inputs of a stage for a given current frame, oldest first:

- cached agent anchors are carried into the current ego frame in float64;
- slots are re-associated to the current frame's slots: agents by track id, map elements
  by mutual-nearest centroid within ``MAP_MATCH_RADIUS`` after carrying them over, the ego
  token to the ego token. Unmatched or empty entries are masked.

:class:`RolloutCache` is the same ring for predicted frames, whose slots are aligned with
the frame the rollout started from, so its association is the identity.
"""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .geometry import relative_pose, to_parent, transform_anchors
from .spec import AGENT_ANCHOR_DIM

MAP_MATCH_RADIUS = 2.0  # metres between centroids of a cached and a current map element


class FrameRing:
    """Storage of the last m frames (allocated once; a push overwrites the oldest)."""

    identity = True  # slots associate to the current frame's by identity (see _slot_index)

    def __init__(self, cfg: ModelConfig):
        m, a, n, d = cfg.cache_frames, cfg.num_agents, cfg.num_instances, cfg.embed_dims
        self.cfg = cfg
        self.feature = np.zeros((m, n, d), np.float32)
        self.agent_anchor = np.zeros((m, a, AGENT_ANCHOR_DIM))
        self.map_points = np.zeros((m, cfg.num_map, cfg.map_points, 2))
        self.mask = np.zeros((m, n), bool)
        self.track_id = np.full((m, a), -1, np.int64)
        self.pose = np.zeros((m, 3))
        self.time = np.zeros(m)
        self.count = 0  # frames pushed since the last reset
        self._fed = False  # past_feature / past_mask hold this ring's identity feeds (no push since)
        self._identity_index = np.arange(n)
        self.aligned: list = []  # set by feeds(): (ring index, slot index, kept) per stored entry
        # the stage inputs, batch of one, reused every frame
        self.past_feature = np.zeros((1, m, n, d), np.float32)
        self.past_agent_anchor = np.zeros((1, m, a, AGENT_ANCHOR_DIM), np.float32)
        self.past_mask = np.zeros((1, m, n), bool)
        self.past_time = np.zeros((1, m), np.float32)
        self.past_pose = np.zeros((1, m, 3), np.float32)

    @property
    def capacity(self) -> int:
        return self.feature.shape[0]

    def reset(self) -> None:
        self.mask[:] = False
        self.count = 0
        self._fed = False

    def push(self, feature: np.ndarray, agent_anchor: np.ndarray, map_points: np.ndarray, mask: np.ndarray,
             track_id: np.ndarray, pose: np.ndarray, time: float) -> None:
        """Store one frame (anchors and polylines in that frame's own ego frame)."""
        i = self.count % self.capacity
        self.feature[i] = feature
        self.agent_anchor[i] = agent_anchor
        self.map_points[i] = map_points
        self.mask[i] = mask
        self.track_id[i] = track_id
        self.pose[i] = pose
        self.time[i] = time
        self.count += 1
        self._fed = False

    def order(self) -> list[int | None]:
        """Ring indices oldest first, padded in front with None while fewer than m frames are stored."""
        m, k = self.capacity, min(self.count, self.capacity)
        stored = [(self.count - k + j) % m for j in range(k)]
        return [None] * (m - k) + stored

    def newest(self) -> int:
        return (self.count - 1) % self.capacity

    def _slot_index(self, i: int, track_id, map_points, map_mask, rel):
        """For each current slot: the cached slot of entry i (``rel``: its pose in the current
        frame) and whether one was found; None: the identity, every slot found."""
        return None, None

    def feeds(self, pose: np.ndarray, time: float, track_id: np.ndarray | None = None,
              map_points: np.ndarray | None = None, map_mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The ``past_*`` inputs for a current frame at ``pose`` / ``time`` (buffers reused).

        ``track_id [A]``, ``map_points [M, Q, 2]`` and ``map_mask [M]`` of the current frame
        drive the re-association (unused by the identity association of predicted frames).
        """
        a = self.cfg.num_agents
        self.aligned = []
        reuse = self._fed  # features and masks do not depend on the pose: unchanged since the last feeds
        for j, i in enumerate(self.order()):
            if i is None:
                self.past_feature[0, j] = 0.0
                self.past_agent_anchor[0, j] = 0.0
                self.past_mask[0, j] = False
                self.past_time[0, j] = 0.0
                self.past_pose[0, j] = 0.0
                continue
            rel = relative_pose(pose, self.pose[i])  # cached frame in the current one
            idx, found = self._slot_index(i, track_id, map_points, map_mask, rel)
            past = self.past_feature[0, j]
            if idx is None:  # identity (predicted frames): no gather
                keep = self.mask[i]
                anchors = self.agent_anchor[i]
                if not reuse:
                    np.multiply(self.feature[i], keep[:, None], out=past)  # unkept tokens zeroed
                idx = self._identity_index
            else:
                keep = found & self.mask[i, idx]
                np.take(self.feature[i], idx, axis=0, out=past)
                np.multiply(past, keep[:, None], out=past)
                anchors = self.agent_anchor[i, idx[:a]]
            self.aligned.append((i, idx, keep))
            self.past_mask[0, j] = keep
            carried = transform_anchors(anchors, rel)
            carried[~keep[:a]] = 0.0
            self.past_agent_anchor[0, j] = carried
            self.past_time[0, j] = time - self.time[i]
            self.past_pose[0, j] = rel
        self._fed = self.identity
        return {"past_feature": self.past_feature, "past_agent_anchor": self.past_agent_anchor,
                "past_mask": self.past_mask, "past_time": self.past_time, "past_pose": self.past_pose}


class RolloutCache(FrameRing):
    """Predicted frames, slot-aligned with the frame the rollout started from (identity association)."""


class InstanceMemoryQueue(FrameRing):
    """Recorded frames: slots re-associated by track id (agents) and map centroid (map)."""

    identity = False

    def _slot_index(self, i: int, track_id, map_points, map_mask, rel):
        a, m, n = self.cfg.num_agents, self.cfg.num_map, self.cfg.num_instances
        carried_map = to_parent(self.map_points[i], rel)  # [M, Q, 2]
        idx = np.arange(n)
        found = np.ones(n, bool)
        # agents: the cached slot with the same track id (false positives, id -1, never match)
        cached = self.track_id[i]
        order = np.argsort(cached, kind="stable")
        pos = np.clip(np.searchsorted(cached[order], track_id), 0, a - 1)
        cand = order[pos]
        found[:a] = (cached[cand] == track_id) & (track_id >= 0)
        idx[:a] = np.where(found[:a], cand, 0)
        # map: mutual nearest centroids within the radius
        cur = map_points.mean(axis=1)  # [M, 2]
        old = carried_map.mean(axis=1)
        dist = np.linalg.norm(cur[:, None] - old[None], axis=-1)  # [M, M]
        dist[~map_mask] = np.inf
        dist[:, ~self.mask[i, a:a + m]] = np.inf
        near = dist.argmin(axis=1)
        mutual = dist.argmin(axis=0)[near] == np.arange(m)
        found[a:a + m] = mutual & (dist[np.arange(m), near] <= MAP_MATCH_RADIUS)
        idx[a:a + m] = np.where(found[a:a + m], a + near, a)
        return idx, found


def seed_rollout(history: FrameRing, rollout: RolloutCache) -> None:
    """Start a rollout cache from the history as last re-associated by ``history.feeds``.

    Entries are copied in the current frame's slot order (each in its own ego frame), so
    that every later association inside the rollout is the identity.
    """
    a, m = history.cfg.num_agents, history.cfg.num_map
    rollout.reset()
    for i, idx, keep in history.aligned:
        rollout.push(history.feature[i][idx], history.agent_anchor[i][idx[:a]],
                     history.map_points[i][idx[a:a + m] - a], keep, history.track_id[i][idx[:a]],
                     history.pose[i], history.time[i])
