"""How an option is declared, and the one path every option value takes into a configuration.

An option is a field of a frozen dataclass declared with :func:`option`: its default, its ``--help`` text and
group, the values it accepts (:class:`Bounds` or ``choices``), whether it is structural (shapes the networks) and
whether ``--resume`` may change it. :class:`maxentdp.config.Config` gathers the options shared by every policy and
those each policy declares beside itself (``maxentdp.policies``). :func:`coerce` turns a value given from Python, a
configuration file or an experiment file into the option's type (the command line's values arrive through it too,
from ``argparse``), so that all of them are refused in the same words. This module imports nothing heavy: the
command line refuses bad input before JAX is imported.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Bounds:
    """The values one option accepts. ``kind``: ``"int"`` (an integer, not a bool), ``"number"`` (a finite
    int or float), ``"ints"`` (a non-empty tuple of positive integers) or ``"name"`` (a non-blank string).
    Numbers lie between ``lo`` and ``hi`` (``None``: unbounded; ``*_open``: the end excluded); ``even``
    (the reason, e.g. "cos and sin halves") asks for an even integer. A refusal reads
    ``"{what} must be ..."`` followed by ``fix``."""

    kind: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False
    even: Optional[str] = None
    what: str = "it"
    fix: str = ""

    def _typed(self, v) -> bool:
        if self.kind == "int":
            return isinstance(v, int) and not isinstance(v, bool)
        if self.kind == "number":
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if self.kind == "ints":
            return (
                isinstance(v, tuple)
                and len(v) >= 1
                and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)
            )
        if self.kind == "name":
            return isinstance(v, str) and bool(v.strip())
        raise AssertionError(self.kind)

    def _in_range(self, v) -> bool:
        lo_ok = self.lo is None or (v > self.lo if self.lo_open else v >= self.lo)
        hi_ok = self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)
        return lo_ok and hi_ok

    def problem(self, v) -> Optional[tuple[str, str]]:
        """``(why, fix)`` when ``v`` is not accepted, else None."""
        if not (self._typed(v) and (self.kind not in ("int", "number") or self._in_range(v))):
            return self.why(), self.fix
        if self.even and v % 2:
            return f"{self.what} must be even ({self.even})", "Pass an even number."
        return None

    def why(self) -> str:
        w, lo, hi = self.what, self.lo, self.hi
        if self.kind == "ints":
            return f"{w} must be a non-empty list of positive integers"
        if self.kind == "name":
            return f"{w} must be a non-empty name"
        if self.kind == "int":
            if hi is not None:
                return f"{w} must be an integer from {lo} to {hi}"
            return {1: f"{w} must be a positive integer", 0: f"{w} must be a non-negative integer"}.get(
                lo, f"{w} must be an integer of at least {lo}"
            )
        if lo is not None and hi is not None:
            return f"{w} must lie in {'(' if self.lo_open else '['}{_num(lo)}, {_num(hi)}{')' if self.hi_open else ']'}"
        if lo == 0 and hi is None:
            return f"{w} must be a {'positive' if self.lo_open else 'non-negative'} finite number"
        if lo is None and hi is None:
            return f"{w} must be a finite number"
        op, x = (">" if self.lo_open else "≥", lo) if lo is not None else ("<" if self.hi_open else "≤", hi)
        return f"{w} must be a finite number {op} {_num(x)}"

    def describe(self) -> str:
        """The accepted values in a few words (the README's options table)."""
        if self.kind == "ints":
            return "comma-separated integers ≥ 1"
        if self.kind == "name":
            return "non-empty text"
        noun = ("even " if self.even else "") + ("integer" if self.kind == "int" else "number")
        if self.lo is not None and self.hi is not None:
            return (
                f"{noun} in {'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}"
                f"{')' if self.hi_open else ']'}"
            )
        noun = noun if self.kind == "int" else f"finite {noun}"
        if self.lo is not None:
            return f"{noun} {'>' if self.lo_open else '≥'} {_num(self.lo)}"
        if self.hi is not None:
            return f"{noun} {'<' if self.hi_open else '≤'} {_num(self.hi)}"
        return noun


def integer(
    lo: int = 1, hi: Optional[int] = None, *, what: str = "it", fix: Optional[str] = None, even: Optional[str] = None
) -> Bounds:
    return Bounds(
        "int", lo, hi, even=even, what=what, fix=f"Pass a whole number of at least {lo}." if fix is None else fix
    )


def number(
    lo: Optional[float] = None,
    hi: Optional[float] = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    what: str = "it",
    fix: str,
) -> Bounds:
    return Bounds("number", lo, hi, lo_open, hi_open, what=what, fix=fix)


POSITIVE = integer(1)
LEARNING_RATE = number(0, lo_open=True, what="a learning rate", fix="The paper uses 3e-4.")
EXPLORATION_COEF = number(0, what="an exploration coefficient", fix="Pass 0 to turn it off.")
HIDDEN_SIZES = Bounds("ints", what="hidden sizes", fix="For example 256,256.")

Choices = Union[tuple, Callable[[], tuple], None]


def option(
    default,
    help: str,
    group: str,
    bounds: Optional[Bounds] = None,
    *,
    choices: Choices = None,
    structural: bool = False,
    resume: bool = False,
):
    """One option: its default, ``--help`` text and group, accepted values (``bounds`` or ``choices``: a
    tuple, or a function returning one), whether it is structural and whether ``--resume`` may change it."""
    return field(
        default=default,
        metadata={
            "help": help,
            "group": group,
            "bounds": bounds,
            "choices": choices,
            "structural": structural,
            "resume": resume,
        },
    )


# ----------------------------------------------------------------------------------------------
# One coercion path
# ----------------------------------------------------------------------------------------------


class WrongType(ValueError):
    """A value of the wrong type for its option; ``kind`` names what was expected (see :func:`expected`)."""

    def __init__(self, kind: str, nullable: bool):
        super().__init__(kind)
        self.kind, self.nullable = kind, nullable


def kind_of(tp) -> tuple[str, bool]:
    """(``"bool"``, ``"int"``, ``"float"``, ``"str"`` or ``"ints"``; None allowed) of an option's annotation."""
    nullable = False
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        tp, nullable = args[0], True
    if tp is tuple or typing.get_origin(tp) is tuple:
        return "ints", nullable
    return {bool: "bool", int: "int", float: "float", str: "str"}[tp], nullable


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def coerce(tp, v):
    """``v`` as the type of an option annotated ``tp``, or :class:`WrongType`. Integers are accepted for a
    float option, a list or tuple of integers for a layer-size option (as a tuple), NumPy scalars for Python
    ones; nothing else is converted (a string is not read as a number, nor a number as a bool)."""
    kind, nullable = kind_of(tp)
    if v is None and nullable:
        return None
    if kind == "bool" and isinstance(v, (bool, np.bool_)):
        return bool(v)
    if kind == "int" and _is_int(v):
        return int(v)
    if kind == "float" and _is_number(v):
        return float(v)
    if kind == "str" and isinstance(v, str):
        return v
    if kind == "ints" and isinstance(v, (list, tuple)) and all(_is_int(x) for x in v):
        return tuple(int(x) for x in v)
    raise WrongType(kind, nullable)


def expected(kind: str, spelling: str = "python") -> str:
    """What an option of ``kind`` takes, in words: ``spelling`` ``"python"`` (``True or False``) or ``"file"``
    (TOML/JSON's ``true or false``)."""
    return {
        "bool": "True or False" if spelling == "python" else "true or false",
        "int": "an integer",
        "float": "a number",
        "str": "a string",
        "ints": "a list of integers such as (256, 256)" if spelling == "python" else "a list of integers",
    }[kind]
