"""The road map of a session, as hilod builds it: `bridge/src/map.rs` (SUMO lanes -> records, signal
slot numbering) followed by `daemon/src/scene/map.rs` (`MapIndex`: lanes with arc lengths,
successors, neighbours, a 20 m grid for nearest-lane queries), in numpy.

All geometry is float32, as in the daemon, and computed in the daemon's order of operations, so
that projections and distances (and thus every ranking made from them) come out the same.
Lane geometry is held in padded arrays so that `at` and `project` run over many (lane, query)
pairs at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .schema import NONE_U32

CELL = np.float32(20.0)  # grid cell of the lane index, m (map.rs)

f32 = np.float32


@dataclass
class RawLane:
    """One lane as read from SUMO (`bridge/src/map.rs` `LaneRaw`)."""

    id: str
    edge: str
    speed_limit: float
    width: float
    length: float
    shape: list[tuple[float, float]]
    #: (approached lane, via internal lane or "", has priority) per outgoing connection.
    links: list[tuple[str, str, bool]] = field(default_factory=list)


ALONG_WINDOW = np.float32(2.5)  # map.rs: how far along a lane its direction is compared with a heading, m


def signal_slots(tls: dict[str, list[list[tuple[str, str, str]]]]) -> tuple[dict, list[tuple[str, int, int]], int]:
    """`SignalSlots::assign`: lights in sorted id order, slot = base + link index.

    Returns ({(from, to): slot}, [(light id, base, count)], total)."""
    by_conn: dict[tuple[str, str], int] = {}
    lights = []
    total = 0
    for tid in sorted(tls):
        links = tls[tid]
        for i, conns in enumerate(links):
            for frm, to, _via in conns:
                by_conn.setdefault((frm, to), total + i)
        lights.append((tid, total, len(links)))
        total += len(links)
    return by_conn, lights, total


def lane_number(lane_id: str) -> int | None:
    _, sep, n = lane_id.rpartition("_")
    if not sep:
        return None
    try:
        return int(n)
    except ValueError:
        return None


class RoadMap:
    """Lanes (index order = SUMO's lane id order, as the bridge uploads them) and their index."""

    def __init__(self, lanes: list[RawLane], tls: dict[str, list[list[tuple[str, str, str]]]]):
        self.index: dict[str, int] = {l.id: i for i, l in enumerate(lanes)}
        self.names = [l.id for l in lanes]
        self.slot_of, self.lights, self.total_slots = signal_slots(tls)
        n = len(lanes)
        self.n = n
        #: SUMO's lane length (the bridge's `lengths`, used for arrivals), f32.
        self.sumo_length = np.array([l.length for l in lanes], dtype=np.float32)
        self.internal = np.array([l.id.startswith(":") for l in lanes], dtype=bool)
        self.speed_limit = np.array([l.speed_limit for l in lanes], dtype=np.float32)
        self.width = np.array([l.width for l in lanes], dtype=np.float32)
        # Successors: the via lane when the connection has one, else the approached lane.
        #: per lane: [(successor lane, slot, priority)] in upload order.
        self.succ: list[list[tuple[int, int, bool]]] = []
        #: per lane: {successor lane: slot} (first connection wins, as `Lane::link_to`).
        self.link_slot: list[dict[int, int]] = []
        #: (lane, approached lane) → the internal lane of their connection (`RoadMap::via`).
        self.via: dict[tuple[int, int], int] = {}
        for i, l in enumerate(lanes):
            out = []
            for to, via, prio in l.links:
                nxt = via if via else to
                j = self.index.get(nxt)
                if j is None:
                    continue
                if via and to in self.index:
                    self.via[(i, self.index[to])] = j
                out.append((j, self.slot_of.get((l.id, to), NONE_U32), bool(prio)))
            self.succ.append(out)
            d: dict[int, int] = {}
            for j, slot, _ in out:
                d.setdefault(j, slot)
            self.link_slot.append(d)
        # The same as sorted keys (lane * n + successor), for vectorised look-ups.
        lk = sorted((i * n + j, s) for i, d in enumerate(self.link_slot) for j, s in d.items())
        self._link_keys = np.array([k for k, _ in lk], dtype=np.int64)
        self._link_slots = np.array([s for _, s in lk], dtype=np.int64)
        #: the first successor with a signal slot (the featurizer's fallback when no next lane).
        self.first_slot = np.array(
            [next((s for _, s, _ in su if s != NONE_U32), NONE_U32) for su in self.succ], dtype=np.int64
        )
        #: `Path::follow`'s fallback successor: the first with priority, else the first.
        self.default_next = [
            next((j for j, _, p in su if p), su[0][0] if su else None) for su in self.succ
        ]
        by_edge: dict[str, dict[int, int]] = {}
        for i, l in enumerate(lanes):
            k = lane_number(l.id)
            if k is not None:
                by_edge.setdefault(l.edge, {})[k] = i
        self.left = np.full(n, -1, dtype=np.int64)
        self.right = np.full(n, -1, dtype=np.int64)
        for i, l in enumerate(lanes):
            k = lane_number(l.id)
            same = by_edge.get(l.edge)
            if k is None or same is None:
                continue
            if k + 1 in same:
                self.left[i] = same[k + 1]
            if k >= 1 and k - 1 in same:
                self.right[i] = same[k - 1]
        # Centrelines: f32 points, repeated points (within 1 mm) dropped, arc lengths summed in f32.
        pts_list = []
        for l in lanes:
            kept: list[np.ndarray] = []
            for x, y in l.shape:
                p = np.array([x, y], dtype=np.float32)
                if not kept:
                    kept.append(p)
                    continue
                d = p - kept[-1]
                if np.sqrt(d[0] * d[0] + d[1] * d[1]) > f32(1e-3):
                    kept.append(p)
            if len(kept) < 2:
                raise ValueError(f"lane {l.id} has {len(kept)} centreline points; at least 2 are needed")
            pts_list.append(np.stack(kept))
        self.npts = np.array([len(p) for p in pts_list], dtype=np.int64)
        smax = int(self.npts.max())
        self.pts = np.zeros((n, smax, 2), dtype=np.float32)
        self.cum = np.full((n, smax), np.inf, dtype=np.float32)
        for i, p in enumerate(pts_list):
            self.pts[i, : len(p)] = p
            c = [f32(0.0)]
            for k in range(1, len(p)):
                d = p[k] - p[k - 1]
                c.append(f32(c[-1] + np.sqrt(d[0] * d[0] + d[1] * d[1])))
            self.cum[i, : len(p)] = c
        #: the daemon's lane length: the centreline's arc length, f32.
        self.length = self.cum[np.arange(n), self.npts - 1].copy()
        # All arc lengths in one increasing f64 array (lane i's offset by i * 1e6 m, exact for
        # f32 values), so that `at` finds segments with one searchsorted.
        self._cum_start = np.concatenate([[0], np.cumsum(self.npts)[:-1]]).astype(np.int64)
        self._cum_flat = np.concatenate(
            [i * 1e6 + self.cum[i, : self.npts[i]].astype(np.float64) for i in range(n)])
        self._build_grid()

    # ---- geometry over many (lane, s) pairs -------------------------------------------------

    def at(self, lanes: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`Lane::at`: point and unit direction at arc length `s` (clamped), elementwise.

        `lanes` and `s` broadcast to one shape `S`; returns two arrays of shape `S + (2,)`."""
        lanes, s = np.broadcast_arrays(np.asarray(lanes, dtype=np.int64), np.asarray(s, dtype=np.float32))
        s = np.clip(s, f32(0.0), self.length[lanes])
        n = self.npts[lanes]
        # i = number of arc lengths <= s, minus one: `binary_search_by` as `Lane::at` uses it.
        i = np.searchsorted(self._cum_flat, lanes * 1e6 + s.astype(np.float64), side="right") - 1
        i = np.minimum(np.maximum(i - self._cum_start[lanes], 0), n - 2)
        a = self.pts[lanes, i]
        b = self.pts[lanes, i + 1]
        seg = b - a
        c0 = self.cum[lanes, i]
        c1 = self.cum[lanes, i + 1]
        ln = c1 - c0
        ok = ln > f32(1e-6)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(ok[..., None], seg / ln[..., None], np.array([1.0, 0.0], dtype=np.float32))
        p = a + d * (s - c0)[..., None]
        return p.astype(np.float32), d.astype(np.float32)

    def project(self, lanes: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`Lane::project` for N (lane, point) pairs: (arc length, signed lateral offset, distance)."""
        lanes = np.asarray(lanes, dtype=np.int64)
        p = np.asarray(p, dtype=np.float32)
        if lanes.size == 0:
            z = np.zeros(0, dtype=np.float32)
            return z, z.copy(), z.copy()
        smax = int(self.npts[lanes].max())
        pts = self.pts[lanes, :smax]  # (N, S, 2)
        a = pts[:, :-1]
        seg = pts[:, 1:] - a
        len2 = seg[..., 0] * seg[..., 0] + seg[..., 1] * seg[..., 1]
        pa = p[:, None, :] - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (pa[..., 0] * seg[..., 0] + pa[..., 1] * seg[..., 1]) / len2
        t = np.where(len2 > f32(1e-9), np.clip(t, f32(0.0), f32(1.0)), f32(0.0)).astype(np.float32)
        q = a + seg * t[..., None]
        dq = p[:, None, :] - q
        d = np.sqrt(dq[..., 0] * dq[..., 0] + dq[..., 1] * dq[..., 1])
        valid = np.arange(smax - 1)[None, :] < (self.npts[lanes] - 1)[:, None]
        d = np.where(valid, d, np.float32(np.inf))
        j = np.argmin(d, axis=1)
        r = np.arange(len(lanes))
        dj = d[r, j]
        sj, pj = seg[r, j], pa[r, j]
        cross = sj[:, 0] * pj[:, 1] - sj[:, 1] * pj[:, 0]
        lat = np.where(cross >= 0, dj, -dj).astype(np.float32)
        s = (self.cum[lanes, j] + t[r, j] * np.sqrt(len2[r, j])).astype(np.float32)
        return s, lat, dj.astype(np.float32)

    def link_slot_of(self, lanes: np.ndarray, nexts: np.ndarray) -> np.ndarray:
        """The signal slot of the connection `lanes` -> `nexts` (NONE_U32 if none or unsignalled)."""
        key = np.asarray(lanes, np.int64) * self.n + np.asarray(nexts, np.int64)
        i = np.minimum(np.searchsorted(self._link_keys, key), max(len(self._link_keys) - 1, 0))
        if len(self._link_keys) == 0:
            return np.full(key.shape, NONE_U32, dtype=np.int64)
        return np.where(self._link_keys[i] == key, self._link_slots[i], NONE_U32)

    # ---- the grid ----------------------------------------------------------------------------

    @staticmethod
    def cell_of(x: np.float32, y: np.float32) -> tuple[int, int]:
        return (int(math.floor(f32(x) / CELL)), int(math.floor(f32(y) / CELL)))

    def _build_grid(self) -> None:
        grid: dict[tuple[int, int], list[int]] = {}
        for i in range(self.n):
            length = self.length[i]
            steps = int(math.ceil(f32(length / f32(0.5 * CELL)))) + 1
            ks = np.arange(steps + 1, dtype=np.float32)
            s = (length * ks) / f32(steps)
            p, _ = self.at(np.full(len(s), i), s)
            for x, y in p:
                cell = grid.setdefault(self.cell_of(x, y), [])
                if i not in cell:
                    cell.append(i)
        self.grid = grid
        self._near_cache: dict[tuple[int, int, int], list[int]] = {}
        self._near_arrays: dict[tuple[int, int, int], np.ndarray] = {}

    def lanes_near(self, x: np.float32, y: np.float32, radius: float) -> list[int]:
        """`MapIndex::lanes_near`: lanes with a grid cell within `radius`, each once, in the daemon's
        order (cells by dx then dy, lanes of a cell in index order)."""
        cx, cy = self.cell_of(x, y)
        r = int(math.ceil(f32(radius) / CELL))
        key = (cx, cy, r)
        hit = self._near_cache.get(key)
        if hit is not None:
            return hit
        out: list[int] = []
        seen: set[int] = set()
        for dx in range(-r, r + 1):
            for dy in range(-r, r + 1):
                for l in self.grid.get((cx + dx, cy + dy), ()):
                    if l not in seen:
                        seen.add(l)
                        out.append(l)
        self._near_cache[key] = out
        return out

    def lanes_near_array(self, x: np.float32, y: np.float32, radius: float) -> np.ndarray:
        """`lanes_near` as an int64 array (cached per cell)."""
        cx, cy = self.cell_of(x, y)
        key = (cx, cy, int(math.ceil(f32(radius) / CELL)))
        hit = self._near_arrays.get(key)
        if hit is None:
            hit = self._near_arrays[key] = np.array(self.lanes_near(x, y, radius), dtype=np.int64)
        return hit

    def runs_along(self, lanes: np.ndarray, s: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """`Lane::runs_along`: whether each lane runs within 60 deg of `heading` on some segment
        within `ALONG_WINDOW` of arc length `s` (elementwise over 1-D arrays)."""
        lanes = np.asarray(lanes, dtype=np.int64)
        s = np.asarray(s, dtype=np.float32)
        seg = self.pts[lanes, 1:] - self.pts[lanes, :-1]  # (N, S-1, 2)
        c0 = self.cum[lanes, :-1]
        c1 = self.cum[lanes, 1:]
        h = np.asarray(heading, dtype=np.float32)
        dot = seg[..., 0] * np.cos(h)[:, None] + seg[..., 1] * np.sin(h)[:, None]
        valid = np.arange(seg.shape[1])[None, :] < (self.npts[lanes] - 1)[:, None]
        # Past a lane's last point `cum` is padded with inf: those segments are not valid.
        with np.errstate(invalid="ignore", divide="ignore"):
            ln = c1 - c0
            along = (ln > f32(1e-6)) & (c1 >= (s - ALONG_WINDOW)[:, None]) & (c0 <= (s + ALONG_WINDOW)[:, None]) \
                & (dot / ln > f32(0.5))
        return (along & valid).any(axis=1)

    def match_lane(self, x: np.float32, y: np.float32, heading: np.float32, max_dist: float) -> int | None:
        """`MapIndex::match_lane`: the nearest lane within `max_dist` running within 60 deg of
        `heading` near the point (`runs_along`)."""
        cand = np.array(self.lanes_near(x, y, max_dist), dtype=np.int64)
        if cand.size == 0:
            return None
        p = np.tile(np.array([x, y], dtype=np.float32), (len(cand), 1))
        s, _, d = self.project(cand, p)
        along = self.runs_along(cand, s, np.full(len(cand), heading, dtype=np.float32))
        ok = (d <= f32(max_dist)) & along
        if not ok.any():
            return None
        dd = np.where(ok, d, np.float32(np.inf))
        return int(cand[int(np.argmin(dd))])
