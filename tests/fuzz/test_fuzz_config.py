"""Fuzzing the config loader (tacflight.params): random typed and untyped tables, mutated
presets, random bytes and mutated config files give a Config or a ValueError that names the
dotted field, nothing else."""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tacflight.params import CONFIG_DIR, Config, from_table, load_config, read_table
from tests.fuzz import report, tally

FUZZ = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

SECTIONS: dict[str, type] = typing.get_type_hints(Config)
FIELDS: dict[str, set[str]] = {
    name: {f.name for f in dataclasses.fields(cls)} for name, cls in SECTIONS.items()}
PRESETS = ("tactical-greedy", "reckless-systematic")

floats = st.one_of(st.floats(), st.floats(-1e3, 1e3),
                   st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1.0, 1.0, 0.5, 2.0]),
                   st.integers(-5, 10**6))
ints = st.one_of(st.integers(-5, 100), st.integers(-2**63, 2**63),
                 st.sampled_from([0, 1, 2, 8192, 8193]))
junk = st.recursive(
    st.one_of(st.none(), st.booleans(), floats, ints, st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=5), inner, max_size=3)),
    max_leaves=6)


def typed(hint: Any) -> st.SearchStrategy[Any]:
    """Values of roughly the hinted type (right type, wrong sizes, odd numbers), or junk."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return st.one_of([typed(a) if a is not type(None) else st.none()
                          for a in typing.get_args(hint)])
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(typed(args[0]), max_size=40)
        return st.one_of(st.tuples(*[typed(a) for a in args]).map(list),
                         st.lists(typed(args[0]), max_size=len(args) + 2))
    if hint is float:
        return floats
    if hint is int:
        return ints
    if hint is bool:
        return st.booleans()
    if hint is str:
        return st.text(max_size=6)
    if dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        return st.fixed_dictionaries({}, optional={k: typed(v) for k, v in hints.items()})
    raise TypeError(hint)


config_tables = st.one_of(
    typed(Config),
    st.fixed_dictionaries({}, optional={
        **{name: st.one_of(
            st.dictionaries(st.sampled_from([*sorted(FIELDS[name]), "bogus"]),
                            st.one_of(junk, typed(SECTIONS[name])), max_size=5), junk)
           for name in SECTIONS},
        "bogus": junk}),
)


def names_a_field(msg: str) -> bool:
    """Whether a loader error starts with the dotted name of a section and one of its fields
    (``trajectory.dt_s must ...``, ``map.bounds_min_m[2] must ...``), an unknown key
    (``map.bogus is not a known parameter``) or a section (``map must be a table``)."""
    first = msg.split(" ", 1)[0].rstrip(",:")
    if " is not a known parameter" in msg:
        return True
    section, _, rest = first.partition(".")
    if section not in FIELDS:
        return False
    if not rest:
        return True
    field = re.split(r"[\[.]", rest, maxsplit=1)[0]
    return any(field.startswith(f) or f.startswith(field) for f in FIELDS[section])


def test_random_tables_are_configs_or_value_errors_naming_a_field() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(config_tables)
    def check(table: dict[str, Any]) -> None:
        outcome, value = tally(counts, lambda: from_table(Config, table, ""))
        if outcome == "rejected":
            assert names_a_field(str(value)), str(value)
        else:
            assert isinstance(value, Config)

    check()
    report("random_tables_are_configs_or_value_errors_naming_a_field", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


@st.composite
def mutated_presets(draw: st.DrawFn) -> tuple[dict[str, Any], str, str]:
    """A preset's merged table with one field set to a random value: (table, section,
    field)."""
    table = read_table(CONFIG_DIR / f"{draw(st.sampled_from(PRESETS))}.toml")
    table = {k: dict(v) if isinstance(v, dict) else v for k, v in table.items()}
    section = draw(st.sampled_from(sorted(SECTIONS)))
    field = draw(st.sampled_from(sorted(FIELDS[section])))
    hint = typing.get_type_hints(SECTIONS[section])[field]
    table.setdefault(section, {})[field] = draw(st.one_of(typed(hint), junk))
    return table, section, field


def test_mutated_presets_are_configs_or_value_errors_naming_the_section() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(mutated_presets())
    def check(case: tuple[dict[str, Any], str, str]) -> None:
        table, section, field = case
        outcome, value = tally(counts, lambda: from_table(Config, table, ""))
        if outcome == "rejected":
            msg = str(value)
            # Usually the field itself; a cross-field check may name its partner, but always
            # in the same section.
            assert names_a_field(msg) and msg.startswith(f"{section}."), (field, msg)

    check()
    report("mutated_presets_are_configs_or_value_errors_naming_the_section", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


@st.composite
def config_files(draw: st.DrawFn) -> bytes:
    """Random bytes, or a preset file (with its extends resolved into one file) with a few
    bytes replaced, inserted or cut."""
    if draw(st.booleans()):
        return draw(st.binary(max_size=300))
    name = draw(st.sampled_from(["trajectory/tactical", "goals/greedy", "vehicle/default"]))
    text = bytearray((CONFIG_DIR / f"{name}.toml").read_bytes())
    text = bytearray(re.sub(rb"(?m)^extends.*$", b"", bytes(text)))
    for _ in range(draw(st.integers(1, 4))):
        pos = draw(st.integers(0, len(text)))
        cut = draw(st.integers(0, 6))
        text[pos : pos + cut] = draw(st.one_of(st.binary(max_size=4), st.sampled_from(
            [b"[", b"]", b"=", b"\"", b"\n", b"nan", b"-inf", b"-", b"1e999", b"[map]\n",
             b"extends = 3\n", b"true"])))
    return bytes(text)


def test_random_and_mutated_config_files_are_configs_or_value_errors(tmp_path: Path) -> None:
    counts: Counter[str] = Counter()
    path = tmp_path / "fuzz.toml"

    @FUZZ
    @given(config_files())
    def check(data: bytes) -> None:
        path.write_bytes(data)
        tally(counts, lambda: load_config(path))

    check()
    report("random_and_mutated_config_files_are_configs_or_value_errors", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


# --------------------------------------------------------------------------------------------
# Inputs that once broke the loader (tacflight/params.py): regression tests
# --------------------------------------------------------------------------------------------

HUGE = 10**400
"""A TOML integer tomllib parses and no float can hold."""


def test_integer_beyond_float_range_is_a_value_error_naming_the_field(tmp_path: Path) -> None:
    path = tmp_path / "huge.toml"
    path.write_text(f"[map]\nvoxel_size_m = {HUGE}\n")
    with pytest.raises(ValueError, match=r"map\.voxel_size_m"):
        load_config(path)


def test_deeply_nested_toml_is_a_value_error(tmp_path: Path) -> None:
    path = tmp_path / "deep.toml"
    path.write_text("[map]\nvoxel_size_m = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError, match="deep.toml"):
        load_config(path)
