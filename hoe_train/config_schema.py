"""Typed, range-checked settings of the Hydra entry points, checked before any work.

A schema maps every user-facing key of a composed configuration (dotted, e.g.
``data.batch_size``) to a :class:`Setting`: what its value must be and one line saying what it
does. :func:`check` compares a composed configuration with it (every key known, every value of
the expected type and range) and :func:`help_text` writes ``--help`` from it, with each key's
default from the composed configuration: the YAML files under ``conf/`` stay the one home of the
defaults, the schema that of the rules and the descriptions. Only OmegaConf is imported, so a bad
value is named within the entry point's start-up, before torch or Lightning load.

Why not Hydra's structured configs: OmegaConf 2.3 has no union types (several keys take
``auto``, a bool or a number), no ranges and no descriptions, so a check after composition would
be needed anyway; one pass gives every message the same form, ``KEY=VALUE: expected ...``.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = ["ConfigError", "Check", "Setting", "NULL", "BOOL", "ANY", "integer", "number",
           "choice", "text", "integer_list", "leaves", "show", "check", "help_text"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key, the value and what
    was expected."""


@dataclass(frozen=True)
class Check:
    """``expected``: the accepted values in words ("an integer >= 1"); ``test(value)``: whether
    ``value`` (a plain Python value: None, bool, int, float, str or list) is one of them.
    ``a | b`` accepts what either accepts."""

    expected: str
    test: Callable[[Any], bool]

    def __or__(self, other: Check) -> Check:
        return Check(f"{self.expected} or {other.expected}",
                     lambda v: self.test(v) or other.test(v))


@dataclass(frozen=True)
class Setting:
    """One key: ``check`` says what its value must be, ``doc`` what it does (one line)."""

    check: Check
    doc: str


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


def _bounds(lo, hi, lo_open: bool, hi_open: bool) -> tuple[str, Callable[[Any], bool]]:
    def ok(v) -> bool:
        return ((lo is None or (v > lo if lo_open else v >= lo))
                and (hi is None or (v < hi if hi_open else v <= hi)))

    if lo is not None and hi is not None:
        words = f" in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    elif lo is not None:
        words = f" {'>' if lo_open else '>='} {lo:g}"
    elif hi is not None:
        words = f" {'<' if hi_open else '<='} {hi:g}"
    else:
        words = ""
    return words, ok


NULL = Check("null", lambda v: v is None)
BOOL = Check("true or false", lambda v: isinstance(v, bool))
ANY = Check("any value", lambda v: True)


def integer(lo: int | None = None, hi: int | None = None) -> Check:
    """An integer (not a bool) within [lo, hi] (None: unbounded)."""
    words, ok = _bounds(lo, hi, False, False)
    return Check(f"an integer{words}", lambda v: _is_int(v) and ok(v))


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False) -> Check:
    """A finite int or float within the bounds (open where ``lo_open`` / ``hi_open``)."""
    words, ok = _bounds(lo, hi, lo_open, hi_open)
    return Check(f"a number{words}", lambda v: _is_number(v) and ok(v))


def choice(*values) -> Check:
    """One of ``values`` (compared with their type: the string "1" is not the integer 1)."""
    def ok(v) -> bool:
        return any(type(v) is type(c) and v == c for c in values)

    names = ", ".join("null" if c is None else str(c).lower() if isinstance(c, bool) else str(c)
                      for c in values)
    return Check(f"one of {names}" if len(values) > 1 else names, ok)


def text(what: str = "a string", test: Callable[[str], bool] | None = None) -> Check:
    """A non-empty string for which ``test`` holds (``what`` describes it)."""
    return Check(what, lambda v: isinstance(v, str) and bool(v) and (test is None or test(v)))


def integer_list(lo: int | None = None, length: int | None = None) -> Check:
    """A list of ``length`` (None: any positive number of) integers >= ``lo``."""
    item = integer(lo)
    size = f"{length} " if length else ""
    return Check(f"a list of {size}integers{item.expected[len('an integer'):]}",
                 lambda v: isinstance(v, list) and len(v) > 0
                 and (length is None or len(v) == length) and all(item.test(x) for x in v))


def leaves(cfg: DictConfig, prefix: str = "") -> dict[str, Any]:
    """Every leaf of ``cfg`` by dotted key, in order, as plain values (lists as lists),
    interpolations resolved."""
    out: dict[str, Any] = {}
    for key in cfg:
        node = cfg._get_node(key)
        name = f"{prefix}{key}"
        if OmegaConf.is_dict(node):
            out.update(leaves(cfg[key], f"{name}."))
        else:
            value = cfg[key]
            out[name] = OmegaConf.to_container(value) if isinstance(value, ListConfig) else value
    return out


def _written(cfg: DictConfig, key: str):
    """The value of ``key`` as the configuration writes it: an interpolation as its text."""
    parent, _, leaf = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if not OmegaConf.is_dict(node) or leaf not in node:
        return None
    if OmegaConf.is_interpolation(node, leaf):
        return node._get_node(leaf)._value()
    value = node[leaf]
    return OmegaConf.to_container(value) if isinstance(value, ListConfig) else value


def show(value) -> str:
    """``value`` as it is written on the command line (null, true, [a,b])."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return "[" + ",".join(show(v) for v in value) + "]"
    return str(value)


def _setting(schema: Mapping[str, Setting], key: str) -> Setting | None:
    """``key``'s setting: its own, or that of the nearest ``PREFIX.*`` above it (a group of
    keys the user names, such as ``datasets.NAME``)."""
    if key in schema:
        return schema[key]
    parts = key.split(".")
    for n in range(len(parts) - 1, 0, -1):
        wild = ".".join(parts[:n]) + ".*"
        if wild in schema:
            return schema[wild]
    return None


def check(cfg: DictConfig, schema: Mapping[str, Setting],
          extra: Iterable[str] = ()) -> list[str]:
    """The problems of ``cfg`` against ``schema``, one line each (``KEY=VALUE: expected
    ...``; an empty list: none), followed by ``extra`` (the entry point's checks across
    keys). A schema key ``PREFIX.*`` covers every leaf below PREFIX (keys the user names). A
    key that cannot be resolved (a broken interpolation) is reported as such."""
    problems = []
    try:
        values = leaves(cfg)
    except Exception as exc:  # an interpolation to a missing key or environment variable
        return [f"the configuration does not resolve: {exc}"]
    for key, value in values.items():
        setting = _setting(schema, key)
        if setting is None:
            problems.append(f"{key}={show(value)}: not a setting (see --help)")
        elif not setting.check.test(value):
            problems.append(f"{key}={show(value)}: expected {setting.check.expected}")
    for key in schema:
        if not key.endswith(".*") and key not in values:
            problems.append(f"{key}: missing (expected {schema[key].check.expected})")
    problems.extend(extra)
    return problems


def help_text(cfg: DictConfig, schema: Mapping[str, Setting], *, usage: str, about: str,
              groups: Mapping[str, str] = {}, width: int = 100) -> str:
    """``--help``: ``usage``, ``about``, the config groups (``groups``: "name=a|b" -> what it
    does), then every key of ``schema`` as ``key=DEFAULT`` (the value in ``cfg``, unresolved:
    interpolations are shown as written; ``PREFIX.*`` as ``PREFIX.NAME...`` with the names
    set now) with its description and accepted values. Plain text, wrapped at ``width``."""
    def block(title: str, rows: list[tuple[str, str]]) -> list[str]:
        lines = [title]
        for head, body in rows:
            lines.append(f"  {head}")
            lines.extend(textwrap.wrap(body, width, initial_indent=" " * 6,
                                       subsequent_indent=" " * 6, break_on_hyphens=False))
        return lines

    out = [f"usage: {usage}", ""]
    out.append("\n\n".join(textwrap.fill(p, width, break_on_hyphens=False)
                           for p in about.strip().split("\n\n")))
    if groups:
        out.append("")
        out.extend(block("Config groups (a preset of several keys; give GROUP=OPTION):",
                         list(groups.items())))
    rows = []
    for key, s in schema.items():
        if key.endswith(".*"):
            node = OmegaConf.select(cfg, key[:-2])
            names = list(node) if OmegaConf.is_dict(node) else []
            now = f"; now: {', '.join(names)}" if names else ""
            rows.append((f"{key[:-2]}.NAME...", f"{s.doc} ({s.check.expected}{now})"))
        else:
            rows.append((f"{key}={show(_written(cfg, key))}", f"{s.doc} ({s.check.expected})"))
    out.append("")
    out.extend(block("Settings (give KEY=VALUE; the default is shown after =):", rows))
    return "\n".join(out) + "\n"
