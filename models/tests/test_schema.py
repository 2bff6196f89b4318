"""The Python schema matches docs/features.md, the contract with the daemon."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from hilo_models import schema
from hilo_models.metadata import METADATA_KEYS, model_metadata

DOC = Path(__file__).resolve().parents[2] / "docs" / "features.md"


def doc_text() -> str:
    assert DOC.is_file(), f"contract {DOC} is missing"
    return DOC.read_text()


def doc_table(section: str) -> list[list[str]]:
    """Rows (cells) of the first markdown table after '## section'."""
    text = doc_text().split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in text.splitlines() if line.startswith("|")]
    cells = [[c.strip().strip("`") for c in r.strip("|").split("|")] for r in rows]
    return [c for c in cells[2:]]  # skip header and ---


def parse_shape(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.strip("()").split(",") if p.strip())


def test_constants_match_the_doc_table():
    text = doc_text()
    for name in ("T_H", "T_F", "K", "M", "L", "W", "N_MAN"):
        m = re.search(rf"\| `{name}` \| (\d+) \|", text)
        assert m, f"{name} not in the doc's constant table"
        assert int(m.group(1)) == getattr(schema, name), name


def test_schema_id_and_maneuvers_match_the_doc():
    text = doc_text()
    assert f"`hilo.schema` = `{schema.SCHEMA_ID}`" in text
    assert f"`hilo.maneuvers` = `{','.join(schema.MANEUVERS)}`" in text
    assert len(schema.MANEUVERS) == schema.N_MAN


def test_inputs_match_the_doc_table_in_order():
    rows = doc_table("Inputs")
    consts = {n: getattr(schema, n) for n in ("T_H", "T_F", "K", "M", "L", "W")}
    assert [r[0] for r in rows] == list(schema.input_names("command"))
    for row, spec in zip(rows, schema.COMMAND_INPUTS):
        assert {"f32": schema.F32, "i64": schema.I64}[row[1]] == spec.dtype, spec.name
        dims = parse_shape(row[2])
        assert dims[0] == "B", spec.name
        assert tuple(consts.get(d, None) or int(d) for d in dims[1:]) == spec.shape, spec.name


def test_passive_inputs_are_the_first_six():
    assert schema.PASSIVE_INPUTS == schema.COMMAND_INPUTS[:6]


def test_output_matches_the_doc_table():
    (row,) = doc_table("Output")
    assert row[0] == schema.OUTPUT.name and row[1] == "f32"
    assert parse_shape(row[2]) == ("B", "T_F", "2")
    assert schema.OUTPUT.shape == (schema.T_F, 2) and schema.OUTPUT.dtype == np.float32


def test_metadata_has_exactly_the_doc_keys():
    section = doc_text().split("## Metadata", 1)[1].split("##", 1)[0]
    documented = re.findall(r"`(hilo\.[a-z_]+)`", section)
    assert sorted(set(documented)) == sorted(METADATA_KEYS)
    meta = model_metadata("passive")
    assert list(meta) == list(METADATA_KEYS)
    assert meta["hilo.t_hist"] == "10" and meta["hilo.t_future"] == "20" and meta["hilo.dt"] == "0.1"


def test_unknown_variant_is_an_error():
    with pytest.raises(ValueError, match="unknown variant"):
        schema.inputs_for("active")
