"""Tests of scripts/translate_net.py: exact decimal shifts, nothing else touched."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("translate_net", Path(__file__).with_name("translate_net.py"))
tn = importlib.util.module_from_spec(_spec)
sys.modules["translate_net"] = tn
_spec.loader.exec_module(tn)

NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,900.00,900.00" origBoundary="0.00,0.00,900.00,900.00" projParameter="!"/>
    <edge id=":A0_0" function="internal">
        <lane id=":A0_0_0" index="0" speed="6.51" length="9.03" shape="143.60,162.00 143.25,159.55,1.50"/>
    </edge>
    <junction id="A0" type="traffic_light" x="150.00" y="150.00" incLanes="a_0" intLanes=":A0_0_0" shape="138.00,162.00 162.00,138.00"/>
    <connection from="a" to="b" fromLane="0" toLane="0" via=":A0_0_0" dir="r" state="O"/>
</net>
"""


def test_every_position_moves_by_exactly_the_offset_with_its_own_decimals():
    out = tn.translate_net_text(NET, 450000, 5600000)
    assert 'shape="450143.60,5600162.00 450143.25,5600159.55,1.50"' in out
    assert 'x="450150.00" y="5600150.00"' in out
    assert 'convBoundary="450000.00,5600000.00,450900.00,5600900.00"' in out
    assert 'netOffset="450000.00,5600000.00"' in out
    # the source description is not a position of this network
    assert 'origBoundary="0.00,0.00,900.00,900.00"' in out
    # lengths, speeds, ids and everything else are untouched
    assert 'speed="6.51" length="9.03"' in out and 'id=":A0_0_0"' in out
    assert out.count("\n") == NET.count("\n")


def test_moving_there_and_back_gives_the_same_text():
    there = tn.translate_net_text(NET, 450000, 5600000)
    assert tn.translate_net_text(there, -450000, -5600000) == NET


def test_a_scenario_copy_uses_the_moved_network_and_the_original_routes(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "n.net.xml").write_text(NET)
    (src / "r.rou.xml").write_text("<routes/>")
    (src / "s.sumocfg").write_text(
        '<configuration><input><net-file value="n.net.xml"/><route-files value="r.rou.xml"/>'
        '</input><time><begin value="0"/></time></configuration>'
    )
    cfg = tn.translate_scenario(src / "s.sumocfg", 10, 20, tmp_path / "moved")
    text = cfg.read_text()
    assert str((tmp_path / "moved" / "n.net.xml").resolve()) in text
    assert str((src / "r.rou.xml").resolve()) in text
    assert '<begin value="0"' in text
    assert 'x="160.00" y="170.00"' in (tmp_path / "moved" / "n.net.xml").read_text()


def test_a_configuration_without_a_network_is_refused(tmp_path):
    (tmp_path / "s.sumocfg").write_text("<configuration><input/></configuration>")
    with pytest.raises(tn.TranslateError, match="names no net-file"):
        tn.translate_scenario(tmp_path / "s.sumocfg", 1, 1, tmp_path / "o")
