"""cellctl.toml: validation errors name the key; the shipped example parses to the defaults.

Regenerate the example after a schema change with ``python tests/unit/test_config.py --write``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tomllib
from pathlib import Path

import pytest

from cellctl.config import CellConfig, ConfigError, load_config, parse_config

EXAMPLE = Path(__file__).resolve().parents[2] / "cellctl.example.toml"
FULLY_LISTED = ("robot", "limits", "ssm", "capsules", "human")  # every key of these must be in the example


# ------------------------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"bogus": {}}, "bogus"),
        ({"ssm": {"v_humann_m_s": 1.6}}, "ssm.v_humann_m_s"),
        ({"capsules": {"tool_lenght_m": 0.1}}, "capsules.tool_lenght_m"),
    ],
)
def test_unknown_key_is_named(raw, key):
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    assert err.value.key == key
    assert key in str(err.value) and "unknown key" in str(err.value)


@pytest.mark.parametrize(
    ("raw", "key", "words"),
    [
        ({"ssm": {"t_react_s": -0.1}}, "ssm.t_react_s", "below the minimum"),
        ({"ssm": {"a_brake_m_s2": 100.0}}, "ssm.a_brake_m_s2", "above the maximum"),
        ({"limits": {"qd_max_rad_s": [2.0, 2.0, 3.0, 3.0, 3.0, 9.0]}}, "limits.qd_max_rad_s", "above the maximum"),
        ({"human": {"max_age_s": 0.0}}, "human.max_age_s", "below the minimum"),
        ({"robot": {"rtde_port": 70000}}, "robot.rtde_port", "above the maximum"),
        ({"ssm": {"v_human_m_s": float("nan")}}, "ssm.v_human_m_s", "not a finite"),
    ],
)
def test_out_of_range_is_named(raw, key, words):
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    assert err.value.key == key
    assert words in str(err.value)


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"ssm": {"t_react_s": "fast"}}, "ssm.t_react_s"),
        ({"ssm": {"t_react_s": True}}, "ssm.t_react_s"),
        ({"robot": {"rtde_port": 30004.5}}, "robot.rtde_port"),
        ({"robot": {"host": 127}}, "robot.host"),
        ({"limits": {"qd_max_rad_s": 2.0}}, "limits.qd_max_rad_s"),
        ({"limits": {"qd_max_rad_s": [2.0, 2.0, 3.0, 3.0, 3.0, "x"]}}, "limits.qd_max_rad_s[5]"),
        ({"loop": {"realtime": "yes"}}, "loop.realtime"),
    ],
)
def test_wrong_type_is_named(raw, key):
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    assert err.value.key == key


def test_section_of_wrong_type_is_named_exactly():
    with pytest.raises(ConfigError, match="expected a table") as err:
        parse_config({"ssm": 3})
    assert err.value.key == "ssm"


def test_wrong_length_and_choice_are_named():
    with pytest.raises(ConfigError, match=r"limits\.qdd_max_rad_s2: expected 6 values, got 5"):
        parse_config({"limits": {"qdd_max_rad_s2": [5.0] * 5}})
    with pytest.raises(ConfigError, match=r"ssm\.solver: 'cvxgen' is not one of"):
        parse_config({"ssm": {"solver": "cvxgen"}})


def test_int_accepted_for_float_and_values_kept():
    cfg = parse_config({"ssm": {"a_brake_m_s2": 3, "solver": "piqp"}, "human": {"max_age_s": 0.05}})
    assert cfg.ssm.a_brake_m_s2 == 3.0 and isinstance(cfg.ssm.a_brake_m_s2, float)
    assert cfg.ssm.solver == "piqp"
    assert cfg.human.max_age_s == 0.05
    assert cfg.ssm.t_react_s == CellConfig().ssm.t_react_s  # untouched keys keep their defaults


def test_load_config_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[ssm\nv_human_m_s = 1.6\n")
    with pytest.raises(ConfigError, match="not valid TOML") as err:
        load_config(bad)
    assert err.value.key == str(bad)
    good = tmp_path / "good.toml"
    good.write_text("[ssm]\nt_react_s = 0.2\n")
    assert load_config(good).ssm.t_react_s == 0.2
    assert load_config(None) == CellConfig()


def test_digest_changes_with_the_configuration():
    assert CellConfig().digest() == CellConfig().digest()
    assert parse_config({"ssm": {"t_react_s": 0.2}}).digest() != CellConfig().digest()


# ------------------------------------------------------------------------------------ example
def test_example_file_parses_and_documents_the_defaults():
    raw = tomllib.loads(EXAMPLE.read_text())
    cfg = load_config(EXAMPLE)
    defaults = CellConfig()
    for section in dataclasses.fields(CellConfig):
        assert section.name in raw, f"section [{section.name}] missing from {EXAMPLE.name}"
        default_section = dataclasses.asdict(getattr(defaults, section.name))
        for key, value in raw[section.name].items():
            assert json.dumps(value) == json.dumps(default_section[key]) or value == default_section[key], (
                f"{section.name}.{key} in {EXAMPLE.name} is {value!r}, the default is {default_section[key]!r}"
            )
        if section.name in FULLY_LISTED:
            missing = set(default_section) - set(raw[section.name])
            assert not missing, f"{EXAMPLE.name} lacks {section.name}.{sorted(missing)}"
    assert cfg.ssm == defaults.ssm and cfg.human == defaults.human and cfg.limits == defaults.limits


def test_example_file_has_a_comment_for_every_key():
    lines = EXAMPLE.read_text().splitlines()
    in_subtable = False
    for i, line in enumerate(lines):
        if line.startswith("["):
            in_subtable = "." in line  # [section.table]: a named dict, its entries are data
        elif "=" in line and not line.startswith("#") and not in_subtable and not lines[i - 1].startswith("#"):
            pytest.fail(f"{EXAMPLE.name}:{i + 1}: key without a comment: {line}")


# ------------------------------------------------------------------------------------ generator
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _limits_text(meta) -> str:
    parts = []
    if meta.get("lo") is not None or meta.get("hi") is not None:
        parts.append(f"range {meta.get('lo')}..{meta.get('hi')}")
    if meta.get("choices"):
        parts.append("one of " + ", ".join(map(str, meta["choices"])))
    if meta.get("length"):
        parts.append(f"{meta['length']} values")
    return f" ({'; '.join(parts)})" if parts else ""


def render_example() -> str:
    """The example file as the schema describes it (defaults, docs, ranges)."""
    out = [
        "# cellctl.example.toml: every section of cellctl.toml with its default value.",
        "# The defaults describe the simulated UR10e cell. Unknown keys and out-of-range values are",
        "# errors that name the key. SI units throughout: m, s, rad, rad/s, rad/s², m/s, m/s².",
        "# Copy to cellctl.toml and change what your cell needs; omitted keys keep their defaults.",
        "# cellctl is not safety-rated: set every limit that protects a person in the UR10e safety",
        "# configuration too (reference/safety.md §0).",
        "",
    ]
    cfg = CellConfig()
    for section in dataclasses.fields(CellConfig):
        values = getattr(cfg, section.name)
        out.append(f"[{section.name}]")
        tables = []
        for fld in dataclasses.fields(values):
            value = getattr(values, fld.name)
            if isinstance(value, dict):
                tables.append((fld, value))
                continue
            out.append(f"# {fld.metadata.get('doc', '')}{_limits_text(fld.metadata)}")
            out.append(f"{fld.name} = {_toml_value(value)}")
        for fld, value in tables:
            out.append(f"# {fld.metadata.get('doc', '')}")
            out.append(f"[{section.name}.{fld.name}]")
            out.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
        out.append("")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    if "--write" in sys.argv:
        EXAMPLE.write_text(render_example())
        print(f"wrote {EXAMPLE}")
    else:
        print(render_example(), end="")
