from __future__ import annotations

import json

import pytest
from conftest import CONTEXT_CSV, MUSEUM

from socnav_stream.context import CONTEXT_VARIABLES, load_table, parse_csv, parse_json, parse_values, resolve_context
from socnav_stream.errors import ContextError, ContextTableError, UnknownContextError

HEADER = "context," + ",".join(CONTEXT_VARIABLES)


def test_shared_table_lookup(shared_data):
    table = load_table(CONTEXT_CSV)
    assert len(table) == 869
    assert table.lookup(MUSEUM) == (40.0, 65.0, 35.0, 70.0, 85.0, 35.0, 70.0, 10.0, 5.0, 85.0)
    # right-trim only: trailing whitespace is ignored, case and typos are significant
    assert table.lookup(MUSEUM + "  \t") == table.lookup(MUSEUM)
    with pytest.raises(UnknownContextError):
        table.lookup(MUSEUM.lower())
    # the original typo keys stay keys
    assert "A hotel robot is inspecting the foor to ensure it's safe to walk." in table


def test_unknown_context_lists_three_nearest(shared_data):
    table = load_table(CONTEXT_CSV)
    with pytest.raises(UnknownContextError) as err:
        table.lookup("A delivery robot is navigating in a musem.")
    assert len(err.value.nearest) == 3
    assert err.value.nearest[0] == MUSEUM
    assert MUSEUM in str(err.value)


def test_json_and_csv_formats_agree(tmp_path):
    csv_text = HEADER + "\nA robot.," + ",".join(str(10 * i) for i in range(10)) + "\n"
    js = {"A robot.": {v: 10.0 * i for i, v in enumerate(CONTEXT_VARIABLES)}}
    (tmp_path / "t.json").write_text(json.dumps(js))
    (tmp_path / "t.csv").write_text(csv_text)
    assert load_table(tmp_path / "t.json").lookup("A robot.") == load_table(tmp_path / "t.csv").lookup("A robot.")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("context,urgency\nx,1\n", "header lacks"),
        (HEADER + "\nx," + ",".join(["1"] * 10) + "\nx," + ",".join(["1"] * 10) + "\n", "duplicate context"),
        (HEADER + "\nx," + ",".join(["101"] + ["1"] * 9) + "\n", "outside 0..100"),
        (HEADER + "\nx," + ",".join(["abc"] + ["1"] * 9) + "\n", "urgency: not a number"),
    ],
)
def test_bad_csv_tables(text, fragment):
    with pytest.raises(ContextTableError, match=fragment):
        parse_csv(text, "t.csv")


def test_bad_json_table():
    with pytest.raises(ContextTableError, match="invalid JSON"):
        parse_json("{", "t.json")
    with pytest.raises(ContextTableError, match="expected an object"):
        parse_json('{"x": 3}', "t.json")


def test_explicit_values():
    assert parse_values([1] * 10) == (1.0,) * 10
    with pytest.raises(ContextTableError, match="expected 10 numbers"):
        parse_values([1] * 9)
    with pytest.raises(ContextTableError, match="outside"):
        parse_values([1] * 9 + [-1])


def test_precedence_explicit_values_then_text_then_file(shared_data):
    table = load_table(CONTEXT_CSV)
    fire = "A museum robot is looking for a fire extinguisher, as it just detected a fire."
    warnings: list[str] = []
    r = resolve_context(values=[50] * 10, text=fire, file_context=MUSEUM, table=table)
    assert r.values == (50.0,) * 10 and r.source == "explicit values"
    r = resolve_context(text=fire, file_context=MUSEUM, table=table, warn=warnings.append)
    assert r.values == table.lookup(fire) and r.text == fire
    assert warnings and "overrides" in warnings[0]
    r = resolve_context(file_context=MUSEUM, table=table)
    assert r.values == table.lookup(MUSEUM)
    with pytest.raises(ContextError, match="no context"):
        resolve_context(table=table)
    with pytest.raises(ContextError, match="needs a context table"):
        resolve_context(text=fire)
