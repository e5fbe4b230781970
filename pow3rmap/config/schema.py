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
    None, where the field's type allows it, is always admitted. A list field's bounds and choices hold for each
    of its elements (a list has no order to compare with a number), and ``length``, when given, is how many
    elements it must hold."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None
    length: int | None = None

    def admits(self, value: Any) -> bool:
        """Whether one value (a list field: one element) is within the bounds and choices."""
        # Written as "not below" rather than "above" so that NaN fails every bound.
        if self.choices is not None and value not in self.choices:
            return False
        return ((self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                and (self.le is None or value <= self.le) and (self.lt is None or value < self.lt))

    def holds_for(self, value: Any) -> bool:
        """Whether a field's value keeps the rule: the value itself, or a list's length and every element."""
        if isinstance(value, tuple):
            return (self.length is None or len(value) == self.length) and all(map(self.admits, value))
        return self.admits(value)

    def text(self, nullable: bool = False) -> str:
        """The rule as the end of 'KEY must be ...': '>= 1', 'in [0, 1]', 'one of a, b'."""
        return f"must be {self.values()}{' or null' if nullable else ''}"

    def values(self) -> str:
        """The admitted values in words: '>= 1', 'in [0, 1]', 'one of a, b' ('' when only a length is given)."""
        if self.choices is not None:
            return f"one of {', '.join(map(str, self.choices))}"
        low = (f"[{self.ge:g}", f">= {self.ge:g}") if self.ge is not None else (
            (f"({self.gt:g}", f"> {self.gt:g}") if self.gt is not None else None)
        high = (f"{self.le:g}]", f"<= {self.le:g}") if self.le is not None else (
            (f"{self.lt:g})", f"< {self.lt:g}") if self.lt is not None else None)
        if low and high:
            return f"in {low[0]}, {high[0]}"
        return (low or high or ("", ""))[1]

    def summary(self, is_list: bool = False) -> str:
        """The rule for a listing (`pow3rmap config --list`): '> 0', 'each >= 1', '3 values'."""
        parts = [f"{self.length} values"] if self.length is not None else []
        if self.values():
            parts.append(f"each {self.values()}" if is_list else self.values())
        return ", ".join(parts)


def doc(text: str, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
        lt: float | None = None, choices: tuple[Any, ...] | None = None, length: int | None = None,
        **kwargs: Any) -> Any:
    """A dataclass field with a documented meaning (and unit) and, optionally, the values it admits (for a list
    field: the values each element admits, and ``length``, how many it holds)."""
    metadata: dict[str, Any] = {"doc": text}
    if any(v is not None for v in (ge, gt, le, lt, choices, length)):
        metadata["rule"] = Rule(ge, gt, le, lt, None if choices is None else tuple(choices), length)
    return field(metadata=metadata, **kwargs)


def redefault(section: type, name: str, default: Any, note: str = "") -> Any:
    """``section``'s field ``name`` (its type stays the annotation's) with another default, and ``note`` added to its
    documentation: a section that inherits a field shared with another section (`pow3rmap.config.solver`) keeps
    the field's one rule and meaning and states only its own default."""
    shared = section.__dataclass_fields__[name]  # type: ignore[attr-defined]
    metadata = {**shared.metadata, "doc": f"{shared.metadata['doc']} {note}".strip()}
    return field(metadata=metadata, default=default)


def broken_rules(name: str, rule: Rule | None, value: Any, annotation: Any) -> list[tuple[str, str]]:
    """[(key, 'must be >= 1, got 0')] for what of ``value`` breaks ``rule`` (None always passes): the field
    ``name`` itself, or for a list its length and then each element out of bounds, keyed ``name[i]``.
    ``annotation``, the field's type, says whether the message adds 'or null'."""
    if rule is None or value is None or rule.holds_for(value):
        return []
    if isinstance(value, tuple):
        if rule.length is not None and len(value) != rule.length:
            return [(name, f"must be {rule.length} values, got {list(value)}")]
        return [(f"{name}[{i}]", f"{rule.text()}, got {v!r}") for i, v in enumerate(value) if not rule.admits(v)]
    return [(name, f"{rule.text(type(None) in typing.get_args(annotation))}, got {value!r}")]


def rule_problems(obj: Any) -> list[tuple[str, str]]:
    """(key, 'must be >= 1, got 0') for every field of the dataclass ``obj`` that breaks its rule (a list field's
    elements keyed ``name[i]``)."""
    problems = []
    for f in dataclasses.fields(obj):
        rule, value = f.metadata.get("rule"), getattr(obj, f.name)
        if rule is not None and value is not None and not rule.holds_for(value):  # the annotation only when broken
            problems += broken_rules(f.name, rule, value, typing.get_type_hints(type(obj))[f.name])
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
        broken = broken_rules(key, rules[key], value, hints[key])
        if broken:
            problems += broken
            continue
        good[key] = value
    return good, problems
