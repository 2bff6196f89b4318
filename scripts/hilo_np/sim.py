"""The SUMO side of the baseline, through TraCI: what `hilo-sumo` does with libsumo
(`bridge/src/sumo.rs`: start options, reads, routes, signals, placements; `bridge/src/scene.rs`:
the per-vehicle tracks that become request rows; `bridge/src/control.rs`: the bicycle model step,
the remap rule; `wire/src/kinematics.rs`).

Vehicle states are read with one TraCI variable subscription per vehicle (one
`getAllSubscriptionResults` per step), which is what a TraCI user does for speed: a getter per
value would be one socket round trip each.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumolib
import traci
import traci.constants as tc

from .features import Agents
from .roadmap import RawLane, RoadMap, lane_number
from .schema import NONE_U32, ROUTE_LANES, SIGNAL_OF_CHAR, wrap_angle

f32 = np.float32

SPEED_MODE_DEFAULT = 31
LANE_CHANGE_MODE_DEFAULT = 1621
KEEP_ROUTE_EXACT_ON_ROUTE = 3  # moveToXY: exact position, mapped onto the vehicle's own route
KEEP_ROUTE_EXACT_ANYWHERE = 2  # exact position, any lane (the route is replaced; rerouted after)
REMOVE_ARRIVED = 2
MATCH_THRESHOLD_M = 100.0
JUMP_SLACK_M = f32(5.0)
ARRIVAL_SLACK_M = f32(1.0)
REMAP_AFTER_STEPS = 3
REMAP_RETRY_STEPS = 10
VARS = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_LANE_ID, tc.VAR_LANEPOSITION)

# Kinematic bicycle model limits (wire/src/kinematics.rs).
MAX_ACCEL, MIN_ACCEL, MAX_STEER = f32(4.0), f32(-9.0), f32(0.6)


def output_prefix(out: Path) -> str:
    """`sumo.rs` `output_prefix`: climbs to the root, then into `out`, so that every SUMO output
    (the config's, additional files', the log) lands in `out` and never next to the scenario."""
    p = "../" * 64 + str(out).lstrip("/")
    return p if p.endswith("/") else p + "/"


def sumo_binary() -> str:
    """The `sumo` binary: `$SUMO_HOME/bin/sumo`, else the eclipse-sumo wheel's. (`import libsumo`
    sets an unset SUMO_HOME to the sumo-data package, which has no binaries.)"""
    homes = [os.environ.get("SUMO_HOME", "")]
    try:
        import sumo  # the eclipse-sumo wheel

        homes.append(str(sumo.SUMO_HOME))
    except (ImportError, AttributeError):
        pass
    for home in homes:
        binary = os.path.join(home, "bin", "sumo")
        if home and os.path.isfile(binary):
            return binary
    raise FileNotFoundError(f"no sumo binary under {homes}: install eclipse-sumo (make venv) or set SUMO_HOME")


def sumo_args(config: Path, dt: float, seed: int, out: Path) -> list[str]:
    """`SumoOptions::args` with the TraCI binary of the eclipse-sumo wheel."""
    return [sumo_binary(), "-c", str(Path(config).absolute()), "--step-length", f"{dt}", "--seed", str(seed),
            "--collision.action", "warn", "--collision.check-junctions", "--collision.mingap-factor", "0",
            "--no-step-log", "--log", "sumo.log", "--output-prefix", output_prefix(Path(out).absolute())]


def heading_from_sumo(angle_deg: np.ndarray) -> np.ndarray:
    """`scene.rs`: SUMO's angle (deg clockwise from north) as heading (rad ccw from +x), f32."""
    return wrap_angle(((90.0 - np.asarray(angle_deg, np.float64)) * (np.pi / 180.0)).astype(np.float32))


def sumo_angle(heading: float) -> float:
    """A heading as SUMO's angle in [0, 360)."""
    return (90.0 - float(heading) * (180.0 / np.pi)) % 360.0


def wheelbase(length: np.ndarray) -> np.ndarray:
    return np.maximum(f32(0.6) * length, f32(1.0)).astype(np.float32)


def _round_half_away(v: float) -> float:
    """Rust's `f64::round`: halves away from zero (Python's round() goes to even)."""
    return math.copysign(math.floor(abs(v) + 0.5), v)


def net_origin(boundary) -> tuple[float, float]:
    """The session origin hilo-sumo sends (`Origin::centre_of`): the centre of the network's
    boundary, rounded to whole metres; positions are relative to it."""
    (x0, y0), (x1, y1) = boundary
    return _round_half_away(0.5 * (x0 + x1)), _round_half_away(0.5 * (y0 + y1))


def bicycle_step(x, y, heading, speed, accel, steer, wb, dt):
    """`kinematics::step` in f32, vectorised: the front-axle bicycle model from the front bumper."""
    dt = f32(dt)
    accel = np.clip(accel, MIN_ACCEL, MAX_ACCEL).astype(np.float32)
    steer = np.clip(steer, -MAX_STEER, MAX_STEER).astype(np.float32)
    v1 = np.maximum(speed + accel * dt, f32(0.0)).astype(np.float32)
    vm = f32(0.5) * (speed + v1)
    heading_mid = heading + f32(0.5) * vm * np.sin(steer) / wb * dt
    d = heading_mid + steer
    return ((x + vm * np.cos(d) * dt).astype(np.float32), (y + vm * np.sin(d) * dt).astype(np.float32),
            wrap_angle(heading + vm * np.sin(steer) / wb * dt), v1)


@dataclass
class Track:
    """One vehicle as the bridge tracks it (`scene.rs` `Track`)."""

    agent: int
    sumo_id: str
    controlled: bool
    length: np.float32
    width: np.float32
    x: np.float32 = f32(0)
    y: np.float32 = f32(0)
    heading: np.float32 = f32(0)
    speed: np.float32 = f32(0)
    accel: np.float32 = f32(0)
    yaw_rate: np.float32 = f32(0)
    lane: int = NONE_U32
    lane_pos: np.float32 = f32(0)
    route: list[int] = field(default_factory=lambda: [NONE_U32] * ROUTE_LANES)
    route_len: int = 0
    route_lane: int = NONE_U32
    final_edge: bool = False
    seen_before: bool = False
    off_lane_steps: int = 0
    placed: bool = False
    #: the pose (x, y, heading, speed, accel, yaw rate) hilo placed it at for the next step
    next: tuple | None = None
    remote: bool = False
    reroute_to: str | None = None


class TraciSim:
    """A SUMO simulation driven through TraCI, with the bridge's bookkeeping."""

    def __init__(self, config: Path, seed: int, out: Path, dt: float = 0.1, label: str = "baseline"):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.dt = f32(dt)
        self.label = label
        # SUMO's console (warnings about collisions, teleports) goes to a file in the out folder.
        self._console = open(self.out / "console.log", "w")
        port = sumolib.miscutils.getFreeSocketPort()
        args = sumo_args(config, dt, seed, self.out) + ["--remote-port", str(port)]
        self.proc = subprocess.Popen(args, stdout=self._console, stderr=subprocess.STDOUT)
        # traci prints its connection retries on stdout.
        with contextlib.redirect_stdout(io.StringIO()):
            traci.init(port, numRetries=100, label=label, proc=self.proc, doSwitch=False)
        self.conn = traci.getConnection(label)
        self.origin = net_origin(self.conn.simulation.getNetBoundary())
        self.tracks: dict[str, Track] = {}
        self.order: list[str] = []
        self.next_agent = 1
        self.gone: list[str] = []

    # ---- map ---------------------------------------------------------------------------------

    def local(self, x: float, y: float) -> tuple[float, float]:
        """World → local frame, in float64 (`Origin::local`)."""
        return x - self.origin[0], y - self.origin[1]

    def world(self, x: float, y: float) -> tuple[float, float]:
        """Local frame → world (`Origin::world`)."""
        return x + self.origin[0], y + self.origin[1]

    def road_map(self) -> RoadMap:
        """Every lane (internal ones included) and traffic light, as the bridge uploads them."""
        ln = self.conn.lane
        lanes = []
        for lid in ln.getIDList():
            links = [(lk[0], lk[4], bool(lk[1])) for lk in ln.getLinks(lid, True)]
            shape = [self.local(x, y) for x, y in ln.getShape(lid)]
            lanes.append(RawLane(lid, ln.getEdgeID(lid), ln.getMaxSpeed(lid), ln.getWidth(lid),
                                 ln.getLength(lid), shape, links))
        tl = self.conn.trafficlight
        tls = {t: [list(c) for c in tl.getControlledLinks(t)] for t in tl.getIDList()}
        self.map = RoadMap(lanes, tls)
        return self.map

    # ---- per step ----------------------------------------------------------------------------

    def read(self, controlled: bool) -> None:
        """Reads every vehicle and updates the tracks (`Sumo::read_vehicles` + `Scene::update`)
        and, for vehicles whose lane changed, the route ahead (`Sumo::route_ahead`)."""
        v = self.conn.vehicle
        ids = v.getIDList()
        res = v.getAllSubscriptionResults()
        idx = self.map.index
        dt = self.dt
        now = set(ids)
        self.gone = [s for s in self.tracks if s not in now]
        for s in self.gone:
            del self.tracks[s]
        self.order = list(ids)
        for sid in ids:
            t = self.tracks.get(sid)
            r = res.get(sid)
            if t is None:
                t = Track(self.next_agent, sid, controlled, f32(v.getLength(sid)), f32(v.getWidth(sid)))
                self.next_agent += 1
                self.tracks[sid] = t
            if r is None:
                v.subscribe(sid, VARS)
                r = v.getSubscriptionResults(sid)
            lane = idx.get(r[tc.VAR_LANE_ID], NONE_U32)
            t.placed = t.next is not None
            if t.next is not None:
                t.x, t.y, t.heading, t.speed, t.accel, t.yaw_rate = t.next
                t.next = None
            else:
                px, py = self.local(*r[tc.VAR_POSITION])
                prev_x, prev_y, prev_h, prev_v = t.x, t.y, t.heading, t.speed
                t.x, t.y = f32(px), f32(py)
                t.heading = heading_from_sumo(r[tc.VAR_ANGLE])[()]
                t.speed = f32(r[tc.VAR_SPEED])
                if t.seen_before:
                    t.accel = f32((t.speed - prev_v) / dt)
                    t.yaw_rate = f32(wrap_angle(f32(t.heading - prev_h)) / dt)
                else:
                    t.accel = f32(r[tc.VAR_ACCELERATION])
                    t.yaw_rate = f32(0.0)
            t.lane = lane
            t.lane_pos = f32(r[tc.VAR_LANEPOSITION])
            t.off_lane_steps = t.off_lane_steps + 1 if lane == NONE_U32 else 0
            t.seen_before = True
            if lane != t.route_lane and lane != NONE_U32:
                self._route(t)

    def _best_lane_route(self, t: Track) -> list[int] | None:
        """`Sumo::best_lane_route`: the route ahead from SUMO's best lane of the vehicle's edge when
        that is another lane than its own, else None."""
        if t.lane == NONE_U32:
            return None
        own = self.map.names[t.lane]
        best = self.conn.vehicle.getBestLanes(t.sumo_id)
        mine = next((b for b in best if b[0] == own), None)
        if mine is None or mine[3] == 0:
            return None
        k = lane_number(own)
        target = None if k is None else next((b for b in best if lane_number(b[0]) == k + mine[3]), None)
        if target is None:
            return None
        lanes = [self.map.index[l] for l in target[5] if l in self.map.index]
        out: list[int] = []
        for a, b in zip(lanes, lanes[1:]):
            for l in ([self.map.via[(a, b)]] if (a, b) in self.map.via else []) + [b]:
                if len(out) == ROUTE_LANES:
                    return out
                out.append(l)
        return out or None

    def _route(self, t: Track) -> None:
        """`Sumo::route_ahead`: for each upcoming link the via lane, then the approached lane, from
        SUMO's best lane of the edge."""
        idx = self.map.index
        out: list[int] = self._best_lane_route(t) or []
        links = [] if out else self.conn.vehicle.getNextLinks(t.sumo_id)
        for link in links:
            for lane in (link[4], link[0]):
                if len(out) == ROUTE_LANES:
                    break
                j = idx.get(lane)
                if j is not None:
                    out.append(j)
            if len(out) == ROUTE_LANES:
                break
        t.route = out + [NONE_U32] * (ROUTE_LANES - len(out))
        t.route_len = len(out)
        t.route_lane = t.lane
        t.final_edge = len(out) == 0 and not bool(self.map.internal[t.lane])

    def arrivals(self) -> list[str]:
        """Placed vehicles at the end of their last edge (SUMO never ends a moveToXY trip)."""
        out = []
        for sid in self.order:
            t = self.tracks[sid]
            if not (t.placed and t.final_edge):
                continue
            if t.lane == NONE_U32 or t.lane_pos >= self.map.sumo_length[t.lane] - ARRIVAL_SLACK_M:
                out.append(sid)
        return out

    def remove_arrived(self, sids: list[str]) -> None:
        for sid in sids:
            # Unsubscribed first: SUMO would answer the next step's subscription with an error.
            self.conn.vehicle.unsubscribe(sid)
            self.conn.vehicle.remove(sid, REMOVE_ARRIVED)
            del self.tracks[sid]
        if sids:
            drop = set(sids)
            self.order = [s for s in self.order if s not in drop]

    def signals(self) -> np.ndarray:
        """The SIGNAL_* code of every slot (`Sumo::read_signals`)."""
        out = np.zeros(self.map.total_slots, dtype=np.int64)
        tl = self.conn.trafficlight
        for tid, base, count in self.map.lights:
            for i, ch in enumerate(tl.getRedYellowGreenState(tid)[:count]):
                out[base + i] = SIGNAL_OF_CHAR.get(ch, 0)
        return out

    def agents(self, all_controlled: bool = False) -> Agents:
        """The request rows in SUMO's order (`Scene::request_order` with room for all)."""
        ts = [self.tracks[s] for s in self.order]
        g = lambda name, dt=np.float32: np.array([getattr(t, name) for t in ts], dtype=dt)  # noqa: E731
        return Agents(
            id=g("agent", np.int64), x=g("x"), y=g("y"), heading=g("heading"), speed=g("speed"),
            accel=g("accel"), yaw_rate=g("yaw_rate"), length=g("length"), width=g("width"),
            lane=g("lane", np.int64), lane_pos=g("lane_pos"),
            route=np.array([t.route for t in ts], dtype=np.int64).reshape(len(ts), ROUTE_LANES),
            route_len=g("route_len", np.int64),
            controlled=np.ones(len(ts), bool) if all_controlled else g("controlled", bool))

    def apply(self, sids: list[str], accel: np.ndarray, steer: np.ndarray) -> int:
        """`control::plan` + the bridge's placements: each vehicle with a finite control goes
        through the bicycle model and is placed there (`moveToXY` + `setSpeed`); a vehicle without
        one is handed to SUMO for the step. Returns how many were placed."""
        ts = [self.tracks[s] for s in sids]
        if not ts:
            return 0
        g = lambda name: np.array([getattr(t, name) for t in ts], dtype=np.float32)  # noqa: E731
        x, y, h, v, ln = g("x"), g("y"), g("heading"), g("speed"), g("length")
        nx, ny, nh, nv = bicycle_step(x, y, h, v, accel, steer, wheelbase(ln), self.dt)
        acc = ((nv - v) / self.dt).astype(np.float32)
        yaw = (wrap_angle(nh - h) / self.dt).astype(np.float32)
        ok = np.isfinite(accel) & np.isfinite(steer)
        veh = self.conn.vehicle
        placed = 0
        for k, t in enumerate(ts):
            if not ok[k]:
                self.release(t)
                continue
            t.next = (nx[k], ny[k], nh[k], nv[k], acc[k], yaw[k])
            remap = (t.off_lane_steps >= REMAP_AFTER_STEPS
                     and (t.off_lane_steps - REMAP_AFTER_STEPS) % REMAP_RETRY_STEPS == 0)
            if not t.remote:
                veh.setSpeedMode(t.sumo_id, 0)
                veh.setLaneChangeMode(t.sumo_id, 0)
                t.remote = True
            keep = KEEP_ROUTE_EXACT_ON_ROUTE
            if remap:
                route = veh.getRoute(t.sumo_id)
                if route:
                    t.reroute_to = route[-1]
                keep = KEEP_ROUTE_EXACT_ANYWHERE
            try:
                wx, wy = self.world(float(nx[k]), float(ny[k]))
                veh.moveToXY(t.sumo_id, "", -1, wx, wy, sumo_angle(nh[k]), keep,
                             MATCH_THRESHOLD_M)
                veh.setSpeed(t.sumo_id, float(nv[k]))
                placed += 1
            except traci.TraCIException:
                t.next = None
                self.release(t)
        return placed

    def release(self, t: Track) -> None:
        """Hands a vehicle back to SUMO's driver model."""
        t.next = None
        if t.remote:
            veh = self.conn.vehicle
            veh.setSpeed(t.sumo_id, -1.0)
            veh.setSpeedMode(t.sumo_id, SPEED_MODE_DEFAULT)
            veh.setLaneChangeMode(t.sumo_id, LANE_CHANGE_MODE_DEFAULT)
            t.remote = False

    def step(self) -> None:
        """Advances SUMO by one step, then reroutes vehicles placed off their route."""
        self.conn.simulationStep()
        for t in self.tracks.values():
            if t.reroute_to is not None:
                dest, t.reroute_to = t.reroute_to, None
                with contextlib.suppress(traci.TraCIException):
                    self.conn.vehicle.changeTarget(t.sumo_id, dest)

    def expected(self) -> int:
        return self.conn.simulation.getMinExpectedNumber()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=10)
        self._console.close()
