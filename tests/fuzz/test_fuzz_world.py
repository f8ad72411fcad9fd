"""Fuzzing the world loader (sitl.world): random tables, mutated valid tables, random bytes
and mutated world files give a World or a ValueError naming the source, nothing else."""

from __future__ import annotations

import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl.world import WORLDS_DIR, World, load_world
from tests.fuzz import report, tally

FUZZ = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

SOURCE = "<fuzz>"

# Numbers as TOML can carry them (integers within 64 bits; the huge-integer case has its own
# test below), and anything else a table could hold.
numbers = st.one_of(st.floats(), st.floats(-40, 40), st.integers(-40, 40),
                    st.integers(-2**64, 2**64), st.sampled_from([0.0, -0.0, 1e308, -1e-308]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=6))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=3)),
    max_leaves=8)
vectors = st.one_of(st.lists(numbers, min_size=3, max_size=3), st.lists(numbers, max_size=5),
                    values)
boxes = st.one_of(st.fixed_dictionaries({"min": vectors, "max": vectors}),
                  st.dictionaries(st.sampled_from(["min", "max", "size", ""]), vectors,
                                  max_size=3), values)
world_tables = st.fixed_dictionaries({}, optional={
    "name": st.one_of(st.text(max_size=5), values),
    "bounds_min": vectors, "bounds_max": vectors, "start": vectors,
    "start_yaw_deg": st.one_of(numbers, values),
    "boxes": st.one_of(st.lists(boxes, max_size=5), values),
    "extra": values,
})


def bundled_tables() -> dict[str, dict[str, Any]]:
    return {p.stem: tomllib.loads(p.read_text()) for p in sorted(WORLDS_DIR.glob("*.toml"))}


BUNDLED = bundled_tables()


@st.composite
def mutated_tables(draw: st.DrawFn) -> tuple[dict[str, Any], str]:
    """A bundled world's table with one change, and the key that changed."""
    table = dict(BUNDLED[draw(st.sampled_from(sorted(BUNDLED)))])
    table["boxes"] = [dict(b) for b in table.get("boxes", [])]
    kind = draw(st.sampled_from(["set", "delete", "add", "box", "box_entry"]))
    if kind == "set":
        key = draw(st.sampled_from(["name", "bounds_min", "bounds_max", "start",
                                    "start_yaw_deg", "boxes"]))
        table[key] = draw(st.one_of(vectors, values))
    elif kind == "delete":
        key = draw(st.sampled_from(sorted(table)))
        del table[key]
    elif kind == "add":
        key = draw(st.text(min_size=1, max_size=6).filter(lambda k: k not in table))
        table[key] = draw(values)
    else:
        i = draw(st.integers(0, len(table["boxes"]) - 1))
        key = f"boxes[{i}]"
        corner = draw(st.sampled_from(["min", "max"]))
        if kind == "box":
            table["boxes"][i][corner] = draw(vectors)
        else:
            vec = list(table["boxes"][i][corner])
            vec[draw(st.integers(0, 2))] = draw(st.one_of(numbers, values))
            table["boxes"][i][corner] = vec
    return table, key


def test_random_tables_are_worlds_or_value_errors_naming_the_source() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(world_tables)
    def check(table: dict[str, Any]) -> None:
        outcome, value = tally(counts, lambda: World.from_table(table, source=SOURCE))
        if outcome == "rejected":
            assert str(value).startswith(f"{SOURCE}: "), value
        else:
            assert isinstance(value, World)

    check()
    report("random_tables_are_worlds_or_value_errors_naming_the_source", counts)
    assert counts["rejected"] > 0 and sum(counts.values()) >= 100, counts


def test_mutated_bundled_worlds_are_worlds_or_value_errors_naming_what_is_wrong() -> None:
    counts: Counter[str] = Counter()

    @FUZZ
    @given(mutated_tables())
    def check(case: tuple[dict[str, Any], str]) -> None:
        table, key = case
        outcome, value = tally(counts, lambda: World.from_table(table, source=SOURCE))
        if outcome == "rejected":
            msg = str(value)
            # The key that changed, or what it clashes with: the start, a box, the bounds.
            named = key.split("[")[0] in msg or any(
                word in msg for word in ("start", "boxes[", "bounds"))
            assert msg.startswith(f"{SOURCE}: ") and named, (key, msg)

    check()
    report("mutated_bundled_worlds_are_worlds_or_value_errors_naming_what_is_wrong", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


@st.composite
def world_files(draw: st.DrawFn) -> bytes:
    """Random bytes, or a bundled world file with a few bytes replaced, inserted or cut."""
    if draw(st.booleans()):
        return draw(st.binary(max_size=400))
    text = bytearray((WORLDS_DIR / f"{draw(st.sampled_from(sorted(BUNDLED)))}.toml").read_bytes())
    for _ in range(draw(st.integers(1, 4))):
        pos = draw(st.integers(0, len(text)))
        cut = draw(st.integers(0, 6))
        text[pos : pos + cut] = draw(st.one_of(st.binary(max_size=4), st.sampled_from(
            [b"[", b"]", b"=", b"\"", b"\n", b"nan", b"inf", b"-", b"1e999", b"[[boxes]]\n"])))
    return bytes(text)


def test_random_and_mutated_world_files_are_worlds_or_value_errors(tmp_path: Path) -> None:
    counts: Counter[str] = Counter()
    path = tmp_path / "fuzz.toml"

    @FUZZ
    @given(world_files())
    def check(data: bytes) -> None:
        path.write_bytes(data)
        tally(counts, lambda: load_world(path))

    check()
    report("random_and_mutated_world_files_are_worlds_or_value_errors", counts)
    assert counts["rejected"] > 0 and counts["accepted"] > 0, counts


# --------------------------------------------------------------------------------------------
# Inputs that once broke the loader (sitl/world.py): regression tests.
# --------------------------------------------------------------------------------------------

HUGE = 10**400
"""A TOML integer tomllib parses and no float can hold."""


def _valid_table(**over: Any) -> dict[str, Any]:
    table: dict[str, Any] = {"name": "w", "bounds_min": [0, 0, 0], "bounds_max": [4, 4, 3],
                             "start": [1.0, 1.0, 1.0]}
    table.update(over)
    return table


@pytest.mark.parametrize("over", [{"bounds_max": [HUGE, 4, 3]}, {"start_yaw_deg": HUGE},
                                  {"boxes": [{"min": [0, 0, 0], "max": [1, 1, HUGE]}]}])
def test_integers_beyond_float_range_are_value_errors(over: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="bounds_max|start_yaw_deg|boxes"):
        World.from_table(_valid_table(**over), source=SOURCE)


@pytest.mark.parametrize("nested", ["[" * 5000 + "]" * 5000, "{a=" * 5000 + "1" + "}" * 5000])
def test_deeply_nested_toml_is_a_value_error(tmp_path: Path, nested: str) -> None:
    path = tmp_path / "deep.toml"
    path.write_text(f"name = {nested}\n")
    with pytest.raises(ValueError, match="deep.toml"):
        load_world(path)


def test_huge_integer_in_a_world_file_reaches_the_loader(tmp_path: Path) -> None:
    """The huge-integer case is reachable from a file, not only from a table."""
    path = tmp_path / "huge.toml"
    path.write_text(f'name = "w"\nbounds_min = [0, 0, 0]\nbounds_max = [{HUGE}, 4, 3]\n'
                    'start = [1.0, 1.0, 1.0]\n')
    assert tomllib.loads(path.read_text())["bounds_max"][0] == HUGE
