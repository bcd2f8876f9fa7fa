"""`cellctl config`: a valid file prints its values, an invalid one names the key and exits 1."""

from __future__ import annotations

import json
from pathlib import Path

from cellctl.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "cellctl.example.toml"


def test_valid_example_prints_json(capsys):
    assert main(["config", str(EXAMPLE), "--json"]) == 0
    values = json.loads(capsys.readouterr().out)
    assert values["ssm"]["v_human_m_s"] == 1.6


def test_invalid_file_names_the_key_and_exits_1(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[ssm]\nt_react_s = -1\n")
    assert main(["config", str(bad)]) == 1
    assert "ssm.t_react_s" in capsys.readouterr().err
