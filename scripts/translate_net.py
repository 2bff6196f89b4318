#!/usr/bin/env python3
"""Moves a SUMO scenario's network by a whole number of metres, exactly.

Writes a copy of a ``.sumocfg`` whose network is the original one with every coordinate shifted by
(``--dx``, ``--dy``): the form a georeferenced network has when its UTM coordinates are kept
(hundreds of thousands to millions of metres). Everything else — routes, additional files, time
settings — is the original's, referred to by absolute path. The arithmetic is decimal on the
file's own text, so no coordinate is rounded: the moved network is the same network, elsewhere.

Usage (with the project's venv)::

    .venv/bin/python scripts/translate_net.py --scenario build/scenarios/grid/grid.sumocfg \\
        --dx 450000 --dy 5600000 --out build/scenarios/grid-utm

What is shifted: ``x``/``y`` of junctions, every ``shape`` and ``customShape`` (x,y[,z] points),
and the ``<location>``'s ``convBoundary`` and ``netOffset`` (so the network's boundary moves with
it). ``origBoundary`` and ``projParameter`` describe the source data and are kept. Networks with
other positional content (polygons, POIs in additional files) are moved only in their network part.
"""

from __future__ import annotations

import argparse
import re
import sys
import xml.etree.ElementTree as ET
from decimal import Decimal
from pathlib import Path

POINT_LISTS = ("shape", "customShape")  # "x,y[,z] x,y[,z] …"
SCALARS = {"x": 0, "y": 1}  # junction attributes, axis
BOUNDARY = ("convBoundary",)  # "xmin,ymin,xmax,ymax"
OFFSET = ("netOffset",)  # "x,y"
# Input files of a .sumocfg other than the network, resolved against the config's folder.
OTHER_INPUTS = ("route-files", "additional-files")

_ATTR = re.compile(r'(\s)([A-Za-z]+)="([^"]*)"')


class TranslateError(Exception):
    """A scenario that cannot be moved (missing file, no network)."""


def _shift_point(point: str, d: tuple[Decimal, Decimal]) -> str:
    parts = point.split(",")
    for axis in (0, 1):
        parts[axis] = _shift(parts[axis], d[axis])
    return ",".join(parts)


def _shift(value: str, by: Decimal) -> str:
    """``value + by`` written with exactly as many decimals as ``value`` had."""
    v = Decimal(value)
    places = -v.as_tuple().exponent if v.as_tuple().exponent < 0 else 0
    out = v + by
    return f"{out:.{places}f}"


def shift_attribute(name: str, value: str, d: tuple[Decimal, Decimal]) -> str:
    """The attribute's value moved by ``d``, or unchanged when it holds no position."""
    if name in POINT_LISTS:
        return " ".join(_shift_point(p, d) for p in value.split())
    if name in BOUNDARY:
        x0, y0, x1, y1 = value.split(",")
        return ",".join([_shift(x0, d[0]), _shift(y0, d[1]), _shift(x1, d[0]), _shift(y1, d[1])])
    if name in OFFSET:
        return _shift_point(value, d)
    return value


def translate_net_text(text: str, dx: int, dy: int) -> str:
    """The network file's text with every position moved by (dx, dy), all else byte for byte."""
    d = (Decimal(dx), Decimal(dy))

    def tag(m: re.Match[str]) -> str:
        body = m.group(0)
        name = m.group(1)

        def attr(a: re.Match[str]) -> str:
            key, value = a.group(2), a.group(3)
            if name == "junction" and key in SCALARS:
                value = _shift(value, d[SCALARS[key]])
            else:
                value = shift_attribute(key, value, d)
            return f'{a.group(1)}{key}="{value}"'

        return _ATTR.sub(attr, body)

    return re.sub(r"<([A-Za-z]+)\b[^>]*>", tag, text)


def translate_scenario(config: Path, dx: int, dy: int, out: Path) -> Path:
    """Writes the moved network and a configuration that uses it into ``out``; returns the latter."""
    config = config.resolve()
    if not config.is_file():
        raise TranslateError(f"no scenario at {config}")
    root = ET.parse(config).getroot()
    inp = root.find("input")
    net = inp.find("net-file") if inp is not None else None
    if net is None:
        raise TranslateError(f"{config} names no net-file")
    src = (config.parent / net.get("value")).resolve()
    if not src.is_file():
        raise TranslateError(f"{config}: net-file {src} does not exist")
    out.mkdir(parents=True, exist_ok=True)
    moved = out / src.name
    moved.write_text(translate_net_text(src.read_text(), dx, dy))
    net.set("value", str(moved.resolve()))
    for key in OTHER_INPUTS:
        el = inp.find(key)
        if el is not None:
            files = [str((config.parent / f.strip()).resolve()) for f in el.get("value").split(",")]
            el.set("value", ",".join(files))
    cfg = out / config.name
    ET.ElementTree(root).write(cfg, encoding="UTF-8", xml_declaration=True)
    return cfg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/translate_net.py", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", type=Path, required=True, help="the .sumocfg to move")
    p.add_argument("--dx", type=int, required=True, help="metres to add to every x")
    p.add_argument("--dy", type=int, required=True, help="metres to add to every y")
    p.add_argument("--out", type=Path, required=True, help="folder for the moved copy")
    args = p.parse_args(argv)
    try:
        cfg = translate_scenario(args.scenario, args.dx, args.dy, args.out)
    except (TranslateError, OSError, ET.ParseError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
