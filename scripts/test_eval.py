"""Unit tests of scripts/eval.py on hand-made summaries (no SUMO, no daemon, no model).

    .venv/bin/python -m pytest scripts/test_eval.py -q
"""

from __future__ import annotations

import importlib.util
import json
import re
import stat
import sys
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location("hilo_eval", Path(__file__).with_name("eval.py"))
ev = importlib.util.module_from_spec(_SPEC)
sys.modules["hilo_eval"] = ev  # dataclasses look their module up by name
_SPEC.loader.exec_module(ev)

STEPS = 300
MODELS = {"passive": "m/passive.onnx", "command": "m/command.onnx"}


def summary(controller: str, *, speed: float = 8.2, hard: float = 26.462587, collisions: float = 0.15475,
            model_steps: int = 0) -> dict:
    """A summary.json as hilo-sumo writes it (only the keys the harness reads, plus a few)."""
    no_daemon = controller == "sumo"
    return {
        "scenario": "s.sumocfg", "steps": STEPS, "dt": 0.1, "controller": controller,
        "vehicles_controlled_peak": 75, "km_driven": 6.46, "avg_speed_mps": speed,
        "hard_accel_per_km": hard, "sharp_turn_per_km": 2.32, "safety_flag_per_km": 0.0,
        "collision_per_km": collisions, "collisions": 1, "sumo_collisions": 0,
        "daemon": {
            "budget_ms": 0.0 if no_daemon else 40.0, "late_responses": 0 if no_daemon else 2,
            "fallback_fraction": 0.0 if no_daemon else 0.000254,
            "step_ms": {"p50": 0.0 if no_daemon else 0.281248, "p99": 0.0 if no_daemon else 1.558098,
                        "p999": 1.88, "max": 1.88},
            "sources": {"model": model_steps, "shifted": 0, "expert": 7877, "sumo": 2,
                        "shielded": model_steps // 4},
            "stages_p50": {"total_us": 227.0}, "motion_model": "" if no_daemon else controller,
        },
        "stopped_early": None, "wall_s": 0.28,
    }


def open_loop_report() -> dict:
    """A hilo_models.evaluate report of the shape its module docstring gives."""
    res = [("command", "runtime", 0.734), ("command", "hindsight", 0.754), ("command", "none", 0.653),
           ("passive", "ignored", 0.948), ("constant_velocity", None, 0.555),
           ("replay_fut_controls", None, 0.013)]
    return {"data": [{"name": "acosta-s1"}], "split": "all", "scenes": 595, "rows": 175342, "horizon_s": 2.0,
            "results": [{"model": m, "commands": c, "ade": a, "fde": 2.5 * a, "rows": 175342}
                        for m, c, a in res]}


def make_table(report: dict | None = None) -> dict:
    ade = ev.open_loop_ade(report)
    rows = []
    for spec in ev.plan_runs([("grid", "g.sumocfg"), ("acosta", "a.sumocfg")], MODELS):
        s = summary(spec.controller.key, model_steps=100 if spec.model_path else 0)
        ev.check_summary(spec, s, STEPS)
        rows.append(ev.row_from_summary(spec, s, ev.ade_for(spec.controller, ade), wall_s=12.34))
    return ev.build_table(rows, report, commit="abc1234", dirty=False, steps=STEPS,
                          models={k: {"path": v, "trained_on_summary": "untrained"}
                                  for k, v in MODELS.items()},
                          heldout="acosta-s1" if report else None, notes=["a note"])


def table_rows(md: str) -> list[list[str]]:
    """The cells of every row of the main Markdown table (the one with an 'ADE (m)' header)."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| scenario |"))
    out = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        out.append([c.strip() for c in line.strip("|").split("|")])
    return out


def test_scenarios_parse_into_named_paths():
    assert ev.parse_scenarios("grid=a/b.sumocfg, x=c.sumocfg") == [("grid", "a/b.sumocfg"),
                                                                    ("x", "c.sumocfg")]
    for bad in ("grid", "=a.sumocfg", "a/b=c.sumocfg", "a=x,a=y", ""):
        with pytest.raises(ev.EvalError):
            ev.parse_scenarios(bad)


def test_every_scenario_runs_with_every_controller_on_its_own_service_prefix():
    specs = ev.plan_runs([("grid", "g.sumocfg"), ("acosta", "a.sumocfg")], MODELS)
    assert [(s.scenario, s.controller.key) for s in specs] == [
        (sc, c) for sc in ("grid", "acosta") for c in ("sumo", "expert", "passive", "command")]
    argvs = {(s.scenario, s.controller.key): ev.bridge_argv(s, Path("bin"), STEPS, Path("out"), f"p-{n}")
             for n, s in enumerate(specs)}
    prefixes = [a[a.index("--service-prefix") + 1] for a in argvs.values()]
    assert len(set(prefixes)) == len(prefixes)
    sumo, expert = argvs["grid", "sumo"], argvs["grid", "expert"]
    assert sumo[sumo.index("--controller") + 1] == "sumo" and "--model" not in sumo
    assert expert[expert.index("--controller") + 1] == "daemon" and "--model" not in expert
    cmd = argvs["acosta", "command"]
    assert cmd[cmd.index("--model") + 1] == "m/command.onnx"
    assert cmd[cmd.index("--out") + 1] == str(Path("out/acosta/command"))
    assert cmd[cmd.index("--control") + 1] == "all" and "--no-progress" in cmd
    assert cmd[cmd.index("--steps") + 1] == str(STEPS) and cmd[cmd.index("--scenario") + 1] == "a.sumocfg"


def test_open_loop_command_line_names_both_models_and_all_command_sources(tmp_path):
    argv = ev.open_loop_argv("py", Path("data/x"), {"passive": Path("p.onnx"), "command": Path("c.onnx")},
                             tmp_path / "ol.json")
    assert argv[:3] == ["py", "-m", "hilo_models.evaluate"]
    assert f"passive={Path('p.onnx').resolve()}" in argv and f"command={Path('c.onnx').resolve()}" in argv
    assert argv[argv.index("--commands") + 1] == "runtime,hindsight,none"
    for flag in ("--data", "--json"):
        assert Path(argv[argv.index(flag) + 1]).is_absolute()


def test_open_loop_ade_picks_runtime_commands_for_the_command_model():
    ade = ev.open_loop_ade(open_loop_report())
    assert ade == {"passive": 0.948, "command": 0.734, "command_hindsight": 0.754, "command_none": 0.653,
                   "constant_velocity": 0.555}
    assert ev.open_loop_ade(None) == dict.fromkeys(ade)
    by_key = ev.CONTROLLER_BY_KEY
    assert ev.ade_for(by_key["command"], ade) == 0.734 and ev.ade_for(by_key["passive"], ade) == 0.948
    assert ev.ade_for(by_key["sumo"], ade) is None and ev.ade_for(by_key["expert"], ade) is None


def test_three_significant_figures_keep_their_trailing_zeros():
    cases = {0.0: "0", 2.0: "2.00", 1.9: "1.90", 26.46: "26.5", 0.092: "0.0920", 0.0472: "0.0472",
             4.65e-3: "4.65e-03", 99.96: "100", 123.4: "123", 12345.6: "12346"}
    assert {x: ev._sig3(x) for x in cases} == cases


def test_every_run_and_metric_appears_in_the_markdown_table():
    md = ev.format_markdown(make_table(open_loop_report()))
    rows = table_rows(md)
    header = rows[0]
    assert header[:2] == ["scenario", "controller"]
    assert header[2:] == [c.header for c in ev.COLUMNS]
    body = rows[2:]
    labels = [(r[0], r[1]) for r in body]
    runs = [(sc, c.label) for sc in ("grid", "acosta") for c in ev.CONTROLLERS]
    assert labels == runs + [("paper", "ours")]
    assert all(len(r) == len(header) for r in body)
    assert "`abc1234`" in md and "300 steps" in md and "a note" in md


def test_numbers_are_formatted_and_missing_values_show_as_a_dash():
    rows = table_rows(ev.format_markdown(make_table(open_loop_report())))
    col = {h: i for i, h in enumerate(rows[0])}
    by_label = {(r[0], r[1]): r for r in rows[2:]}
    expert = by_label["grid", "rule-based expert"]
    assert expert[col["avg speed (m/s)"]] == "8.20"
    assert expert[col["hard accel /km"]] == "26.5"
    assert expert[col["collision /km"]] == "0.155"
    assert expert[col["safety flag /km"]] == "0"
    assert expert[col["daemon step p50 (ms)"]] == "0.28" and expert[col["daemon step p99 (ms)"]] == "1.56"
    assert expert[col["late responses"]] == "2" and expert[col["fallback fraction"]] == "2.54e-04"
    assert expert[col["ADE (m)"]] == ev.DASH  # the expert has no open-loop ADE
    sumo = by_label["acosta", "SUMO drivers"]
    for h in ("ADE (m)", "daemon step p50 (ms)", "daemon step p99 (ms)", "late responses",
              "fallback fraction"):
        assert sumo[col[h]] == ev.DASH, h  # no daemon
    assert by_label["acosta", "command Wayformer"][col["ADE (m)"]] == "0.734"
    assert by_label["acosta", "command Wayformer"][col["shielded"]] == "0.250"
    assert expert[col["shielded"]] == ev.DASH
    assert by_label["grid", "passive Wayformer"][col["ADE (m)"]] == "0.948"
    paper = by_label["paper", "ours"]
    assert paper[col["collision /km"]] == "2.37e-03" and paper[col["sharp turn /km"]] == "0.0472"
    assert paper[col["ADE (m)"]] == "0.527" and paper[col["late responses"]] == ev.DASH


def test_without_an_open_loop_report_every_ade_is_a_dash():
    table = make_table(None)
    rows = table_rows(ev.format_markdown(table))
    i = rows[0].index("ADE (m)")
    assert {r[i] for r in rows[2:-1]} == {ev.DASH}
    assert "Open loop in detail" not in ev.format_markdown(table)


def test_the_hindsight_ade_is_noted_and_the_open_loop_detail_is_listed():
    md = ev.format_markdown(make_table(open_loop_report()))
    assert "hindsight commands it is 0.754 m" in md and "constant velocity 0.555 m" in md
    assert "| command | hindsight | 0.754 | 1.885 |" in md


def test_table_json_round_trips():
    table = make_table(open_loop_report())
    text = ev.dumps_table(table)
    assert json.loads(text) == table
    back = json.loads(text)
    assert back["format"] == ev.FORMAT and back["commit"] == "abc1234" and back["steps"] == STEPS
    assert len(back["closed_loop"]) == 8
    assert {"scenario", "controller", "avg_speed_mps", "collision_per_km", "ade_m", "daemon_step_p99_ms",
            "late_responses", "fallback_fraction"} <= back["closed_loop"][0].keys()
    assert back["open_loop"]["ade_m"]["command_hindsight"] == 0.754


def test_a_nan_is_refused_rather_than_written():
    table = make_table(None)
    table["closed_loop"][0]["avg_speed_mps"] = float("nan")
    with pytest.raises(ValueError):
        ev.dumps_table(table)


def test_a_summary_of_other_steps_or_a_model_that_never_drove_is_an_error():
    command = next(s for s in ev.plan_runs([("g", "g.sumocfg")], MODELS) if s.controller.key == "command")
    with pytest.raises(ev.EvalError, match="200 steps, not 300"):
        ev.check_summary(command, {**summary("command", model_steps=5), "steps": 200}, STEPS)
    with pytest.raises(ev.EvalError, match="drove no vehicle-step"):
        ev.check_summary(command, summary("command", model_steps=0), STEPS)
    with pytest.raises(ev.EvalError, match="avg_speed_mps"):
        bad = summary("command", model_steps=5)
        del bad["avg_speed_mps"]
        ev.check_summary(command, bad, STEPS)


def test_a_failing_run_names_itself_and_its_hilod_log(tmp_path):
    fake = tmp_path / "hilo-sumo"
    fake.write_text("#!/bin/sh\necho 'error: no SUMO here' >&2\nexit 3\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    spec = next(s for s in ev.plan_runs([("grid", "g.sumocfg")], MODELS) if s.controller.key == "expert")
    argv = ev.bridge_argv(spec, tmp_path, STEPS, tmp_path / "out", "p")
    with pytest.raises(ev.EvalError) as err:
        ev.run_closed_loop(spec, argv, tmp_path / "out", timeout_s=30)
    msg = str(err.value)
    assert "grid/expert" in msg and "exit 3" in msg and "hilod.log" in msg and "no SUMO here" in msg


def test_a_run_without_summary_is_an_error(tmp_path):
    fake = tmp_path / "hilo-sumo"
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    spec = ev.plan_runs([("grid", "g.sumocfg")], MODELS)[0]
    run_dir = spec.out_dir(tmp_path / "out")
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text("{}")  # an earlier run's: must not be read
    with pytest.raises(ev.EvalError, match="no readable summary.json"):
        ev.run_closed_loop(spec, ev.bridge_argv(spec, tmp_path, STEPS, tmp_path / "out", "p"),
                           tmp_path / "out", timeout_s=30)


def test_a_finished_run_is_found_again_with_its_wall_time(tmp_path):
    fake = tmp_path / "hilo-sumo"
    # writes the summary where --out (argument 7) says, as the bridge does
    fake.write_text(f"#!/bin/sh\nmkdir -p \"$7\" && cat {tmp_path / 's.json'} > \"$7/summary.json\"\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    (tmp_path / "s.json").write_text(json.dumps(summary("sumo")))
    spec = ev.plan_runs([("grid", "g.sumocfg")], MODELS)[0]
    argv = ev.bridge_argv(spec, tmp_path, STEPS, tmp_path / "out", "p")
    assert argv[6] == "--out"
    got, wall = ev.run_closed_loop(spec, argv, tmp_path / "out", timeout_s=30)
    assert got == summary("sumo") and wall >= 0
    assert ev.reuse_run(spec, tmp_path / "out") == (got, wall)
    assert ev.reuse_run(ev.plan_runs([("other", "o.sumocfg")], MODELS)[0], tmp_path / "out") is None


def test_trained_on_names_the_datasets_and_flags_a_held_out_set_trained_on():
    assert ev.trained_on_summary("untrained", "a-s1") == ("untrained", False)
    raw = json.dumps({"datasets": [{"name": "grid-s1"}, {"name": "a-s1"}]})
    assert ev.trained_on_summary(raw, "a-s1") == ("trained on grid-s1, a-s1", True)
    assert ev.trained_on_summary(raw, "b-s1") == ("trained on grid-s1, a-s1", False)


def test_the_figure_is_written_with_zeros_on_log_axes(tmp_path):
    table = make_table(open_loop_report())
    table["closed_loop"][1]["collision_per_km"] = 0.0
    ev.plot_table(table, tmp_path / "t.png")
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_paper_row_is_the_one_the_architecture_doc_quotes():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    quote = re.search(r'The paper\'s own row \("ours".*?: (.*?)\n\n', doc, re.S)
    assert quote, "docs/architecture.md no longer quotes the paper's numbers"
    numbers = [float(x) for x in re.findall(r"\d+(?:\.\d+)?(?:e-?\d+)?", quote.group(1))]
    assert sorted(numbers) == sorted(ev.PAPER_REFERENCE.values())


def test_seeds_parse_and_every_run_is_planned_once_per_seed_in_a_folder_of_its_own():
    assert ev.parse_seeds("42, 43,44") == [42, 43, 44]
    for bad in ("", "a", "42,42", "-1"):
        with pytest.raises(ev.EvalError):
            ev.parse_seeds(bad)
    specs = ev.plan_runs([("grid", "g.sumocfg")], MODELS, [42, 43])
    assert [(s.seed, s.controller.key) for s in specs] == [
        (seed, c) for seed in (42, 43) for c in ("sumo", "expert", "passive", "command")]
    dirs = [s.out_dir(Path("out")) for s in specs]
    assert len(set(dirs)) == len(dirs)
    # The default seed keeps the folder a one-seed evaluation always had.
    assert dirs[0] == Path("out/grid/sumo") and dirs[4] == Path("out/grid/sumo-s43")
    for s in specs:
        argv = ev.bridge_argv(s, Path("bin"), STEPS, Path("out"), "p", budget_ms=1000)
        assert argv[argv.index("--seed") + 1] == str(s.seed)
        assert argv[argv.index("--out") + 1] == str(s.out_dir(Path("out")))
        # The budget is hilod's: SUMO's own drivers run without one.
        assert ("--budget-ms" in argv) == s.controller.uses_daemon
        if s.controller.uses_daemon:
            assert argv[argv.index("--budget-ms") + 1] == "1000"
    assert "--budget-ms" not in ev.bridge_argv(specs[1], Path("bin"), STEPS, Path("out"), "p")


def test_a_summary_of_another_seed_is_an_error():
    spec = ev.plan_runs([("grid", "g.sumocfg")], MODELS, [43])[0]
    s = summary("sumo")
    ev.check_summary(spec, {**s, "seed": 43}, STEPS)
    with pytest.raises(ev.EvalError, match="seed 42, not 43"):
        ev.check_summary(spec, {**s, "seed": 42}, STEPS)


def test_over_several_seeds_each_metric_gets_its_mean_and_a_confidence_interval(tmp_path):
    rows = []
    speeds = {42: 6.0, 43: 7.0, 44: 8.0}
    for spec in ev.plan_runs([("grid", "g.sumocfg")], MODELS, list(speeds)):
        s = summary(spec.controller.key, speed=speeds[spec.seed], model_steps=100 if spec.model_path else 0)
        rows.append(ev.row_from_summary(spec, s, None, wall_s=1.0))
    table = ev.build_table(rows, None, commit="abc1234", dirty=False, steps=STEPS,
                           models={k: {"path": v, "trained_on_summary": "untrained"} for k, v in MODELS.items()},
                           heldout=None, notes=[])
    assert table["seeds"] == [42, 43, 44]
    means = {r["controller"]: r for r in table["over_seeds"]}
    assert list(means) == ["sumo", "expert", "passive", "command"]
    cmd = means["command"]
    assert cmd["seeds"] == [42, 43, 44]
    # mean 7, sample sd 1, t(2 dof) = 4.303: half-width 4.303 / sqrt(3)
    assert cmd["avg_speed_mps"] == pytest.approx(7.0)
    assert cmd["avg_speed_mps_ci95"] == pytest.approx(4.303 / 3 ** 0.5, rel=1e-6)
    # Equal values have no spread; a column no run has stays missing.
    assert cmd["km_driven_ci95"] == pytest.approx(0.0)
    assert means["sumo"]["daemon_step_p50_ms"] is None and means["sumo"]["daemon_step_p50_ms_ci95"] is None
    md = ev.format_markdown(table)
    assert "SUMO seeds 42, 43, 44" in md and "command Wayformer, seed 43" in md
    assert f"7.00 ± {4.303 / 3 ** 0.5:.2f}" in md
    ev.plot_table(table, tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 0
    # One seed: no second table, the rows as they always were.
    one = make_table()
    assert one["seeds"] == [42] and one["over_seeds"] == []
    assert "Over the" not in ev.format_markdown(one) and ", seed 42" not in ev.format_markdown(one)


def test_a_single_value_has_a_mean_and_no_interval():
    assert ev.mean_ci95([3.0]) == (3.0, None)
    mean, ci = ev.mean_ci95([1.0, 3.0])
    assert mean == 2.0 and ci == pytest.approx(12.706)  # sd √2, t(1 dof) 12.706, over √2
