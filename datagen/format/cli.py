"""The command-line scaffold of every tool (`datagen`, `yolopose`, the pipelines): bad input is one line.

A usage error, a YAML config file that cannot be used and a pydantic validation error all become a single line
`TOOL: error: ...` (exit code 2) instead of a usage block or a traceback. Light imports only (argparse, yaml,
pydantic), so any CLI can use it.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, NoReturn

import yaml
from pydantic import BaseModel, ValidationError

EXIT_BAD_INPUT = 2
# What bad input raises, in every tool: each project error about input is a ValueError (ConfigError, DatasetError,
# ObjectSetError, BopFormatError, CheckpointError, ...) and a file that cannot be read or written an OSError. A tool
# adds its own runtime errors; anything else is a bug and keeps its traceback.
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, OSError)


class ConfigError(ValueError):
    """A config file, override or field that cannot be used; the message is one line naming the file and the field."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one `TOOL: error: COMMAND: message (see TOOL COMMAND --help)` line.

    A value starting with a dash and a digit (`-1`, `-0.5`, `-1:2`) is a value, not a flag: argparse's own test
    takes only plain numbers, so `--shard-range -1:2` failed as "expected one argument" instead of naming the range.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> NoReturn:
        tool, _, command = self.prog.partition(" ")
        sys.stderr.write(f"{tool}: error: {command + ': ' if command else ''}{message} (see {self.prog} --help)\n")
        sys.exit(EXIT_BAD_INPUT)


def one_line(err: BaseException | str) -> str:
    """An error message on one line (every run of whitespace, newlines included, becomes a space)."""
    return " ".join(str(err).split()) or type(err).__name__


def note(message: str, tool: str = "datagen") -> None:
    """A one-line `TOOL: note: ...` on stderr: something the run adjusted or noticed that the user should know."""
    sys.stderr.write(f"{tool}: note: {one_line(message)}\n")


def add_no_verify_checksums(parser: argparse.ArgumentParser) -> None:
    """`--no-verify-checksums` (args.verify_checksums False): read shards without hashing them against the manifest
    (their sizes are still checked), for data verified already; every command that reads shards takes it."""
    parser.add_argument(
        "--no-verify-checksums",
        dest="verify_checksums",
        action="store_false",
        help="do not hash the shards against their manifest checksums (sizes are still checked)",
    )


def int_list(text: str) -> list[int]:
    """An argparse type: '1,2,5' -> [1, 2, 5]."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def field_help(model: type[BaseModel], name: str) -> str:
    """A flag's help: the config field's description, plus its plain default (none for None, switches, factories)."""
    field = model.model_fields[name]
    default = field.default
    shown = not field.is_required() and field.default_factory is None
    shown = shown and default is not None and not isinstance(default, bool)
    return f"{field.description}{f' (default: {default})' if shown else ''}"


def load_yaml_mapping(path: Path, content: str = "fields") -> dict[str, Any]:
    """A YAML file whose top level is a mapping (of `content`, named in the error); an empty file is {}."""
    try:
        tree = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{path}: cannot read it: {err.strerror}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid YAML ({yaml_problem(err)})") from None
    if tree is None:
        return {}
    if not isinstance(tree, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of {content}, got {type(tree).__name__}")
    return tree


def yaml_problem(err: Exception) -> str:
    """What is wrong with a YAML text, on one line: 'line L, column C: problem, context' when PyYAML knows where."""
    if isinstance(err, yaml.MarkedYAMLError) and err.problem and err.problem_mark is not None:
        mark = err.problem_mark
        context = f", {err.context}" if err.context else ""
        return f"line {mark.line + 1}, column {mark.column + 1}: {err.problem}{context}"
    return one_line(err)


def format_validation_error(err: ValidationError, source: str, model: type[BaseModel] | None = None) -> str:
    """The first problem as 'source: field.path: message (got value)', plus how many more there are.

    With the validated `model`, an unknown key names the nearest known one (did you mean ...?) or lists the
    section's keys, and a missing field says what it is and gives the `key=value` that sets it (its example).
    """
    # An unknown key first: a missing field is often the same key misspelt.
    errors = sorted(err.errors(include_url=False), key=lambda error: error["type"] != "extra_forbidden")
    first = errors[0]
    loc = ".".join(str(part) for part in first["loc"]) or "(top level)"
    message = first["msg"].removeprefix("Value error, ")
    # A whole section as the input (model-level checks) would only repeat the config: show values only.
    shown = "input" in first and first["type"] != "missing" and not isinstance(first["input"], dict)
    if model is not None and first["type"] == "extra_forbidden":
        message = _unknown_key(model, first["loc"])
    elif model is not None and first["type"] == "missing":
        message = _missing_field(model, first["loc"], loc)
    got = f" (got {_short(first['input'])})" if shown else ""
    more = f" [and {len(errors) - 1} more problem(s)]" if len(errors) > 1 else ""
    return f"{source}: {loc}: {message}{got}{more}"


def _section(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The config class of the section at `loc` (field names and list indices) inside `model`, if one is."""
    section: type[BaseModel] | None = model
    for part in loc:
        if isinstance(part, int):
            continue  # a list item: the list's item class is already taken below
        field = section.model_fields.get(str(part)) if section is not None else None
        section = None if field is None else _model_in(field.annotation)
    return section


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The config class an annotation holds: itself, or inside Optional / list / tuple / dict."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType, list, tuple, dict, typing.Annotated):
        for arg in typing.get_args(annotation):
            found = _model_in(arg)
            if found is not None:
                return found
    return None


def _unknown_key(model: type[BaseModel], loc: tuple) -> str:
    section = _section(model, loc[:-1])
    if section is None:
        return "unknown key"
    keys = list(section.model_fields)
    prefix = "".join(f"{part}." for part in loc[:-1])
    close = difflib.get_close_matches(str(loc[-1]), keys, n=1, cutoff=0.6)
    if close:
        return f"unknown key (did you mean {prefix}{close[0]}?)"
    return f"unknown key (the keys{f' of {prefix[:-1]}' if prefix else ''}: {', '.join(keys)})"


def _missing_field(model: type[BaseModel], loc: tuple, key: str) -> str:
    section = _section(model, loc[:-1])
    field = section.model_fields.get(str(loc[-1])) if section is not None else None
    if field is None:
        return "Field required"
    what = f" ({field.description})" if field.description else ""
    inner = _model_in(field.annotation)
    if inner is not None:
        return f"Field required{what}: a section with the keys {', '.join(inner.model_fields)}"
    example = f"{key}={field.examples[0]}" if field.examples else f"{key}=VALUE"
    return f"Field required{what}: give {example}"


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
