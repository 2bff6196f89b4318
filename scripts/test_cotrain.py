"""Tests of scripts/cotrain.py: its pure parts on hand-made inputs, and the report of the tiny
co-training round `make cotrain-ci` ran end to end (real SUMO, hilod, ONNX Runtime and torch).

    .venv/bin/python -m pytest scripts/test_cotrain.py -q
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # cotrain imports eval.py as a sibling
_SPEC = importlib.util.spec_from_file_location("hilo_cotrain", Path(__file__).with_name("cotrain.py"))
ct = importlib.util.module_from_spec(_SPEC)
sys.modules["hilo_cotrain"] = ct  # dataclasses look their module up by name
_SPEC.loader.exec_module(ct)

REPORT = os.environ.get("HILO_COTRAIN_REPORT")


def test_held_out_cities_are_recognised_by_scenario_and_dataset_name():
    assert ct.held_out_in(["grid", "cologne8", "ingolstadt7", "arterial4x4", "grid4x4", "grid-s1",
                           "ingolstadt21"]) == []
    assert ct.held_out_in(["cologne1", "grid-s2", "bologna_acosta-s1", "ingolstadt1"]) == [
        "cologne1", "bologna_acosta-s1", "ingolstadt1"]


def test_no_recipe_trains_or_evaluates_wrongly_on_the_held_out_cities():
    for recipe in ct.RECIPES.values():
        assert ct.held_out_in([r.scenario.city for r in recipe.train]) == []
        assert recipe.evaluate[0].city == ct.GRID  # a training scenario first
    cities = {s.city for s in ct.RECIPES["default"].evaluate}
    assert set(ct.HELD_OUT) <= cities
    assert ct.Scenario("a", ct.ACOSTA).city == "bologna_acosta"


def _run(tmp_path: Path, data_name: str, startup_weight: float | None) -> "ct.Cotrain":
    """A tiny-recipe run on one (empty) dataset folder `data_name`, with stand-in tool files."""
    data = tmp_path / data_name
    data.mkdir(exist_ok=True)
    (data / "manifest.json").write_text("{}")
    bins = tmp_path / "bin"
    bins.mkdir(exist_ok=True)
    for tool in ("hilo-sumo", "hilod"):
        (bins / tool).write_text("")
    return ct.Cotrain(ct.RECIPES["tiny"], "tiny", tmp_path / "out", [data], data, Path("g.sumocfg"), bins,
                      startup_weight)


def test_a_run_refuses_base_data_from_a_held_out_city(tmp_path):
    run = _run(tmp_path, "cologne3-s1", None)
    with pytest.raises(ct.CotrainError, match="held-out cities among the training data: \\['cologne3-s1'\\]"):
        run.check()


def test_a_run_with_another_plan_in_the_same_folder_is_refused(tmp_path):
    _run(tmp_path, "grid-s1", None).check()
    again = _run(tmp_path, "grid-s1", 4.0)
    with pytest.raises(ct.CotrainError, match="another plan"):
        again.check()


def test_record_command_drives_with_the_model_and_labels_with_the_expert():
    rec = ct.Recording(ct.Scenario("cologne8", "resco:cologne8"), 1)
    argv = ct.record_argv(Path("bin"), rec, 2, Path("m.onnx"), 3000, Path("g.sumocfg"), Path("o"))
    pairs = {argv[i]: argv[i + 1] for i in range(2, len(argv) - 1) if argv[i].startswith("--")}
    assert argv[:2] == ["bin/hilo-sumo", "record"]
    assert pairs["--drive"] == "daemon" and pairs["--label"] == "expert"
    assert pairs["--scenario"] == "resco:cologne8" and pairs["--seed"] == "201"
    assert pairs["--model"] == str(Path("m.onnx").resolve())
    grid = ct.Recording(ct.Scenario("grid", ct.GRID), 2)
    assert "g.sumocfg" in ct.record_argv(Path("bin"), grid, 1, Path("m.onnx"), 10, Path("g.sumocfg"), Path("o"))


def test_a_recording_not_driven_by_the_model_or_not_expert_labelled_is_refused(tmp_path):
    model = tmp_path / "m.onnx"

    def manifest(driver, label, rows=5):
        (tmp_path / "manifest.json").write_text(json.dumps(
            {"driver": driver, "label": label, "shards": [{"rows": rows}]}))

    manifest(str(model.resolve()), "expert")
    ct.check_recording(tmp_path, model)
    for driver, label, rows in (("sumo", "expert", 5), (str(model.resolve()), "logged", 5),
                                (str(model.resolve()), "expert", 0)):
        manifest(driver, label, rows)
        with pytest.raises(ct.CotrainError):
            ct.check_recording(tmp_path, model)


def test_parity_figure_is_read_from_the_verdict_line(tmp_path):
    log = tmp_path / "parity.log"
    log.write_text("scene 0 B=  12  torch-vs-ort 3.10e-07\n"
                   "PASS: max |torch - onnxruntime| = 4.77e-07 (tol 1e-04) over 2 batches\n")
    assert ct.parity_max(log) == pytest.approx(4.77e-07)
    log.write_text("error: cannot read\n")
    with pytest.raises(ct.CotrainError):
        ct.parity_max(log)


def _row(scenario: str, speed: float) -> dict:
    return {"scenario": scenario, "controller": "command", "km_driven": 10.0, "collisions": 0,
            "avg_speed_mps": speed, "collision_per_km": 0.0, "hard_accel_per_km": 1.5,
            "sharp_turn_per_km": 0.2, "safety_flag_per_km": 0.1, "shielded_fraction": 0.05,
            "fallback_fraction": 0.001, "late_responses": 0, "sources": {}}


def test_markdown_has_a_row_per_round_and_the_speed_share_of_sumos_drivers():
    report = {
        "recipe_name": "tiny", "commit": "abc", "dirty": False, "recipe": {"eval_steps": 200},
        "heldout_data": "h", "evaluate": ["grid"],
        "reference": {"grid": {"sumo": _row("grid", 8.0), "expert": _row("grid", 6.0)}},
        "rounds": [
            {"round": 0, "init": None, "rows_recorded": 0, "rows_trained": 100, "train_steps": 10,
             "val_ade_m": 0.3, "parity_max_abs": 1e-7, "wall_s": 60.0, "heldout_ade_m": 0.25,
             "closed_loop": {"grid": _row("grid", 2.0)}},
            {"round": 1, "commit": "def", "dirty": True, "init": "round 0", "rows_recorded": 50,
             "rows_trained": 150, "train_steps": 10, "val_ade_m": 0.3, "parity_max_abs": 1e-7,
             "wall_s": 60.0, "heldout_ade_m": 0.24, "closed_loop": {"grid": _row("grid", 7.2)}},
        ],
    }
    md = ct.format_markdown(report)
    assert "| round 0 | 2.00 | 25% |" in md
    assert "| round 1 | 7.20 | 90% |" in md
    assert "| rule-based expert | 6.00 | 75% |" in md
    assert "| 1 | round 0 | 50 | 150 | 10 | 0.300 |" in md
    # Each round says the commit it ran at; a round of an older report does not know it.
    assert "| 1.0 | def (with uncommitted changes) |" in md
    assert f"| 1.0 | {ct.harness.DASH} |" in md
    assert "report written at commit `abc`" in md


@pytest.mark.skipif(not REPORT, reason="needs the report of a real co-training round, which takes SUMO, "
                    "hilod and a minute: `make cotrain-ci` writes it and `make test` passes it in "
                    "HILO_COTRAIN_REPORT")
def test_the_tiny_round_ran_end_to_end():
    report = json.loads(Path(REPORT).read_text())
    assert report["format"] == ct.FORMAT
    rounds = report["rounds"]
    assert [r["round"] for r in rounds] == [0, 1]
    assert rounds[0]["rows_recorded"] == 0 and rounds[1]["rows_recorded"] > 0
    assert rounds[1]["rows_trained"] > rounds[0]["rows_trained"]  # the aggregate grew
    out = Path(REPORT).parent
    for folder in (out / "round1" / "data").iterdir():
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["label"] == "expert"
        assert manifest["driver"] == str((out / "round0" / "command.onnx").resolve())
    # The executed step is held to the expert's on the expert-labelled rows, which round 0 has none of.
    assert rounds[0]["first_losses"]["exec"] == 0.0 and rounds[1]["first_losses"]["exec"] > 0.0
    for r in rounds:
        assert r["final_losses"]["total"] < r["first_losses"]["total"]
        assert r["parity_max_abs"] <= 1e-4
        assert 0.0 < r["heldout_ade_m"] < 5.0
        grid = r["closed_loop"]["grid"]
        assert grid["sources"]["model"] > 0 and grid["late_responses"] == 0
        assert grid["km_driven"] > 0
        assert r["commit"] and r["commit"] != "unknown"
    assert set(report["reference"]["grid"]) == {"sumo", "expert"}
    lines = (out / "cotraining.md").read_text().splitlines()
    assert [line.split(" | ")[0] for line in lines if line.startswith("| round ")] == [
        "| round", "| round 0", "| round 1", "| round"]  # the grid's table, then the rounds' table
    assert (out / "cotraining.png").stat().st_size > 0
    assert (out / "command.onnx").read_bytes() == (out / "round1" / "command.onnx").read_bytes()
