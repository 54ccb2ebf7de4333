"""The core commands end to end, in-process and as a subprocess, on real files."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, REFERENCE_NPY

from socnav_stream.cli import main
from socnav_stream.features import FEATURE_NAMES, METRIC_NAMES


def test_features_npy_matches_reference(shared_data, tmp_path, capsys):
    out = tmp_path / "f.npy"
    rc = main(["features", str(EXAMPLE), "--context", MUSEUM, "--context-table", str(CONTEXT_CSV), "-o", str(out)])
    assert rc == 0
    x = np.load(out)
    assert x.shape == (84, 47) and x.dtype == np.float32
    assert np.abs(x - np.load(REFERENCE_NPY)).max() <= 1e-5


def test_features_json_named_values(shared_data, capsys):
    rc = main(["features", str(EXAMPLE), "--context-values", *["50"] * 10, "--json"])
    assert rc == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 84
    assert list(rows[0])[3:] == list(FEATURE_NAMES)
    assert rows[0]["urgency"] == 0.5 and rows[-1]["episode_end"] == 1.0


def test_features_unknown_context_is_one_line_error(shared_data, capsys):
    rc = main(["features", str(EXAMPLE), "--context", "museum", "--context-table", str(CONTEXT_CSV), "--json"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "unknown context 'museum'" in err and MUSEUM in err
    assert "Traceback" not in err


def test_features_needs_a_table_for_text(shared_data, capsys):
    rc = main(["features", str(EXAMPLE), "--context", MUSEUM, "--json"])
    assert rc == 1
    assert "needs a context table" in capsys.readouterr().err


def test_metrics_example_and_json(shared_data, capsys):
    assert main(["metrics", "--example"]) == 0
    out = capsys.readouterr().out
    assert "min_dist_human" in out and "path_efficiency" in out
    assert main(["metrics", str(EXAMPLE), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert set(METRIC_NAMES) <= set(row)
    assert row["steps"] == 84 and row["num_people"] == 5 and row["success"] == 0.0


def test_metrics_help_states_rules(capsys):
    try:
        main(["metrics", "--help"])
    except SystemExit:
        pass
    out = capsys.readouterr().out
    assert "intrusion_ratio_A: mean over kept steps" in out
    assert "min_ttc: min over kept steps" in out


def test_metrics_bad_file_exits_nonzero(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"sequence": [')
    assert main(["metrics", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.json" in err and "invalid JSON" in err and "Traceback" not in err


def test_schemas_check_detects_stale(tmp_path, capsys):
    assert main(["schemas", "--dir", str(tmp_path)]) == 0
    assert main(["schemas", "--check", "--dir", str(tmp_path)]) == 0
    (tmp_path / "trajectory.schema.json").write_text("{}")
    assert main(["schemas", "--check", "--dir", str(tmp_path)]) == 1
    assert "trajectory.schema.json" in capsys.readouterr().err


def test_checked_in_schemas_are_current():
    assert main(["schemas", "--check"]) == 0


def test_subprocess_no_traceback(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_bytes(b"\xff\xfe garbage")
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "metrics", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "not UTF-8" in proc.stderr and "Traceback" not in proc.stderr
