"""datagen.format.cli, the scaffold of every command line: one-line usage, YAML and validation errors."""

import argparse

import pytest
from pydantic import BaseModel, Field, ValidationError

from datagen.format.cli import (
    EXIT_BAD_INPUT,
    ConfigError,
    OneLineParser,
    field_help,
    format_validation_error,
    int_list,
    load_yaml_mapping,
    one_line,
)


def _parser() -> OneLineParser:
    parser = OneLineParser(prog="tool")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--ids", type=int_list)
    return parser


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "--ids", "1,x"], "tool: error: run: argument --ids: expected comma-separated integers, got '1,x'"),
        (["nothing"], "tool: error: argument command: invalid choice: 'nothing'"),
    ],
)
def test_usage_errors_are_one_line_naming_tool_and_command(capsys, argv, expected):
    with pytest.raises(SystemExit) as info:
        _parser().parse_args(argv)
    assert info.value.code == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(expected) and "--help)" in err


def test_int_list():
    assert int_list("1, 2,5,") == [1, 2, 5]
    with pytest.raises(argparse.ArgumentTypeError, match="comma-separated integers"):
        int_list("a")


def test_one_line():
    assert one_line(ValueError("first\n  second\tthird ")) == "first second third"
    assert one_line(KeyError()) == "KeyError"


def test_yaml_mapping(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("a: 1\nb: [2, 3]\n")
    assert load_yaml_mapping(good) == {"a": 1, "b": [2, 3]}
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_yaml_mapping(empty) == {}
    cases = {
        "missing.yaml": (None, r"missing\.yaml: cannot read it: No such file"),
        "bad.yaml": ("a: [1\n", r"bad\.yaml: not valid YAML \(line 2, column 1: expected ',' or '\]'"),
        "list.yaml": ("- a\n", r"list\.yaml: the top level must be a mapping of sections, got list"),
    }
    for name, (text, match) in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        with pytest.raises(ConfigError, match=match) as info:
            load_yaml_mapping(tmp_path / name, "sections")
        assert "\n" not in str(info.value)


class _Inner(BaseModel):
    lr: float = Field(1e-4, gt=0, description="learning rate")


class _Outer(BaseModel):
    inner: _Inner = Field(default_factory=_Inner)
    name: str = Field(description="run name")
    flag: bool = Field(False, description="a switch")


def test_validation_error_is_one_line_first_problem_and_count():
    with pytest.raises(ValidationError) as info:
        _Outer.model_validate({"inner": {"lr": -1}, "flag": "maybe"})
    message = format_validation_error(info.value, "run.yaml")
    assert message == "run.yaml: inner.lr: Input should be greater than 0 (got -1) [and 2 more problem(s)]"


def test_field_help_shows_defaults_but_not_none_or_false():
    assert field_help(_Inner, "lr") == "learning rate (default: 0.0001)"
    assert field_help(_Outer, "name") == "run name"
    assert field_help(_Outer, "flag") == "a switch"


def test_values_starting_with_a_dash_and_a_digit_are_values_not_flags():
    parser = OneLineParser(prog="tool")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--range")
    run.add_argument("--offset", type=float)
    run.add_argument("-v", action="store_true")
    args = parser.parse_args(["run", "--range", "-1:2", "--offset", "-.5", "-v"])
    assert (args.range, args.offset, args.v) == ("-1:2", -0.5, True)
