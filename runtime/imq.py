"""The Instance Memory Queue and the rollout cache: preallocated rings of the last m frames.

:class:`InstanceMemoryQueue` holds recorded frames: instance features ``[N, D]`` (agents,
map, ego), agent anchors and map element centroids in that frame's own ego frame (float64),
the token mask, agent track ids, the frame's ego pose (float64, map frame) and its time.
:meth:`InstanceMemoryQueue.feeds` turns it into the ``past_*`` inputs of a stage for a given
current frame, oldest first:

- cached agent anchors are carried into the current ego frame in float64;
- slots are re-associated to the current frame's slots: agents by track id, map elements
  by mutual-nearest centroid within ``MAP_MATCH_RADIUS`` after carrying them over, the ego
  token to the ego token. Unmatched or empty entries are masked.

:class:`RolloutCache` holds the predicted frames of one rollout, slot-aligned with the
frame the rollout started from (so its association is the identity); its features and
masks are handed to the stages as views, without a copy.

Both work in buffers allocated once: a warm frame's re-association and carrying allocate
only small index arrays.
"""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .geometry import relative_pose, to_parent, transform_anchors
from .spec import AGENT_ANCHOR_DIM

MAP_MATCH_RADIUS = 2.0  # metres between centroids of a cached and a current map element


def _past_buffers(cfg: ModelConfig) -> dict[str, np.ndarray]:
    """The pose-dependent ``past_*`` stage inputs (batch of one), allocated once."""
    m, a = cfg.cache_frames, cfg.num_agents
    return {"past_agent_anchor": np.zeros((1, m, a, AGENT_ANCHOR_DIM), np.float32),
            "past_time": np.zeros((1, m), np.float32), "past_pose": np.zeros((1, m, 3), np.float32)}


class InstanceMemoryQueue:
    """Recorded frames (allocated once; a push overwrites the oldest), re-associated by track id
    (agents) and map centroid (map)."""

    def __init__(self, cfg: ModelConfig):
        m, a, n, d = cfg.cache_frames, cfg.num_agents, cfg.num_instances, cfg.embed_dims
        self.cfg = cfg
        self.feature = np.zeros((m, n, d), np.float32)
        self.agent_anchor = np.zeros((m, a, AGENT_ANCHOR_DIM))
        self.map_centroid = np.zeros((m, cfg.num_map, 2))
        self.mask = np.zeros((m, n), bool)
        self.track_id = np.full((m, a), -1, np.int64)
        self.pose = np.zeros((m, 3))
        self.time = np.zeros(m)
        self.count = 0  # frames pushed since the last reset
        self.aligned: list = []  # set by feeds(): (window index, ring index, slot index) per stored entry
        # the stage inputs, batch of one, reused every frame
        self.past_feature = np.zeros((1, m, n, d), np.float32)
        self.past_mask = np.zeros((1, m, n), bool)
        self.past = {"past_feature": self.past_feature, "past_mask": self.past_mask, **_past_buffers(cfg)}
        # float64 work space of the re-association and carrying
        self._gathered, self._carried = np.zeros((a, AGENT_ANCHOR_DIM)), np.zeros((a, AGENT_ANCHOR_DIM))
        self._centroids = np.zeros((2, cfg.num_map, 2))  # current, cached (carried over)
        self._gaps = np.zeros((4, cfg.num_map, cfg.num_map))  # centroid dx, dy, distance, its transpose

    @property
    def capacity(self) -> int:
        return self.feature.shape[0]

    def reset(self) -> None:
        self.mask[:] = False
        self.count = 0

    def push(self, feature: np.ndarray, agent_anchor: np.ndarray, map_points: np.ndarray, mask: np.ndarray,
             track_id: np.ndarray, pose: np.ndarray, time: float) -> None:
        """Store one frame (anchors and polylines ``[M, Q, 2]`` in that frame's own ego frame; of
        the polylines only their centroids are kept)."""
        i = self.count % self.capacity
        self.feature[i] = feature
        self.agent_anchor[i] = agent_anchor
        np.mean(map_points, axis=1, dtype=np.float64, out=self.map_centroid[i])
        self.mask[i] = mask
        self.track_id[i] = track_id
        self.pose[i] = pose
        self.time[i] = time
        self.count += 1

    def order(self) -> list[int | None]:
        """Ring indices oldest first, padded in front with None while fewer than m frames are stored."""
        m, k = self.capacity, min(self.count, self.capacity)
        stored = [(self.count - k + j) % m for j in range(k)]
        return [None] * (m - k) + stored

    def _slot_index(self, i: int, track_id, map_mask, rel):
        """For each current slot: the cached slot of entry i (``rel``: its pose in the current
        frame) and whether one was found (the current map centroids: ``self._centroids[0]``)."""
        a, m, n = self.cfg.num_agents, self.cfg.num_map, self.cfg.num_instances
        idx = np.arange(n)
        found = np.ones(n, bool)
        # agents: the cached slot with the same track id (false positives, id -1, never match)
        cached = self.track_id[i]
        order = np.argsort(cached, kind="stable")
        pos = np.clip(np.searchsorted(cached[order], track_id), 0, a - 1)
        cand = order[pos]
        found[:a] = (cached[cand] == track_id) & (track_id >= 0)
        idx[:a] = np.where(found[:a], cand, 0)
        # map: mutual nearest centroids within the radius (the carried centroid is the centroid
        # of the carried polyline: the transform is affine)
        cur, old = self._centroids
        to_parent(self.map_centroid[i], rel, out=old)
        dx, dy, dist, dist_t = self._gaps
        for axis, gap in ((0, dx), (1, dy)):  # broadcast by assignment: a broadcasting ufunc buffers
            gap[...], dist_t[...] = cur[:, None, axis], old[None, :, axis]
            gap -= dist_t
        np.hypot(dx, dy, out=dist)  # [M, M]
        dist[~map_mask] = np.inf
        dist[:, ~self.mask[i, a:a + m]] = np.inf
        near = dist.argmin(axis=1)
        np.copyto(dist_t, dist.T)  # argmin over a row, not a column: a column's would copy dist
        mutual = dist_t.argmin(axis=1)[near] == np.arange(m)
        found[a:a + m] = mutual & (dist[np.arange(m), near] <= MAP_MATCH_RADIUS)
        idx[a:a + m] = np.where(found[a:a + m], a + near, a)
        return idx, found

    def feeds(self, pose: np.ndarray, time: float, track_id: np.ndarray, map_points: np.ndarray,
              map_mask: np.ndarray) -> dict[str, np.ndarray]:
        """The ``past_*`` inputs for a current frame at ``pose`` / ``time`` (buffers reused).

        ``track_id [A]``, ``map_points [M, Q, 2]`` and ``map_mask [M]`` of the current frame
        drive the re-association.
        """
        a = self.cfg.num_agents
        past = self.past
        self.aligned = []
        np.mean(map_points, axis=1, dtype=np.float64, out=self._centroids[0])
        for j, i in enumerate(self.order()):
            if i is None:
                for buf in past.values():
                    buf[0, j] = 0
                continue
            rel = relative_pose(pose, self.pose[i])  # cached frame in the current one
            idx, found = self._slot_index(i, track_id, map_mask, rel)
            keep = found & self.mask[i, idx]
            feature = self.past_feature[0, j]
            np.take(self.feature[i], idx, axis=0, out=feature, mode="clip")  # valid indices; "raise" buffers out
            feature[~keep] = 0.0
            self.aligned.append((j, i, idx))
            self.past_mask[0, j] = keep
            np.take(self.agent_anchor[i], idx[:a], axis=0, out=self._gathered, mode="clip")
            carried = transform_anchors(self._gathered, rel, out=self._carried)
            carried[~keep[:a]] = 0.0
            past["past_agent_anchor"][0, j] = carried
            past["past_time"][0, j] = time - self.time[i]
            past["past_pose"][0, j] = rel
        return past


class RolloutCache:
    """The predicted frames of one rollout, slot-aligned with the frame it started from.

    Features and masks are stored twice over (entry k at ``k mod m`` and ``k mod m + m``), so
    the last m entries oldest first are always one contiguous slice: :meth:`feeds` hands the
    stages views of it, no copy (valid until the next push). Features of masked tokens are
    zeroed when stored. Entries that are not frames (padding of a short history) are masked,
    with zero features, time, pose and anchors.
    """

    def __init__(self, cfg: ModelConfig):
        m, a, n, d = cfg.cache_frames, cfg.num_agents, cfg.num_instances, cfg.embed_dims
        self.cfg = cfg
        self.feature = np.zeros((1, 2 * m, n, d), np.float32)
        self.mask = np.zeros((1, 2 * m, n), bool)
        self.agent_anchor = np.zeros((m, a, AGENT_ANCHOR_DIM))
        self.pose = np.zeros((m, 3))
        self.time = np.zeros(m)
        self.present = np.zeros(m, bool)  # the entry holds a frame
        self.count = 0
        self.past = _past_buffers(cfg)
        self._carried = np.zeros((a, AGENT_ANCHOR_DIM))

    @property
    def capacity(self) -> int:
        return self.agent_anchor.shape[0]

    def reset(self) -> None:
        self.feature[:] = 0.0
        self.mask[:] = False
        self.present[:] = False
        self.count = 0

    def seed(self, history: InstanceMemoryQueue, tokens: np.ndarray | None = None) -> None:
        """Start from the history as last re-associated by ``history.feeds``: its m entries, in the
        current frame's slot order (features and masks as fed, anchors in their own ego frames);
        ``tokens``: only these of the history's tokens (the fast path's K agent slots first)."""
        m, a = self.capacity, self.cfg.num_agents
        # the first copy only: a position of the second is read only after a push wrote it
        if tokens is None:
            self.feature[0, :m], self.mask[0, :m] = history.past_feature[0], history.past_mask[0]
        else:  # gathered straight into the ring, no temporary
            np.take(history.past_feature[0], tokens, axis=1, out=self.feature[0, :m], mode="clip")
            np.take(history.past_mask[0], tokens, axis=1, out=self.mask[0, :m], mode="clip")
        self.present[:] = False
        for j, i, idx in history.aligned:
            slots = idx[:history.cfg.num_agents]
            np.take(history.agent_anchor[i], slots if tokens is None else slots[tokens[:a]], axis=0,
                    out=self.agent_anchor[j], mode="clip")
            self.pose[j], self.time[j], self.present[j] = history.pose[i], history.time[i], True
        self.count = m

    def push(self, feature: np.ndarray, agent_anchor: np.ndarray, mask: np.ndarray, pose: np.ndarray,
             time: float) -> None:
        """Store one predicted frame: features ``[N, D]``, anchors ``[A, 11]`` in its own ego frame."""
        m = self.capacity
        p = self.count % m
        stored = self.feature[0, p]
        stored[...] = feature
        stored[~mask] = 0.0
        self.feature[0, p + m] = stored
        self.mask[0, p] = self.mask[0, p + m] = mask
        self.agent_anchor[p], self.pose[p], self.time[p], self.present[p] = agent_anchor, pose, time, True
        self.count += 1

    def feeds(self, pose: np.ndarray, time: float, anchors: bool = True) -> dict[str, np.ndarray]:
        """The ``past_*`` inputs for the step at ``pose`` / ``time``; ``anchors=False`` skips
        ``past_agent_anchor`` (the dreamer does not take it)."""
        m, a = self.capacity, self.cfg.num_agents
        s = self.count % m
        past = self.past
        for j in range(m):
            p = (s + j) % m
            if not self.present[p]:
                for buf in past.values():
                    buf[0, j] = 0
                continue
            rel = relative_pose(pose, self.pose[p])
            past["past_time"][0, j] = time - self.time[p]
            past["past_pose"][0, j] = rel
            if anchors:
                carried = transform_anchors(self.agent_anchor[p], rel, out=self._carried)
                carried[~self.mask[0, p, :a]] = 0.0
                past["past_agent_anchor"][0, j] = carried
        out = {"past_feature": self.feature[:, s:s + m], "past_mask": self.mask[:, s:s + m],
               "past_time": past["past_time"], "past_pose": past["past_pose"]}
        if anchors:
            out["past_agent_anchor"] = past["past_agent_anchor"]
        return out
