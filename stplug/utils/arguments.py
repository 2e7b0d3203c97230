"""Command-line argument types: every value is checked when it is parsed, before any work starts.

Each function is an ``argparse`` ``type=``: it returns the converted value or raises
``argparse.ArgumentTypeError``, so a bad value ends the command at once with argparse's one-line
``error: argument --name: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import shlex
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from .atomic import leftover_of

USAGE_ERROR = 2  # argparse's exit status for bad input


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser whose bad input ends the command with one line on stderr and exit status 2, naming
    ``--help`` instead of printing the whole usage block."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(USAGE_ERROR, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")

    def parse_known_args(self, args: Sequence[str] | None = None, namespace: Any = None) -> tuple[Any, list[str]]:  # type: ignore[override]
        """argparse's, and an option of several values (``--types A B``, ``--files X Y``) that names one twice is
        an error: it would be counted twice, never what was meant."""
        parsed, rest = super().parse_known_args(args, namespace)
        for action in self._actions:
            values = getattr(parsed, action.dest, None)
            if action.nargs not in ("+", "*") or not isinstance(values, list) or values is action.default:
                continue
            if not all(isinstance(v, (str, os.PathLike)) for v in values):
                continue  # an appended list of lists (--grid): checked by its own parser
            same = [os.path.realpath(v) if isinstance(v, os.PathLike) else v for v in values]
            repeated = list(dict.fromkeys(str(v) for i, v in enumerate(values) if same[i] in same[:i]))
            if repeated:
                self.error(f"argument {'/'.join(action.option_strings)}: {', '.join(repeated)} given more than once")
        return parsed, rest


MAX_SEEDS = 100_000  # seeds one list may name: more is a typo, not a run
MAX_DURATION_S = 3600.0  # s of closed loop a command may be asked for (a scenario is 15 s)
WORKERS_PER_CORE = 4  # processes a command may start per CPU core (each is one torch thread, about 400 MB)
MAX_EPOCHS = 10_000  # training epochs a command may be asked for (the recipes train 5 to 30): more is a typo
_RANGE = re.compile(r"^(\d+)(?:-(\d+))?$")


def parse_seeds(text: str) -> list[int]:
    """'0-9', '0,3,5', '7' or a mix ('0-2,7') -> seeds, ascending ranges of non-negative integers.

    Anything else (a negative seed, 'abc', '1-2-3', a descending range '5-1', a repeated
    seed, an empty list) is a ValueError that quotes the text and says what is expected.
    """
    expected = "expected non-negative seeds as a range '0-9', a list '0,3,5' or one seed '7'"
    out: list[int] = []
    for part in str(text).split(","):
        match = _RANGE.match(part.strip())
        if match is None:
            raise ValueError(f"seeds {text!r}: {part.strip()!r} is not a seed or a range; {expected}")
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"seeds {text!r}: the range {part.strip()!r} is empty (it runs downwards); {expected}")
        if len(out) + hi - lo + 1 > MAX_SEEDS:
            raise ValueError(f"seeds {text!r}: more than {MAX_SEEDS} seeds; name fewer")
        out += range(lo, hi + 1)
    seen: set[int] = set()
    repeated = sorted({s for s in out if s in seen or seen.add(s)})  # one pass: linear in the seeds
    if repeated:
        raise ValueError(f"seeds {text!r}: seed(s) {repeated} appear more than once")
    return out


def seeds_text(text: str) -> str:
    """A seed list as written (checked by parse_seeds); the text itself is kept, as configurations store it."""
    try:
        parse_seeds(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err
    return text


def _number(kind: Callable[[str], float], test: Callable[[float], bool], what: str) -> Callable[[str], float]:
    def convert(text: str) -> float:
        try:
            value = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from err
        if not math.isfinite(value) or not test(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return value

    convert.__name__ = what.replace(" ", "_")
    return convert


non_negative_int = _number(int, lambda v: v >= 0, "an integer >= 0")
positive_int = _number(int, lambda v: v >= 1, "an integer >= 1")
positive_float = _number(float, lambda v: v > 0, "a number > 0")
non_negative_float = _number(float, lambda v: v >= 0, "a number >= 0")
share = _number(float, lambda v: 0 <= v < 1, "a share in [0, 1)")
duration_s = _number(float, lambda v: 0 < v <= MAX_DURATION_S, f"a duration in (0, {MAX_DURATION_S:g}] s")


def worker_count(text: str) -> int:
    """--workers: processes of one torch thread, at least 1 and at most WORKERS_PER_CORE per CPU core (8 at least)."""
    limit = max(8, WORKERS_PER_CORE * (os.cpu_count() or 1))
    return int(_number(int, lambda v: 1 <= v <= limit, f"a process count in [1, {limit}]")(text))


epoch_count = _number(int, lambda v: 1 <= v <= MAX_EPOCHS, f"an epoch count in [1, {MAX_EPOCHS}]")


def existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file" if not path.exists() else f"{text} is not a file")
    return path


def existing_folder(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: no such folder" if not path.exists() else f"{text} is not a folder")
    return path


def new_file(text: str) -> Path:
    """A file to create: its folder exists and nothing is there yet (nothing already saved is replaced)."""
    path = Path(text)
    if path.exists():
        raise argparse.ArgumentTypeError(f"{text} exists; choose another path so that nothing there is replaced")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: its folder {path.parent} does not exist")
    return path


def output_folder(allowed: set[str]) -> Callable[[str], Path]:
    """A folder to write into: absent (its nearest existing parent a writable folder), empty, or holding only
    ``allowed`` names (an earlier run's output) and the half-written files of an earlier run that was killed
    while saving one of them (``.NAME.tmp-*``, ``.NAME.old-*``: stplug.utils.atomic, recovered on the next save)."""

    def convert(text: str) -> Path:
        path = Path(text)
        if path.exists() and not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
        ancestor = next(p for p in (path.absolute(), *path.absolute().parents) if p.exists())
        if not ancestor.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: {ancestor} is a file, so no folder can be made inside it")
        if not os.access(ancestor, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{text}: {ancestor} cannot be written to")
        if path.is_dir():
            foreign = sorted(
                p.name for p in path.iterdir() if p.name not in allowed and leftover_of(p.name) not in allowed
            )
            if foreign:
                raise argparse.ArgumentTypeError(
                    f"{text} holds files this command does not write ({', '.join(foreign[:5])}); "
                    "choose another --out so that nothing there is replaced"
                )
        return path

    convert.__name__ = "output_folder"
    return convert


def command_line(program: str, argv: list[str]) -> str:
    """The command as a shell reads it back: ``program`` and ``argv`` quoted where needed (a --versus label
    with a space stays one argument), as run records and tables write it."""
    return " ".join([program, shlex.join(argv)]) if argv else program


def field_assignment(text: str) -> tuple[str, str]:
    """``FIELD=VALUE`` (a configuration field to set) -> (field, value text); checked against a config by with_fields."""
    field, sep, value = text.partition("=")
    if not sep or not field.isidentifier() or not value:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE (e.g. ref_features=relative), got {text!r}")
    return field, value


TRUE_WORDS, FALSE_WORDS = ("1", "true", "yes", "on"), ("0", "false", "no", "off")  # a yes/no value's words
YES_NO_WORDS = ", ".join(TRUE_WORDS + FALSE_WORDS)  # as error messages list them


def yes_no(text: str) -> bool | None:
    """A yes/no word (TRUE_WORDS, FALSE_WORDS, any case) as a bool; None for any other text (the caller says why)."""
    word = text.lower()
    if word in TRUE_WORDS:
        return True
    return False if word in FALSE_WORDS else None


_FIELD_TYPES: dict[str, type] = {"bool": bool, "int": int, "float": float, "str": str}


def _field_value(field: dataclasses.Field, current: object, text: str) -> object:
    """``text`` as the field's declared type (bool, int, float or str; its current value's type where the
    declaration is none of these)."""
    declared = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")
    kind = _FIELD_TYPES.get(declared, type(current))
    if kind is bool:
        flag = yes_no(text)
        if flag is None:
            raise ValueError(f"expected one of {YES_NO_WORDS}, got {text!r}")
        return flag
    if kind in (int, float):
        value = kind(text)  # ValueError for "abc"; int("0.5") too
        if not math.isfinite(value):
            raise ValueError(f"expected a finite number, got {text!r}")
        return value
    if kind is str:
        return text
    raise ValueError(f"fields of type {kind.__name__} cannot be set from the command line")


def with_fields(config: Any, assignments: Sequence[tuple[str, str]]) -> Any:
    """A frozen dataclass ``config`` with the fields of ``assignments`` (field_assignment's pairs) replaced,
    each value converted to its field's type; an unknown field or a value of another type is a ValueError
    that names the fields and what was found (the dataclass's own checks run on the result)."""
    declared = {f.name: f for f in dataclasses.fields(config)}
    changes: dict[str, object] = {}
    for field, text in assignments:
        if field not in declared:
            raise ValueError(f"{type(config).__name__} has no field {field!r}; its fields: {', '.join(declared)}")
        try:
            changes[field] = _field_value(declared[field], getattr(config, field), text)
        except ValueError as error:
            raise ValueError(f"{field}={text}: {error}") from None
    return dataclasses.replace(config, **changes)
