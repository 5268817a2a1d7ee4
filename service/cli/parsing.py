"""The command line's parser class and the value types of its flags.

:class:`Parser` prints a usage error as one line pointing at the verb's ``--help`` (exit status 2);
:func:`whole` and :func:`number` make the argument types of numeric flags, refusing a value out of
range with a sentence (the flags generated from settings take their bounds from the field).
"""
from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterator, Sequence

EXIT_USAGE = 2

#: The arguments being parsed (main sets it): a usage error can name the one that confused argparse.
ARGV: list[str] = []


class Parser(argparse.ArgumentParser):
    """Usage errors in one line, pointing at the verb's ``--help`` (not argparse's usage block)."""

    def error(self, message: str):
        hint = ""
        if "the following arguments are required" in message:
            dashed = [a for a in ARGV if a.startswith("-") and a != "--" and a.split("=")[0] not in
                      self._option_string_actions]
            if dashed:  # `keys revoke -QsxKvsT`: a value that starts with '-' reads as an unknown flag
                shown = " ".join(a for a in ARGV if a not in dashed)
                hint = (f"; '{dashed[0]}' starts with '-', so it reads as a flag: put `--` before it, e.g. "
                        f"`vprloc {shown} -- {dashed[0]}`")
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}{hint} (see {self.prog} --help)\n")


class LaterText(str):
    """A help text made when ``--help`` prints it (argparse expands help with ``%``), so that building
    the parser imports nothing heavy."""

    _make: Callable[[], str]

    def __new__(cls, make: Callable[[], str]):
        text = super().__new__(cls, "(made on --help)")
        text._make = make
        return text

    def __mod__(self, params):
        return self._make() % params


class LaterChoices:
    """A flag's choices, made when argparse first reads them (a value to check, ``--help``); the flag
    needs a ``metavar`` (argparse lists the choices of one without it while building the parser)."""

    def __init__(self, make: Callable[[], Sequence[str]]) -> None:
        self._make = make
        self._values: Sequence[str] | None = None

    def _get(self) -> Sequence[str]:
        if self._values is None:
            self._values = tuple(self._make())
        return self._values

    def __iter__(self) -> Iterator[str]:
        return iter(self._get())

    def __contains__(self, value: object) -> bool:
        return value in self._get()


def enum_values(module: str, name: str) -> LaterChoices:
    """The values of the enum ``name`` of ``module``, imported when argparse first needs them."""
    def make() -> list[str]:
        import importlib

        return [member.value for member in getattr(importlib.import_module(module), name)]

    return LaterChoices(make)


def every_parser(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """Every parser of the tree under ``parser``, the top one first (each sub-parser once, aliases aside)."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from every_parser(sub)


def leaf_parser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The parser of the verb ``args`` were parsed for (``vprloc map delete``'s, not ``vprloc``'s)."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if not subs or name not in subs[0].choices:
            return parser
        parser = subs[0].choices[name]


def whole(ge: int | None = 0, le: int | None = None) -> Callable[[str], int]:
    """The type of a flag taking a whole number in ``[ge, le]``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
        if ge is not None and value < ge:
            raise argparse.ArgumentTypeError("expected a non-negative number, got " + str(value) if ge == 0
                                             else f"expected a whole number >= {ge}, got {value}")
        if le is not None and value > le:
            raise argparse.ArgumentTypeError(f"expected a whole number <= {le}, got {value}")
        return value

    return parse


def number(ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None) -> Callable[[str], float]:
    """The type of a flag taking a number (never nan) within the given bounds."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if math.isnan(value):
            raise argparse.ArgumentTypeError(f"expected a number, got {text}")
        for bound, holds, words in ((ge, lambda b: value >= b, ">= {}"), (gt, lambda b: value > b, "> {}"),
                                    (le, lambda b: value <= b, "<= {}"), (lt, lambda b: value < b, "< {}")):
            if bound is not None and not holds(bound):
                shown = "a non-negative number" if words == ">= {}" and bound == 0 else \
                    f"a number {words.format(f'{bound:g}')}"
                raise argparse.ArgumentTypeError(f"expected {shown}, got {text}")
        return value

    return parse


#: A whole number >= 0 (seeds, tolerances, versions).
non_negative_int = whole(0)
#: A whole number >= 1 (ids, limits).
count = whole(1)
#: A number > 0 (radii, poll intervals).
positive = number(gt=0)


def comma_list(text: str) -> tuple[str, ...]:
    """``a, b,c`` -> ``("a", "b", "c")``."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def technique_params(text: str) -> dict:
    """``--params``: a JSON object {technique: {parameter: value}}."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc})") from None
    if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
        raise argparse.ArgumentTypeError('expected {"technique": {"parameter": value}}')
    return value


def place_slice(text: str) -> tuple[int, int]:
    """``--slice START:END`` with ``0 <= START < END``."""
    try:
        start, end = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END, got '{text}'") from None
    if not 0 <= start < end:
        raise argparse.ArgumentTypeError(f"need 0 <= START < END, got {start}:{end}")
    return start, end
