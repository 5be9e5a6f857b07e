"""TOML read within what Python reads safely: deep nesting, long integers and large files are
one :class:`TomlLimitError` saying where, never a RecursionError or Python's own ValueError;
brackets in strings and comments do not count; what stays within the limits reads as tomllib
reads it."""

from __future__ import annotations

import pytest

from rehab_ilc.io import tomlfile
from rehab_ilc.io.config import ConfigError, load_config
from rehab_ilc.io.tomlfile import MAX_INT_DIGITS, MAX_NESTING, TomlLimitError, loads, read, tomllib

DEEP = 5000  # far past what tomllib's recursion reaches (about 490 levels)


@pytest.mark.parametrize(
    "text, where",
    [
        ("[controller]\nkp = " + "[" * DEEP + "]" * DEEP + "\n", "line 2 (controller.kp)"),
        ("x = " + "{a = " * DEEP + "1" + "}" * DEEP + "\n", "line 1 (x)"),
        ("[arm]\nmasses = [\n  1,\n  " + "[" * DEEP + "\n", "line 4 (arm.masses)"),  # unclosed, over lines
    ],
    ids=["array", "inline table", "unclosed"],
)
def test_brackets_nested_past_the_limit_are_refused_before_parsing(text, where):
    with pytest.raises(TomlLimitError) as err:
        loads(text)
    assert err.value.where == where
    assert f"at most {MAX_NESTING} levels" in str(err.value)
    assert "\n" not in str(err.value)


def test_tables_nested_past_the_limit_by_dotted_keys_are_refused_naming_the_path():
    # dotted keys and headers nest without a bracket: the parsed data is checked too
    for text in ("a." * DEEP + "b = 1\n", "[" + "a." * DEEP + "b]\nx = 1\n"):
        with pytest.raises(TomlLimitError) as err:
            loads(text)
        assert err.value.where.startswith("a.a.a.a.a.a...")


def test_nesting_at_the_limit_reads_as_tomllib_reads_it():
    text = "x = " + "[" * MAX_NESTING + "1" + "]" * MAX_NESTING + "\n"
    assert loads(text) == tomllib.loads(text)
    with pytest.raises(TomlLimitError):
        loads("y = [" + text.removeprefix("x = ").strip() + "]")


def test_brackets_in_strings_and_comments_do_not_count():
    text = (
        f'a = "{"[" * 100}"\n'
        f"b = '{'{' * 100}'\n"
        f'c = """\n{"[" * 100}\n"""\n'
        f"d = '''{'[' * 100}'''\n"
        f"# {'[' * 100}\n"
        f'e = "\\"{"[" * 100}"\n'
        "f = [[1, 2], [3, 4]]\n"
    )
    assert loads(text) == tomllib.loads(text)


@pytest.mark.parametrize(
    "text, where",
    [
        ("[simulation]\niterations = " + "9" * (MAX_INT_DIGITS + 1) + "\n", "line 2 (simulation.iterations)"),
        ("[a]\nx = [\n  1,\n  -" + "1_2" * 3000 + ",\n]\n", "line 4 (a.x)"),
    ],
    ids=["a key's value", "in an array"],
)
def test_an_integer_past_pythons_digit_limit_is_refused_naming_the_key(text, where):
    with pytest.raises(ValueError):
        tomllib.loads(text)  # what Python alone does: a ValueError pointing at sys.set_int_max_str_digits
    with pytest.raises(TomlLimitError) as err:
        loads(text)
    assert err.value.where == where
    assert f"at most {MAX_INT_DIGITS} digits" in str(err.value)
    assert "set_int_max_str_digits" not in str(err.value)


def test_long_floats_and_integers_within_the_limit_read():
    text = "a = " + "9" * MAX_INT_DIGITS + "\nb = " + "9" * 5000 + ".5\n"
    assert loads(text) == tomllib.loads(text)


def test_a_file_larger_than_the_limit_is_refused_unread(tmp_path, monkeypatch):
    monkeypatch.setattr(tomlfile, "MAX_BYTES", 1000)
    f = tmp_path / "big.toml"
    f.write_text("# " + "x" * 2000 + "\n")
    with pytest.raises(TomlLimitError, match="at most"):
        read(f)


def test_a_deep_config_file_and_set_value_are_a_config_error(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("[controller]\nkp = " + "[" * DEEP + "]" * DEEP + "\n")
    with pytest.raises(ConfigError, match=rf"^CONFIG: {f}: line 2 \(controller\.kp\): .*at most {MAX_NESTING}"):
        load_config(f)
    with pytest.raises(ConfigError, match=rf"^--set: controller\.kp: .*at most {MAX_NESTING} levels"):
        load_config(overrides=["controller.kp=" + "[" * DEEP + "]" * DEEP])
    with pytest.raises(ConfigError, match=rf"^--set: arm\.x\.x.*at most {MAX_NESTING} dotted parts"):
        load_config(overrides=["arm." + "x." * DEEP + "y=1"])


def test_a_parse_error_naming_a_long_key_path_is_cut_keeping_where():
    text = "[" + "a." * 2000 + "b]\n[" + "a." * 2000 + "b]\n"
    with pytest.raises(tomllib.TOMLDecodeError) as err:
        tomllib.loads(text)
    assert len(str(err.value)) > 5000  # what tomllib alone says
    with pytest.raises(tomllib.TOMLDecodeError) as err:
        loads(text)
    assert len(str(err.value)) <= tomlfile.MAX_MESSAGE and str(err.value).endswith("(at line 2, column 4003)")
