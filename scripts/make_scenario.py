#!/usr/bin/env python3
"""Generates hilo's default SUMO scenario, reproducibly, with SUMO's own tools.

An urban grid from ``netgenerate`` (signalised junctions, two lanes per direction plus a left-turn
lane on every approach) and random trips from ``randomTrips.py`` (fixed seed, validated routes),
with a demand that keeps about 300 vehicles on the road: a denser first minute fills the network
quickly, then a steady insertion rate holds it.

Usage (with the project's venv, which has eclipse-sumo)::

    .venv/bin/python scripts/make_scenario.py --out build/scenarios/grid [--check-steps 3000]

Writes ``grid.net.xml``, ``grid.trips.xml``, ``grid.rou.xml`` and ``grid.sumocfg`` into the folder.
The same arguments give byte-identical files: the tools' "generated on <date>" header comments
are removed. Prints the network's junction, traffic-light and lane counts, and with
``--check-steps N`` runs SUMO (libsumo) for N steps of 0.1 s and prints the vehicles on the road.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import re
import string
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """What the scenario is made of."""

    junctions: int = 4  # signalised junctions per side (4 → 16)
    street_m: float = 200.0  # distance between junctions
    fringe_m: float = 150.0  # length of the streets leading out of the grid
    lanes: int = 2  # through lanes per direction
    turn_lane_m: float = 50.0  # length of the added left-turn lane before each junction
    speed_mps: float = 13.89  # 50 km/h
    seed: int = 42  # randomTrips seed
    end_s: float = 3600.0  # last departure
    interval_s: float = 60.0  # length of each demand interval
    periods_s: tuple[float, ...] = (0.25, 0.6)  # seconds between departures in the first intervals
    steady_period_s: float = 0.45  # seconds between departures afterwards (~300 on the road)
    fringe_factor: float = 5.0  # trips start/end on the fringe this much more often
    min_distance_m: float = 300.0  # shortest trip (straight-line)


def sumo_home() -> Path:
    """The eclipse-sumo package folder (binaries in bin/, tools in tools/)."""
    import sumo  # the eclipse-sumo wheel

    return Path(sumo.SUMO_HOME)


def run(cmd: list[str], cwd: Path) -> None:
    """Runs a tool, failing loudly with its output."""
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stdout + res.stderr)
        raise SystemExit(f"{cmd[0]} failed with status {res.returncode}")


GENERATED = re.compile(r"<!-- generated on .*?-->\s*", re.DOTALL)


def strip_generated_comments(path: Path) -> None:
    """Removes the tools' header comments (they carry the date and time of generation)."""
    text = path.read_text()
    path.write_text(GENERATED.sub("", text))


def junction_ids(n: int) -> list[str]:
    """netgenerate's grid junction names: column letter + row number."""
    return [f"{c}{r}" for c in string.ascii_uppercase[:n] for r in range(n)]


def make(out: Path, cfg: GridConfig, name: str = "grid") -> Path:
    """Writes the scenario into `out`; returns the .sumocfg."""
    out.mkdir(parents=True, exist_ok=True)
    home = sumo_home()
    net, trips, routes, sumocfg = (f"{name}.net.xml", f"{name}.trips.xml", f"{name}.rou.xml", f"{name}.sumocfg")
    run(
        [
            str(home / "bin" / "netgenerate"),
            "--grid",
            "--grid.number", str(cfg.junctions),
            "--grid.length", str(cfg.street_m),
            "--grid.attach-length", str(cfg.fringe_m),
            "--default.lanenumber", str(cfg.lanes),
            "--turn-lanes", "1",
            "--turn-lanes.length", str(cfg.turn_lane_m),
            "--default.speed", str(cfg.speed_mps),
            "--default.junctions.type", "priority",
            "--tls.set", ",".join(junction_ids(cfg.junctions)),
            "--no-turnarounds.tls",
            "--seed", str(cfg.seed),
            "--output-file", net,
        ],
        out,
    )
    n_intervals = int(round(cfg.end_s / cfg.interval_s))
    periods = list(cfg.periods_s) + [cfg.steady_period_s] * (n_intervals - len(cfg.periods_s))
    run(
        [
            sys.executable,
            str(home / "tools" / "randomTrips.py"),
            "--net-file", net,
            "--output-trip-file", trips,
            "--route-file", routes,
            "--seed", str(cfg.seed),
            "--begin", "0",
            "--end", str(cfg.end_s),
            "--period", *[str(p) for p in periods],
            "--fringe-factor", str(cfg.fringe_factor),
            "--min-distance", str(cfg.min_distance_m),
            "--validate",
        ],
        out,
    )
    for f in (net, trips, routes):
        strip_generated_comments(out / f)
    (out / sumocfg).write_text(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n"
        "<!-- hilo default scenario: made by scripts/make_scenario.py -->\n"
        "<configuration>\n"
        "    <input>\n"
        f"        <net-file value=\"{net}\"/>\n"
        f"        <route-files value=\"{routes}\"/>\n"
        "    </input>\n"
        "    <time>\n"
        "        <begin value=\"0\"/>\n"
        f"        <end value=\"{cfg.end_s:g}\"/>\n"
        "    </time>\n"
        "</configuration>\n"
    )
    return out / sumocfg


def network_stats(net: Path) -> dict[str, int]:
    """Counts junctions, traffic lights, edges and lanes of a .net.xml."""
    root = ET.parse(net).getroot()
    nodes = [j for j in root.iter("junction") if j.get("type") != "internal"]
    edges = [e for e in root.iter("edge") if e.get("function") != "internal"]
    lanes = [lane for e in edges for lane in e.iter("lane")]
    internal = [lane for e in root.iter("edge") if e.get("function") == "internal" for lane in e.iter("lane")]
    return {
        "signalised_junctions": sum(j.get("type") == "traffic_light" for j in nodes),
        "traffic_lights": len(list(root.iter("tlLogic"))),
        # where a turn lane begins (64) and where the streets leave the grid (16)
        "other_nodes": sum(j.get("type") != "traffic_light" for j in nodes),
        "edges": len(edges),
        "lanes": len(lanes),
        "internal_lanes": len(internal),
        "edges_with_3_lanes": sum(len(list(e.iter("lane"))) >= 3 for e in edges),  # approaches with a turn lane
        "vehicles": 0,
    }


def check(sumocfg: Path, steps: int) -> None:
    """Runs SUMO for `steps` steps of 0.1 s and prints the vehicles on the road."""
    import libsumo

    libsumo.start(["sumo", "-c", str(sumocfg), "--step-length", "0.1", "--no-step-log", "--no-warnings"])
    counts = []
    for k in range(steps):
        libsumo.simulationStep()
        counts.append(libsumo.vehicle.getIDCount())
        if k % 300 == 299:
            print(f"  t = {0.1 * (k + 1):6.1f} s: {counts[-1]} vehicles on the road")
    libsumo.close()
    tail = counts[len(counts) // 2 :]
    print(f"  mean {sum(counts) / len(counts):.0f} over the run, {sum(tail) / len(tail):.0f} over its second half")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, nargs="?", help="output folder (e.g. build/scenarios/grid)")
    p.add_argument("--out", dest="out_opt", type=Path, help="output folder (same as the positional argument)")
    p.add_argument("--junctions", type=int, default=GridConfig.junctions, help="junctions per side")
    p.add_argument("--seed", type=int, default=GridConfig.seed, help="randomTrips seed")
    p.add_argument("--check-steps", type=int, default=0, help="run SUMO this many steps and print vehicle counts")
    a = p.parse_args()
    out = a.out_opt or a.out
    if out is None:
        p.error("give the output folder (positional or --out)")
    cfg = GridConfig(junctions=a.junctions, seed=a.seed)
    sumocfg = make(out, cfg)
    stats = network_stats(sumocfg.with_name("grid.net.xml"))
    stats["vehicles"] = len(ET.parse(sumocfg.with_name("grid.rou.xml")).getroot().findall("vehicle"))
    print(f"wrote {sumocfg}")
    print("  " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in stats.items()))
    for f in sorted(out.iterdir()):
        print(f"  {f.name}  sha256 {hashlib.sha256(f.read_bytes()).hexdigest()[:16]}")
    if a.check_steps > 0:
        check(sumocfg, a.check_steps)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
