"""Start-up stays lazy: building the parser imports none of the heavy libraries (issue 11)."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("numpy", "pydantic", "sqlalchemy", "zenoh", "onnxruntime", "msgspec", "socnav_stream.wire.messages",
         "socnav_stream.spec", "socnav_stream.features", "socnav_stream.aggregator.assembly")


def _loaded_after(code: str) -> list[str]:
    probe = (f"import sys, json\n{code}\n"
             f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_help_and_parsing_import_nothing_heavy():
    code = ("import contextlib, io\nfrom socnav_stream.cli import build_parser, main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    main(['--help'])\n"
            "build_parser().parse_args(['score', 'x.json', '--json'])")
    assert _loaded_after(code) == []


def test_public_names_still_importable():
    code = ("from socnav_stream import FEATURE_NAMES, SocnavError, Trajectory, load_table, read_trajectory\n"
            "import socnav_stream\nassert all(getattr(socnav_stream, n) is not None for n in socnav_stream.__all__)")
    assert "socnav_stream.spec" in _loaded_after(code)


def test_cli_mode_choices_match_the_feature_modes():
    from socnav_stream.cli._core import MODES as CLI_MODES
    from socnav_stream.features import MODES

    assert tuple(CLI_MODES) == tuple(MODES)


def test_deferred_options_keep_their_place_in_the_help():
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "up", "--help"], capture_output=True,
                          text=True, check=True, env={"COLUMNS": "200", **_env()})
    out = proc.stdout
    assert out.index("--close-on-exit") < out.index("episode rules:") < out.index("Zenoh:")
    assert "--idle-timeout" in out and "--debug" in out
    assert out.index("--worker") < out.index("--debug")


def _env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k != "COLUMNS"}
