"""hilod's scene side in numpy: the session's ingest (lane matching, validation, history rings;
`daemon/src/scene/session.rs`), each agent's path (`scene/path.rs`), the featurizer
(`scene/featurizer.rs`, schema `hilo.features.v1`) and the part of the rule-based command policy
the baseline uses (`planner/rules.rs`: the free-road branch, `waypoints()`/`ramp()` exactly).

Everything a tensor is made from is float32 and follows the daemon's order of operations; the
per-agent parts that are inherently sequential (following a route lane by lane) are plain Python
loops, the rest is vectorised over the agents of the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .roadmap import RoadMap
from .schema import (ACCELERATE, D_MAP, D_NBR, D_PT, KEEP, K, L, L_SPACING, M, MAP_RADIUS,
                     NBR_RADIUS, NONE_U32, ROUTE_LANES, SIGNAL_GREEN, SIGNAL_GREEN_MINOR, SIGNAL_RED,
                     SIGNAL_YELLOW, T_H, W, W_DT)

f32 = np.float32
INF = np.float32(np.inf)
NBR_CELL = np.float32(25.0)  # neighbors.rs grid cell, m

OFF_LANE_MATCH = 6.0  # session.rs: how far an off-lane agent may be from a lane, m
MAX_PATH_LANES = 8  # path.rs
SAMPLE_STEP = f32(2.0)  # path.rs `Samples`
MAX_SAMPLES = 48
RAMP_UP = f32(1.5)  # rules.rs
RAMP_DOWN = f32(3.0)
CURVE_LATERAL_ACCEL = f32(3.0)  # situation.rs
CURVE_DECEL = f32(2.0)


@dataclass
class Agents:
    """The agents of one step request (`AgentState` rows, in request order)."""

    id: np.ndarray  # int64 (B,)
    x: np.ndarray  # f32 (B,), front bumper centre
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray  # int64 (B,), NONE_U32 when off any lane
    lane_pos: np.ndarray
    route: np.ndarray  # int64 (B, ROUTE_LANES)
    route_len: np.ndarray  # int64 (B,)
    controlled: np.ndarray  # bool (B,)

    def __len__(self) -> int:
        return len(self.id)

    def take(self, rows: np.ndarray) -> "Agents":
        return Agents(**{k: v[rows] for k, v in self.__dict__.items()})


def horizon(speed: np.ndarray) -> np.ndarray:
    """`situation::horizon`: look-ahead along the path, m."""
    return np.clip(speed * f32(4.0) + f32(25.0), f32(30.0), f32(80.0)).astype(np.float32)


#: `situation::STOP_HORIZON`: least look-ahead for stop lines, m.
STOP_HORIZON = f32(50.0)


def track_length(speed: np.ndarray) -> np.ndarray:
    """`Tracks::build`: how far each agent's path and its samples reach (the look-ahead + 10 m, at
    least the stop-line look-ahead + 10 m), m."""
    return np.maximum(horizon(speed) + f32(10.0), STOP_HORIZON + f32(10.0)).astype(np.float32)


class Session:
    """A session's state: the map and each agent's history ring (`session.rs`).

    History: the last `T_H` states per agent id; a step missed restarts it; an agent absent (or
    refused) in a step loses its history, as the daemon frees its slot."""

    def __init__(self, roadmap: RoadMap):
        self.map = roadmap
        self.step = -1
        self._slot: dict[int, int] = {}
        self._free: list[int] = []
        self._cap = 0
        self.hist = np.zeros((0, T_H, 6), dtype=np.float32)  # ring: x, y, heading, speed, accel, yaw
        self.start = np.zeros(0, dtype=np.int64)  # first step of the current continuous history
        self.last = np.zeros(0, dtype=np.int64)

    def _grow(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap, 256)
        self.hist = np.concatenate([self.hist, np.zeros((cap - self._cap, T_H, 6), np.float32)])
        self.start = np.concatenate([self.start, np.full(cap - self._cap, -10, np.int64)])
        self.last = np.concatenate([self.last, np.full(cap - self._cap, -10, np.int64)])
        self._free.extend(range(cap - 1, self._cap - 1, -1))
        self._cap = cap

    def ingest(self, step: int, a: Agents) -> tuple[Agents, np.ndarray]:
        """Takes in one step: returns the agents as the daemon sees them (lanes matched) and the
        mask of agents it accepts (the others are refused and get no row)."""
        m = self.map
        a = Agents(**{k: v.copy() for k, v in a.__dict__.items()})
        fin = np.isfinite(a.x) & np.isfinite(a.y) & np.isfinite(a.heading)
        # Off any lane: the nearest lane going its way.
        for i in np.flatnonzero((a.lane == NONE_U32) & fin):
            l = m.match_lane(a.x[i], a.y[i], a.heading[i], OFF_LANE_MATCH)
            a.lane[i] = NONE_U32 if l is None else l
        # A lane running against the heading (nowhere near the projection going its way) is
        # replaced by the best lane going its way.
        on = np.flatnonzero((a.lane < m.n) & fin)
        if on.size:
            s, _, _ = m.project(a.lane[on], np.stack([a.x[on], a.y[on]], 1))
            along = m.runs_along(a.lane[on], s, a.heading[on])
            for i in on[~along]:
                l = m.match_lane(a.x[i], a.y[i], a.heading[i], OFF_LANE_MATCH)
                if l is not None:
                    a.lane[i] = l
                    a.route_len[i] = 0
        ok = validate(a, m.n)
        # History rings.
        self.step = step
        ids = a.id
        self._grow(len(self._slot) + int(ok.sum()))
        seen = set()
        slots = np.full(len(a), -1, dtype=np.int64)
        for i in np.flatnonzero(ok):
            aid = int(ids[i])
            s = self._slot.get(aid)
            if s is None:
                s = self._free.pop()
                self._slot[aid] = s
                self.last[s] = -10
            slots[i] = s
            seen.add(aid)
        for aid in [k for k in self._slot if k not in seen]:
            self._free.append(self._slot.pop(aid))
        sl = slots[ok]
        restart = self.last[sl] != step - 1
        self.start[sl[restart]] = step
        self.last[sl] = step
        snap = np.stack([a.x, a.y, a.heading, a.speed, a.accel, a.yaw_rate], 1)[ok]
        self.hist[sl, step % T_H] = snap
        self.slots = slots
        #: the history slot of each accepted agent, in row order
        self.slots_of_rows = sl
        return a, ok

    def history(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States of `slots`, oldest first: (B, T_H, 6) and validity (B, T_H)."""
        steps = self.step - (T_H - 1) + np.arange(T_H)
        valid = steps[None, :] >= self.start[slots][:, None]
        return self.hist[slots[:, None], steps[None, :] % T_H], valid


def validate(a: Agents, lanes: int) -> np.ndarray:
    """`session.rs` `validate`: which agents the daemon accepts."""
    ok = np.ones(len(a), dtype=bool)
    for v in (a.x, a.y, a.heading, a.speed, a.accel, a.yaw_rate, a.length, a.width, a.lane_pos):
        ok &= np.isfinite(v)
    ok &= (np.abs(a.x) <= 1e7) & (np.abs(a.y) <= 1e7)
    ok &= (a.speed >= 0) & (a.speed <= 100)
    ok &= (a.length > 0) & (a.length < 50) & (a.width > 0) & (a.width < 10)
    ok &= a.lane < lanes
    n = np.minimum(a.route_len, ROUTE_LANES)
    bad_route = (a.route >= lanes) & (np.arange(ROUTE_LANES)[None, :] < n[:, None])
    ok &= ~bad_route.any(1)
    return ok


@dataclass
class Paths:
    """Each agent's `Path` (lanes to follow from `s0` on the first), padded to MAX_PATH_LANES."""

    lanes: np.ndarray  # int64 (B, 8)
    n: np.ndarray  # int64 (B,)
    s0: np.ndarray  # f32 (B,)

    def at(self, m: RoadMap, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`Path::at` for (B, Q) distances ahead of each start: points and directions (B, Q, 2)."""
        rest = np.maximum(np.asarray(s, np.float32), f32(0.0)) + self.s0[:, None]
        lens = m.length[self.lanes]  # (B, 8)
        pick = np.full(rest.shape, -1, dtype=np.int64)
        local = np.zeros(rest.shape, dtype=np.float32)
        for i in range(MAX_PATH_LANES):
            here = (pick < 0) & ((rest <= lens[:, i : i + 1]) | (i + 1 == self.n[:, None])) & (i < self.n[:, None])
            pick[here] = i
            local[here] = rest[here]
            rest = (rest - lens[:, i : i + 1]).astype(np.float32)
        lane = np.take_along_axis(self.lanes, pick, 1)
        return m.at(lane, local)

    def length(self, m: RoadMap) -> np.ndarray:
        """`Path::length`: total length ahead of the start (lane lengths summed in f32)."""
        lens = np.where(np.arange(MAX_PATH_LANES)[None, :] < self.n[:, None], m.length[self.lanes], f32(0.0))
        tot = np.zeros(len(self.n), dtype=np.float32)
        for i in range(MAX_PATH_LANES):
            tot = (tot + lens[:, i]).astype(np.float32)
        return (tot - self.s0).astype(np.float32)


def follow(m: RoadMap, lane: int, s0: np.float32, route: list[int], min_len: np.float32) -> list[int]:
    """`Path::follow`: the route's lanes while each is reachable from the previous one, then the
    first successor (priority first), until `min_len` metres are covered or 8 lanes are in."""
    path = [lane]
    length = f32(m.length[lane] - s0)
    last = lane
    it = iter([r for r in route if r != NONE_U32 and r < m.n])
    on_route = True
    while len(path) < MAX_PATH_LANES and length < min_len:
        nxt = None
        if on_route:
            r = next(it, None)
            if r is not None and r in m.link_slot[last]:
                nxt = r
            else:
                on_route = False
        if nxt is None:
            nxt = m.default_next[last]
        if nxt is None:
            break
        path.append(nxt)
        length = f32(length + m.length[nxt])
        last = nxt
    return path


def agent_paths(m: RoadMap, a: Agents) -> Paths:
    """`Tracks::build` / `Path::of_agent` with the look-ahead the daemon uses (`track_length`)."""
    b = len(a)
    s0, _, _ = m.project(a.lane, np.stack([a.x, a.y], 1)) if b else (np.zeros(0, np.float32),) * 3
    min_len = track_length(a.speed)
    lanes = np.zeros((b, MAX_PATH_LANES), dtype=np.int64)
    n = np.zeros(b, dtype=np.int64)
    rl = np.minimum(a.route_len, ROUTE_LANES)
    for i in range(b):
        p = follow(m, int(a.lane[i]), s0[i], a.route[i, : rl[i]].tolist(), min_len[i])
        lanes[i, : len(p)] = p
        n[i] = len(p)
    return Paths(lanes, n, s0.astype(np.float32))


def frame_points(x0, y0, c, s, px, py):
    """`Frame::point`: world points in each agent's frame (origin front bumper, +x heading)."""
    dx = px - x0
    dy = py - y0
    return c * dx + s * dy, -s * dx + c * dy


def curve_speed(pts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """`Samples::curve_speed(CURVE_LATERAL_ACCEL, 2.0)` for (B, MAX_SAMPLES, 2) samples of which `n` are valid."""
    b = len(n)
    v = np.full(b, INF, dtype=np.float32)
    for k in range(2, MAX_SAMPLES - 2):
        live = k < n - 2
        if not live.any():
            break
        d1 = pts[:, k] - pts[:, k - 2]
        d2 = pts[:, k + 2] - pts[:, k]
        cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        dot = d1[:, 0] * d2[:, 0] + d1[:, 1] * d2[:, 1]
        turn = np.abs(np.arctan2(cross, dot))
        kappa = turn / (f32(2.0) * SAMPLE_STEP)
        curved = live & (kappa > f32(1e-3))
        with np.errstate(divide="ignore"):
            v_here = np.sqrt(CURVE_LATERAL_ACCEL / kappa)
        dist = f32(k) * SAMPLE_STEP
        cand = np.sqrt(v_here * v_here + f32(2.0) * CURVE_DECEL * dist)
        v = np.where(curved, np.minimum(v, cand), v).astype(np.float32)
    return v


def ramp(v0: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`rules::ramp`: distances (B, W) of the waypoints, one per 0.2 s, ramping the speed from
    `v0` towards `target` at +1.5 / -3 m/s^2 (4 sub-steps per waypoint)."""
    v = v0.astype(np.float32).copy()
    s = np.zeros_like(v)
    out = np.zeros((len(v), W), dtype=np.float32)
    sub = 4
    dt = f32(W_DT / f32(sub))
    for w in range(W):
        for _ in range(sub):
            dv = target - v
            acc = np.where(dv >= 0, np.minimum(dv, RAMP_UP * dt), np.maximum(dv, -RAMP_DOWN * dt))
            v1 = np.maximum(v + acc, f32(0.0)).astype(np.float32)
            s = (s + f32(0.5) * (v + v1) * dt).astype(np.float32)
            v = v1
        out[:, w] = s
    return out


@dataclass
class Commands:
    """One command per agent row: manoeuvre, target speed, W_ref in world coordinates, valid."""

    maneuver: np.ndarray  # int64 (B,)
    target_speed: np.ndarray  # f32 (B,)
    waypoints: np.ndarray  # f32 (B, W, 2), world
    valid: np.ndarray  # bool (B,)


def keep_commands(m: RoadMap, a: Agents, paths: Paths) -> Commands:
    """The command a user would give every vehicle: keep to the route at the lane's speed limit.

    Ported from `rules::decide`'s free-road branch exactly: the target is the situation's speed
    limit (the lane's limit lowered for the curves of the path ahead, `Samples::curve_speed`, at
    least 1 m/s), the manoeuvre `accelerate` below 85 % of it and `keep` otherwise, and W_ref is
    `rules::waypoints(map, path, v, target, None)`. Leaders, red lights, give-way points and lane
    changes (the other branches of the rules) are not looked at."""
    b = len(a)
    h = track_length(a.speed)
    total = np.maximum(np.minimum(paths.length(m), h), f32(0.0))
    n = np.minimum(np.floor(total / SAMPLE_STEP).astype(np.int64) + 1, MAX_SAMPLES)
    ks = np.arange(MAX_SAMPLES, dtype=np.float32)[None, :] * SAMPLE_STEP
    samples, _ = paths.at(m, np.broadcast_to(ks, (b, MAX_SAMPLES)))
    limit = np.maximum(np.minimum(m.speed_limit[a.lane], curve_speed(samples, n)), f32(1.0)).astype(np.float32)
    maneuver = np.where(a.speed < f32(0.85) * limit, ACCELERATE, KEEP).astype(np.int64)
    wp, _ = paths.at(m, ramp(a.speed, limit))
    return Commands(maneuver, limit, wp, np.ones(b, dtype=bool))


def _one_hot(state: np.ndarray) -> np.ndarray:
    out = np.zeros(state.shape + (3,), dtype=np.float32)
    out[..., 0] = state == SIGNAL_RED
    out[..., 1] = state == SIGNAL_YELLOW
    out[..., 2] = (state == SIGNAL_GREEN) | (state == SIGNAL_GREEN_MINOR)
    return out


def featurize(sess: Session, a: Agents, paths: Paths, signals: np.ndarray, cmd: Commands,
              debug: bool = False) -> dict[str, np.ndarray]:
    """`Featurizer::build` for one session: the model inputs for the accepted agents `a` (rows in
    request order), their `paths`, this step's signal codes and their commands.

    With `debug`, also the first K + 8 neighbours and M + 8 polylines with their ranking keys
    (`nbr_{key,idx,feat}_ext`, `map_{key,pts,attr}_ext`; a polyline's key is -1 + k*1e-3 for the
    k-th path lane, else its distance): the daemon orders exactly equal keys by an unstable
    selection when there are more candidates than K or M, so a comparison needs the tie groups
    and the candidates just past the cut, and the number of candidates (`nbr_count`, `map_count`)."""
    m = sess.map
    b = len(a)
    c = np.cos(a.heading).astype(np.float32)
    s = np.sin(a.heading).astype(np.float32)
    out: dict[str, np.ndarray] = {}

    # History, oldest first.
    hist, valid = sess.history(sess.slots_of_rows)
    hx, hy = frame_points(a.x[:, None], a.y[:, None], c[:, None], s[:, None], hist[..., 0], hist[..., 1])
    dh = hist[..., 2] - a.heading[:, None]
    ah = np.stack([hx, hy, np.cos(dh), np.sin(dh), hist[..., 3], hist[..., 4], hist[..., 5],
                   np.ones_like(hx)], -1).astype(np.float32)
    out["agent_hist"] = np.where(valid[..., None], ah, f32(0.0)).astype(np.float32)
    out["agent_attr"] = np.stack([a.length, a.width, m.speed_limit[a.lane], a.controlled.astype(np.float32)],
                                 1).astype(np.float32)

    # Neighbours: nearest first within 50 m (front bumper to front bumper); padding = itself.
    # Equal distances keep the daemon's candidate order: the agent grid's cells (25 m) by dx then
    # dy, agents of a cell in row order (`AgentGrid::near`).
    ext = 8 if debug else 0
    kx = K + ext
    dx = a.x[None, :] - a.x[:, None]
    dy = a.y[None, :] - a.y[:, None]
    d = np.sqrt(dx * dx + dy * dy)
    d[np.arange(b), np.arange(b)] = INF
    d = np.where(d <= NBR_RADIUS, d, INF).astype(np.float32)
    cx = np.floor(a.x / NBR_CELL).astype(np.int64)
    cy = np.floor(a.y / NBR_CELL).astype(np.int64)
    cell_rank = (np.clip(cx[None, :] - cx[:, None] + 2, 0, 4) * 5 + np.clip(cy[None, :] - cy[:, None] + 2, 0, 4))
    key = (d.view(np.int32).astype(np.int64) << 24) | (cell_rank * b + np.arange(b)[None, :])
    kk = min(kx, b)
    part = np.argpartition(key, kk - 1, axis=1)[:, :kk] if b > kx else np.broadcast_to(np.arange(b), (b, b)).copy()
    o = np.argsort(np.take_along_axis(key, part, 1), axis=1)
    nb = np.take_along_axis(part, o, 1)[:, :kk]
    nd = np.take_along_axis(d, nb, 1)
    nvalid = np.isfinite(nd)
    px, py = frame_points(a.x[:, None], a.y[:, None], c[:, None], s[:, None], a.x[nb], a.y[nb])
    dh = a.heading[nb] - a.heading[:, None]
    cd, sd = np.cos(dh), np.sin(dh)
    nf = np.stack([px, py, cd, sd, a.speed[nb] * cd, a.speed[nb] * sd, a.length[nb], np.ones_like(px)], -1)
    nbr_idx = np.repeat(np.arange(b, dtype=np.int64)[:, None], kx, 1)
    nbr_idx[:, :kk] = np.where(nvalid, nb, nbr_idx[:, :kk])
    nbr_feat = np.zeros((b, kx, D_NBR), dtype=np.float32)
    nbr_feat[:, :kk] = np.where(nvalid[..., None], nf, f32(0.0))
    out["nbr_idx"] = np.ascontiguousarray(nbr_idx[:, :K])
    out["nbr_feat"] = np.ascontiguousarray(nbr_feat[:, :K])
    if debug:
        nkey = np.full((b, kx), INF, dtype=np.float32)
        nkey[:, :kk] = nd
        out["nbr_key_ext"], out["nbr_idx_ext"], out["nbr_feat_ext"] = nkey, nbr_idx, nbr_feat
        out["nbr_count"] = np.isfinite(d).sum(1)

    # Lanes: the path first (key -1 + k*1e-3), then the others within 40 m by distance, in the
    # daemon's candidate order (`MapIndex::lanes_near`) where distances are equal.
    kidx = np.arange(MAX_PATH_LANES)
    on_path = kidx[None, :] < paths.n[:, None]
    prow = np.repeat(np.arange(b), paths.n)
    pk = np.concatenate([kidx[:n] for n in paths.n]) if b else np.zeros(0, np.int64)
    near = [m.lanes_near_array(a.x[i], a.y[i], MAP_RADIUS) for i in range(b)]
    counts = np.array([len(x) for x in near], dtype=np.int64)
    cand = np.concatenate(near) if b else np.zeros(0, np.int64)
    crow = np.repeat(np.arange(b), counts)
    corder = np.arange(len(cand)) - np.repeat(np.cumsum(counts) - counts, counts) + MAX_PATH_LANES
    mine = ((cand[:, None] == paths.lanes[crow]) & on_path[crow]).any(1)
    cand, crow, corder = cand[~mine], crow[~mine], corder[~mine]
    sp, _, dp = m.project(cand, np.stack([a.x[crow], a.y[crow]], 1))
    close = dp <= MAP_RADIUS
    rows = np.concatenate([prow, crow[close]])
    lanes = np.concatenate([paths.lanes[prow, pk], cand[close]])
    keys = np.concatenate([(f32(-1.0) + pk.astype(np.float32) * f32(1e-3)).astype(np.float32), dp[close]])
    s0s = np.concatenate([np.where(pk == 0, paths.s0[prow], f32(0.0)).astype(np.float32), sp[close]])
    order = np.concatenate([pk, corder[close]])
    srt = np.lexsort((order, keys, rows))
    rows, lanes, keys, s0s = rows[srt], lanes[srt], keys[srt], s0s[srt]
    first = np.searchsorted(rows, np.arange(b))
    rank = np.arange(len(rows)) - first[rows]
    mx = M + ext
    chosen = rank < mx
    cr, cm, cl, cs = rows[chosen], rank[chosen], lanes[chosen], s0s[chosen]
    if debug:
        key_out = np.full((b, mx), INF, dtype=np.float32)
        key_out[cr, cm] = keys[chosen]
        out["map_key_ext"] = key_out
        out["map_count"] = np.bincount(rows, minlength=b)
    ks = cs[:, None] + np.arange(L, dtype=np.float32)[None, :] * L_SPACING
    p, dd = m.at(np.broadcast_to(cl[:, None], ks.shape), ks)
    qx, qy = frame_points(a.x[cr, None], a.y[cr, None], c[cr, None], s[cr, None], p[..., 0], p[..., 1])
    ux = c[cr, None] * dd[..., 0] + s[cr, None] * dd[..., 1]
    uy = -s[cr, None] * dd[..., 0] + c[cr, None] * dd[..., 1]
    map_pts = np.zeros((b, mx, L, D_PT), dtype=np.float32)
    map_pts[cr, cm] = np.stack([qx, qy, ux, uy], -1)
    out["map_pts"] = np.ascontiguousarray(map_pts[:, :M])
    # Signal at each polyline's end toward the route: for a path lane the connection to the next
    # path lane, otherwise (and for the path's last lane) the first signalled connection.
    pos = np.full(len(cr), -1, dtype=np.int64)
    for k in range(MAX_PATH_LANES):
        hit = (pos < 0) & (k < paths.n[cr]) & (paths.lanes[cr, k] == cl)
        pos[hit] = k
    has_next = (pos >= 0) & (pos + 1 < paths.n[cr])
    nxt_lane = paths.lanes[cr, np.minimum(pos + 1, MAX_PATH_LANES - 1)]
    slot = np.where(has_next, m.link_slot_of(cl, nxt_lane), m.first_slot[cl])
    state = np.zeros(len(cr), dtype=np.int64)
    good = (slot != NONE_U32) & (slot < len(signals))
    state[good] = signals[slot[good]]
    oh = _one_hot(state)
    map_attr = np.zeros((b, mx, D_MAP), dtype=np.float32)
    map_attr[cr, cm] = np.concatenate(
        [m.speed_limit[cl, None], m.width[cl, None], (pos >= 0)[:, None].astype(np.float32), oh,
         (cl == a.lane[cr])[:, None].astype(np.float32), np.ones((len(cr), 1), np.float32)], 1)
    out["map_attr"] = np.ascontiguousarray(map_attr[:, :M])
    if debug:
        out["map_pts_ext"], out["map_attr_ext"] = map_pts, map_attr

    # The command, its waypoints in the agent frame.
    v = cmd.valid
    out["cmd_maneuver"] = np.where(v, cmd.maneuver, 0).astype(np.int64)
    wx, wy = frame_points(a.x[:, None], a.y[:, None], c[:, None], s[:, None], cmd.waypoints[..., 0],
                         cmd.waypoints[..., 1])
    out["cmd_waypoints"] = np.where(v[:, None, None], np.stack([wx, wy], -1), f32(0.0)).astype(np.float32)
    out["cmd_attr"] = np.where(v[:, None], np.stack([cmd.target_speed, np.ones(b, np.float32)], 1),
                               f32(0.0)).astype(np.float32)
    return out
