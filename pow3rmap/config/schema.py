"""The pieces every configuration schema is made of: documented fields with declared ranges, and the one
check of those ranges.

A field says what it means and what values it admits (``doc("...", ge=1, default=1)``); a `Section` checks
its fields against those declarations when it is constructed, then runs its own `Section.validate` for rules
that tie fields together. Panel files (`pow3rmap.eval.panel.spec`) use the same fields and the same check.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from ..errors import ConfigError


@dataclass(frozen=True)
class Rule:
    """The values a field admits: bounds (``ge`` >=, ``gt`` >, ``le`` <=, ``lt`` <) and/or a set of choices.
    None, where the field's type allows it, is always admitted."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None

    def admits(self, value: Any) -> bool:
        # Written as "not below" rather than "above" so that NaN fails every bound.
        if self.choices is not None and value not in self.choices:
            return False
        return ((self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                and (self.le is None or value <= self.le) and (self.lt is None or value < self.lt))

    def text(self, nullable: bool = False) -> str:
        """The rule as the end of 'KEY must be ...': '>= 1', 'in [0, 1]', 'one of a, b'."""
        if self.choices is not None:
            rule = f"one of {', '.join(map(str, self.choices))}"
        else:
            low = (f"[{self.ge:g}", f">= {self.ge:g}") if self.ge is not None else (
                (f"({self.gt:g}", f"> {self.gt:g}") if self.gt is not None else None)
            high = (f"{self.le:g}]", f"<= {self.le:g}") if self.le is not None else (
                (f"{self.lt:g})", f"< {self.lt:g}") if self.lt is not None else None)
            if low and high:
                rule = f"in {low[0]}, {high[0]}"
            else:
                rule = (low or high)[1]  # type: ignore[index]
        return f"must be {rule}{' or null' if nullable else ''}"


def doc(text: str, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
        lt: float | None = None, choices: tuple[Any, ...] | None = None, **kwargs: Any) -> Any:
    """A dataclass field with a documented meaning (and unit) and, optionally, the values it admits."""
    metadata: dict[str, Any] = {"doc": text}
    if any(v is not None for v in (ge, gt, le, lt, choices)):
        metadata["rule"] = Rule(ge, gt, le, lt, None if choices is None else tuple(choices))
    return field(metadata=metadata, **kwargs)


def broken_rule(rule: Rule | None, value: Any, annotation: Any) -> str | None:
    """'must be >= 1, got 0' when ``value`` breaks ``rule`` (None always passes), else None; ``annotation``, the
    field's type, says whether the message adds 'or null'."""
    if rule is None or value is None or rule.admits(value):
        return None
    return f"{rule.text(type(None) in typing.get_args(annotation))}, got {value!r}"


def rule_problems(obj: Any) -> list[tuple[str, str]]:
    """(field name, 'must be >= 1, got 0') for every field of the dataclass ``obj`` that breaks its rule."""
    problems = []
    for f in dataclasses.fields(obj):
        rule, value = f.metadata.get("rule"), getattr(obj, f.name)
        if rule is not None and value is not None and not rule.admits(value):  # the annotation only when broken
            problem = broken_rule(rule, value, typing.get_type_hints(type(obj))[f.name])
            problems.append((f.name, problem))
    return problems


class Section:
    """Base of the configuration sections: on construction the declared rules are checked (the first broken
    one raises `ConfigError` naming ``KEY.field``), then `validate`. ``class X(Section, key="icp")`` names the
    section in those messages."""

    section_key = ""

    def __init_subclass__(cls, key: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.section_key = key

    def __post_init__(self) -> None:
        for name, problem in rule_problems(self):
            raise ConfigError(f"{self.section_key}.{name} {problem}")
        self.validate()

    def validate(self) -> None:
        """Rules across this section's fields (overridden where a section has them)."""


_EXPONENT_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def coerce(value: Any, tp: Any) -> Any:
    """``value`` checked against the annotation ``tp``, int -> float and list -> tuple converted.

    Raises:
        ConfigError: the value does not fit; the message is the rule ('must be an integer, got 'two''), for
            the caller to prefix with the key.
    """
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0]
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"must be a list, got {value!r}")
        return tuple(coerce(v, args[0] if args else Any) for v in value)
    if tp is Any:
        return value
    checks = {bool: (lambda v: isinstance(v, bool), "true or false"),
              int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
              float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
              str: (lambda v: isinstance(v, str), "a string")}
    if tp not in checks:
        raise TypeError(f"unsupported config annotation {tp!r}")  # a bug in a schema, not user input
    ok, what = checks[tp]
    if tp is float and isinstance(value, str) and _EXPONENT_FLOAT.fullmatch(value.strip()):
        value = float(value)  # YAML 1.2 reads 1e-4 as a number, PyYAML (YAML 1.1) as a string
    if not ok(value):
        raise ConfigError(f"must be {what}, got {value!r}")
    return float(value) if tp is float else value


def coerce_fields(cls: type, values: dict[str, Any]) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """The known keys of ``values`` typed by ``cls``'s annotations and checked against its fields' rules:
    (the values that fit, [(key, problem)] for those that do not); keys ``cls`` does not name are left out."""
    hints = typing.get_type_hints(cls)
    rules = {f.name: f.metadata.get("rule") for f in dataclasses.fields(cls)}
    good, problems = {}, []
    for key, value in values.items():
        if key not in rules:
            continue
        try:
            value = coerce(value, hints[key])
        except ConfigError as exc:
            problems.append((key, exc.rule))
            continue
        problem = broken_rule(rules[key], value, hints[key])
        if problem is not None:
            problems.append((key, problem))
            continue
        good[key] = value
    return good, problems
