"""Rater (survey answer) files, SN26_SPEC §A.9: the not-quite-JSON original format and the newer answer objects."""

from __future__ import annotations

import json

import pytest

from socnav_stream.errors import RatingsError, SocnavError
from socnav_stream.spec import AnswerObject, RaterFile, RatingTuple, parse_rater_text, read_rater_file
from socnav_stream.spec.ratings import write_rater_file

# As the original survey stored it: the client escaped the JSON into a JavaScript string literal, so every
# `\n` escape inside a string became a raw newline (and some tabs crept in). Not valid JSON as stored.
ORIGINAL = (
    '{"answers": {"0": 0.5, "1": 1, "2": 0.25, "3": 0},\n'
    ' "indices": [17, 4242, 5618, 1],\n'
    ' "descriptions": ["A delivery robot is navigating\n in a museum.", "A museum robot is\tlooking for a fire '
    'extinguisher, as it just detected a fire.", "A robot\n\n guides a visitor.", "Cleaning.", "spare"],\n'
    ' "age": "34", "gender": "not-say", "country": "GB"}\n'
)


def test_original_file_is_not_json_as_stored():
    with pytest.raises(json.JSONDecodeError):
        json.loads(ORIGINAL)


def test_original_format_parses_after_removing_raw_newlines_and_tabs():
    rater = parse_rater_text(ORIGINAL)
    assert isinstance(rater, RaterFile)
    assert rater.indices == [17, 4242, 5618, 1]
    assert rater.descriptions[0] == "A delivery robot is navigating in a museum."
    assert rater.descriptions[1] == "A museum robot islooking for a fire extinguisher, as it just detected a fire."
    assert rater.descriptions[2] == "A robot guides a visitor."
    assert (rater.age, rater.gender, rater.country) == ("34", "not-say", "GB")
    assert rater.tuples() == [
        RatingTuple(0, 17, "A delivery robot is navigating in a museum.", 0.5),
        RatingTuple(1, 4242, "A museum robot islooking for a fire extinguisher, as it just detected a fire.", 1.0),
        RatingTuple(2, 5618, "A robot guides a visitor.", 0.25),
        RatingTuple(3, 1, "Cleaning.", 0.0),
    ]
    assert all(isinstance(t.score, float) for t in rater.tuples())


def test_read_rater_file_from_disk(tmp_path):
    path = tmp_path / "2024-03-01_12:34:56.json"
    path.write_bytes(ORIGINAL.encode())
    rater = read_rater_file(path)
    assert [t.trajectory for t in rater.tuples()] == [17, 4242, 5618, 1]


def test_proper_json_with_escaped_newlines_also_parses(tmp_path):
    text = json.dumps({"answers": {"0": 0.75}, "indices": [3], "descriptions": ["two\nlines"]})
    assert "\n" not in text
    rater = parse_rater_text(text)
    assert rater.tuples() == [RatingTuple(0, 3, "two\nlines", 0.75)]


def test_answer_objects_of_the_newer_survey_map_to_overall():
    text = json.dumps({
        "answers": {
            "0": {"safety": 0.9, "predictability": 0.8, "naturalness": 0.7, "social_appropriateness": 0.6,
                  "overall": 0.65},
            "1": 0.3,
            "2": {"overall": 1.0, "extra_slider": 0.1},
        },
        "indices": [10, 20, 30],
        "descriptions": ["a", "b", "c"],
    })
    rater = parse_rater_text(text)
    first = rater.answers["0"]
    assert isinstance(first, AnswerObject)
    assert (first.safety, first.predictability, first.naturalness, first.social_appropriateness) == (
        0.9, 0.8, 0.7, 0.6)
    assert rater.score(0) == 0.65 and rater.score(1) == 0.3 and rater.score(2) == 1.0
    assert rater.score(3) is None
    assert [(t.position, t.trajectory, t.context, t.score) for t in rater.tuples()] == [
        (0, 10, "a", 0.65), (1, 20, "b", 0.3), (2, 30, "c", 1.0)]


def test_tuples_are_sorted_numerically_not_lexically():
    keys = ["10", "9", "2", "0", "11", "1"]  # out of order, and "10" < "9" as strings
    answers = {k: int(k) / 20 for k in keys}
    text = json.dumps({"answers": answers, "indices": list(range(100, 112)),
                       "descriptions": [f"ctx {i}" for i in range(12)]})
    rater = parse_rater_text(text)
    got = rater.tuples()
    assert [t.position for t in got] == [0, 1, 2, 9, 10, 11]
    assert [t.trajectory for t in got] == [100, 101, 102, 109, 110, 111]
    assert [t.context for t in got] == ["ctx 0", "ctx 1", "ctx 2", "ctx 9", "ctx 10", "ctx 11"]
    assert [t.score for t in got] == [0.0, 0.05, 0.1, 0.45, 0.5, 0.55]


def test_positions_without_id_or_context_are_skipped():
    text = json.dumps({"answers": {"0": 0.1, "1": 0.2, "2": 0.3}, "indices": [5, 6], "descriptions": ["a"]})
    assert parse_rater_text(text).tuples() == [RatingTuple(0, 5, "a", 0.1)]


def test_writer_stores_proper_json(tmp_path):
    rater = parse_rater_text(ORIGINAL)
    out = tmp_path / "r.json"
    write_rater_file(rater, out)
    again = json.loads(out.read_text())  # proper JSON now
    assert again["indices"] == rater.indices
    assert read_rater_file(out).tuples() == rater.tuples()


@pytest.mark.parametrize("text, fragment", [
    ("", "not a rater file"),
    ("   \n\t", "not a rater file"),
    ('{"answers": {"0": 0.5}, "indices": [1], "descriptions": ["a"]', "not a rater file"),
    ("[1, 2, 3]", "expected a JSON object"),
    ('"answers"', "expected a JSON object"),
    ('{"indices": [1], "descriptions": ["a"]}', "answers: required field missing"),
    ('{"answers": {"0": 0.5}, "descriptions": ["a"]}', "indices: required field missing"),
    ('{"answers": {"0": 0.5}, "indices": [1]}', "descriptions: required field missing"),
    ('{"answers": [0.5], "indices": [1], "descriptions": ["a"]}', "answers: not an object"),
    ('{"answers": {"0": 0.5}, "indices": "1", "descriptions": ["a"]}', "indices: not an array"),
    ('{"answers": {"0": 0.5}, "indices": [1.5], "descriptions": ["a"]}', "indices[0]: not an integer"),
    ('{"answers": {"0": 0.5}, "indices": [1], "descriptions": [3]}', "descriptions[0]: not a string"),
    ('{"answers": {"0": 1.5}, "indices": [1], "descriptions": ["a"]}', "out of range (got 1.5)"),
    ('{"answers": {"0": -0.1}, "indices": [1], "descriptions": ["a"]}', "out of range (got -0.1)"),
    ('{"answers": {"0": NaN}, "indices": [1], "descriptions": ["a"]}', "not a finite number"),
    ('{"answers": {"0": "good"}, "indices": [1], "descriptions": ["a"]}', "not a number"),
    ('{"answers": {"0": {"safety": 0.5}}, "indices": [1], "descriptions": ["a"]}', "overall: required field missing"),
    ('{"answers": {"0": {"overall": 2}}, "indices": [1], "descriptions": ["a"]}', "out of range"),
    ('{"answers": {"0": 0.5}, "indices": [' + "1" * 5000 + '], "descriptions": ["a"]}', "not a rater file"),
    ("[" * 100_000, "not a rater file"),
])
def test_malformed_rater_files_raise_ratings_error(text, fragment):
    with pytest.raises(RatingsError) as exc:
        parse_rater_text(text, "r.json")
    msg = str(exc.value)
    assert msg.startswith("r.json: ") and fragment in msg
    assert "\n" not in msg
    assert isinstance(exc.value, SocnavError)


def test_unreadable_rater_files_raise_ratings_error(tmp_path):
    with pytest.raises(RatingsError, match="cannot read"):
        read_rater_file(tmp_path / "missing.json")
    bad = tmp_path / "latin1.json"
    bad.write_bytes(b'{"answers": {}, "indices": [], "descriptions": ["caf\xe9"]}')
    with pytest.raises(RatingsError, match="cannot read"):
        read_rater_file(bad)


# ---------------------------------------------------------------- bugs found


def test_superscript_digit_key_does_not_crash_tuples():
    rater = parse_rater_text('{"answers": {"0": 0.5, "²": 0.9}, "indices": [1, 2, 3], "descriptions": ["a", "b", "c"]}')
    assert [t.position for t in rater.tuples()] == [0]


def test_zero_padded_key_does_not_duplicate_a_tuple():
    rater = parse_rater_text('{"answers": {"0": 0.1, "00": 0.9}, "indices": [1], "descriptions": ["a"]}')
    got = rater.tuples()
    assert len({t.position for t in got}) == len(got)


def test_boolean_answer_is_rejected():
    with pytest.raises(RatingsError):
        parse_rater_text('{"answers": {"0": true}, "indices": [1], "descriptions": ["a"]}')
