"""Protocols as declared objects, and their files (TOML in ``protocols/``): the one loader.

A protocol is a :class:`ProtocolSpec`, as PyMeasure's ``Procedure`` is: its name, one
``{name: Param}`` table (kind, default, unit, range, doc and the file's ``section``),
``plan(values, rig)`` and ``analyse(session)``. Every protocol file has the same header
(:data:`HEADER`: ``protocol``, ``title``, ``rig``, ``source``, ``description``) and its
parameters in the tables the Params name; :func:`load` reads any of them, fills in the
defaults and applies the overrides (the command's named options and ``--set KEY=VALUE``),
each checked by its Param, so every failure is one line naming the file (or the option) and the
key. A protocol may also declare ``free`` sections, tables of keys it names itself (a rig's
actuators, a disc's number), each value checked by one Param.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softlab.errors import BadInput
from softlab.params import Param
from softlab.rigs import package_dir

#: The protocol files shipped with softlab (``protocols/`` at the project's root, packaged as
#: ``softlab._protocols``).
PROTOCOLS_DIR = package_dir("softlab._protocols")


def builtin_protocols() -> list[str]:
    return sorted(p.stem for p in PROTOCOLS_DIR.glob("*.toml"))


def resolve(spec: str | os.PathLike, what: str = "protocol file") -> Path:
    """A protocol file by path, or by the name of a built-in one (``sperling-cycles``)."""
    path = Path(spec)
    if not path.suffix and not path.exists() and os.sep not in str(spec):
        named = PROTOCOLS_DIR / f"{spec}.toml"
        if named.is_file():
            return named
        known = ", ".join(builtin_protocols()) or "none"
        raise BadInput(f"no protocol file '{spec}' (built-in protocols: {known})")
    if not path.is_file():
        if not path.exists() and path.suffix == ".toml" \
                and (PROTOCOLS_DIR / path.name).is_file():
            raise BadInput(f"{what} '{path}' does not exist; a built-in protocol has that "
                           f"name: give it as '{path.stem}'")
        raise BadInput(f"{what} '{path}' does not exist")
    return path


def read(spec: str | os.PathLike, what: str = "protocol file", *,
         protocol: str | None = None,
         allowed: Iterable[str] | None = None) -> tuple[Path, dict[str, Any]]:
    """Resolve and parse a protocol file: (its path, its TOML tables).

    With ``protocol`` the file's ``protocol`` key must name it; with ``allowed`` every top-level
    key must be one of them. Either failure is one line naming the file and the key.
    """
    path = resolve(spec, what)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"cannot read {what} '{path}': {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path}: not valid TOML: {exc}") from None
    if protocol is not None and data.get("protocol") != protocol:
        raise BadInput(f"{path}: not a {protocol} protocol (protocol = "
                       f"{data.get('protocol')!r})")
    if allowed is not None:
        known = set(allowed)
        unknown = sorted(set(data) - known)
        if unknown:
            raise BadInput(f"{path}: unknown key '{unknown[0]}' "
                           f"(allowed: {', '.join(sorted(known))})")
    return path, data


#: The header every protocol file has: its top-level keys besides its parameters.
HEADER: dict[str, Param] = {
    "protocol": Param(str, doc="the protocol the file is for (ProtocolSpec.name)"),
    "title": Param(str, "", doc="one line for people"),
    "rig": Param(str, "", doc="the rig it is written for: checked against the device's"),
    "source": Param(str, "", doc="where it comes from (a paper's section)"),
    "description": Param(str, "", doc="what it does, longer than the title"),
}


@dataclass(frozen=True)
class ProtocolSpec:
    """A protocol, declared: name, parameters, plan and analysis.

    ``params`` is the one declaration of every parameter (:class:`~softlab.params.Param`, with
    the file's ``section``); ``free`` maps a section whose keys the protocol names itself to
    the Param each of its values must meet; ``rows`` maps an array of tables (``[[points]]``)
    to the schema of each of its rows. ``plan(values, rig)`` gives the plan's steps;
    ``analyse(session_path, values)`` what the session shows (either may be None where a
    protocol's module runs them its own way).
    """

    name: str
    params: Mapping[str, Param]
    title: str = ""
    plan: Callable[..., Any] | None = None
    analyse: Callable[..., Any] | None = None
    free: Mapping[str, Param] = field(default_factory=dict)
    rows: Mapping[str, Mapping[str, Param]] = field(default_factory=dict)
    max_rows: int = 100_000

    def file_key(self, name: str) -> str:
        """Where parameter ``name`` sits in a file: ``section.key`` or ``key``."""
        p = self.params[name]
        key = p.key or name
        return f"{p.section}.{key}" if p.section else key

    def layout(self) -> dict[str, dict[str, str]]:
        """{section: {key in the file: parameter name}} ("" is the top level)."""
        out: dict[str, dict[str, str]] = {}
        for name, p in self.params.items():
            out.setdefault(p.section, {})[p.key or name] = name
        return out

    def defaults(self) -> dict[str, Any]:
        """Every parameter's default (REQUIRED where it has none)."""
        return {name: p.default for name, p in self.params.items()}


@dataclass(frozen=True)
class Loaded:
    """A protocol file read by :func:`load`: the spec, every parameter's value, the header."""

    spec: ProtocolSpec
    values: dict[str, Any]
    header: dict[str, Any]
    path: Path | None = None
    given: frozenset[str] = frozenset()          # parameters the file or an override set
    free: dict[str, dict[str, Any]] = field(default_factory=dict)
    rows: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def section(self, name: str, given_only: bool = False) -> dict[str, Any]:
        """The values of one of the file's tables, by their keys there."""
        return {p.key or key: self.values[key] for key, p in self.spec.params.items()
                if p.section == name and (not given_only or key in self.given)}

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def rig(self) -> str | None:
        return self.header.get("rig") or None

    @property
    def title(self) -> str:
        return self.header.get("title") or self.spec.title

    @property
    def where(self) -> str:
        return str(self.path) if self.path is not None else self.spec.name


def _key_words(section: str, key: str) -> str:
    """How an error names a key: ``key 'controller.kp'``; in a file's one ``[parameters]``
    table, ``parameter 'cycles'``."""
    if section == "parameters":
        return f"parameter '{key}'"
    return f"key '{section}.{key}'" if section else f"key '{key}'"


def _spec_for(specs: ProtocolSpec | Mapping[str, ProtocolSpec], name: Any, where: str
              ) -> ProtocolSpec:
    if isinstance(specs, ProtocolSpec):
        if name != specs.name:
            raise BadInput(f"{where}: key 'protocol': this command runs '{specs.name}' "
                           f"protocols, the file says protocol = {name!r}")
        return specs
    if name not in specs:
        raise BadInput(f"{where}: key 'protocol': expected one of {', '.join(specs)}, "
                       f"got {name!r}")
    return specs[name]


def check_values(spec: ProtocolSpec, values: Mapping[str, Any], source: str = "option",
                 what: str = "parameter") -> dict[str, Any]:
    """Values given by name (named options, ``--set``), each checked by its Param; a text
    value of a non-text parameter is parsed (``--set steps=3``); None means not given."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if value is None:
            continue
        if key not in spec.params:
            raise BadInput(f"{source}: unknown {what} '{key}' for protocol '{spec.name}' "
                           f"({what}s: {', '.join(spec.params)})")
        p = spec.params[key]
        at = f"{source}: {what} '{key}'"
        out[key] = (p.parse(value, at) if isinstance(value, str) and p.kind is not str
                    else p.coerce(value, at))
    return out


def parse_sets(texts: Iterable[str]) -> dict[str, str]:
    """``--set KEY=VALUE`` options as {KEY: VALUE text}; BadInput for one without ``=``."""
    out: dict[str, str] = {}
    for text in texts or ():
        key, sep, value = text.partition("=")
        if not sep or not key.strip():
            raise BadInput(f"--set expects KEY=VALUE, got '{text}'")
        out[key.strip()] = value.strip()
    return out


def declared(spec: ProtocolSpec, overrides: Mapping[str, Any] | None = None) -> Loaded:
    """A protocol run without a file: its declared defaults, then ``overrides``."""
    changed = check_values(spec, dict(overrides or {}))
    values = {**spec.defaults(), **changed}
    for key, p in spec.params.items():
        if p.required and key not in changed:
            raise BadInput(f"{spec.name}: parameter '{key}' is required ({p.kind_words()})")
    return Loaded(spec, values, {"protocol": spec.name}, None, frozenset(changed))


def load(specs: ProtocolSpec | Mapping[str, ProtocolSpec], name_or_path: str | os.PathLike,
         overrides: Mapping[str, Any] | None = None, *, what: str = "protocol file",
         default_name: str | None = None) -> Loaded:
    """Read a protocol file (a path, or a built-in name) for one of ``specs``: the header, the
    sections, the defaults, then ``overrides`` (named options and ``--set``; None = not given).

    Unknown keys and sections, wrong types, values out of range and missing required values
    are BadInput naming the file (or the option) and the key. ``default_name`` is the protocol
    of a file without a ``protocol`` key (the older files of one command).
    """
    path, data = read(name_or_path, what)
    where = str(path)
    name = data.get("protocol", default_name)
    spec = _spec_for(specs, name, where)
    header: dict[str, Any] = {}
    values: dict[str, Any] = {}
    free: dict[str, dict[str, Any]] = {section: {} for section in spec.free}
    rows: dict[str, list[dict[str, Any]]] = {}
    layout = spec.layout()
    top = layout.get("", {})
    for key, value in data.items():
        if key in HEADER:
            header[key] = HEADER[key].coerce(value, f"{where}: key '{key}'")
        elif key in top:
            values[top[key]] = spec.params[top[key]].coerce(value, f"{where}: key '{key}'")
        elif key in spec.rows:
            rows[key] = _rows(spec, key, value, where)
        elif key in spec.free or (key in layout and key):
            if not isinstance(value, dict):
                raise BadInput(f"{where}: '{key}' must be a table ([{key}])")
            for k2, v2 in value.items():
                at = f"{where}: {_key_words(key, k2)}"
                if key in spec.free:
                    free[key][k2] = spec.free[key].coerce(v2, at)
                    continue
                if k2 not in layout[key]:
                    raise BadInput(f"{where}: unknown {_key_words(key, k2)} (allowed here: "
                                   f"{', '.join(layout[key])})")
                values[layout[key][k2]] = spec.params[layout[key][k2]].coerce(v2, at)
        else:
            allowed = [*HEADER, *top, *(f"[{s}]" for s in [*layout, *spec.free] if s),
                       *(f"[[{s}]]" for s in spec.rows)]
            raise BadInput(f"{where}: unknown key '{key}' (allowed: {', '.join(allowed)})")
    given = set(values)
    changed = check_values(spec, dict(overrides or {}))
    values.update(changed)
    given |= set(changed)
    for key, p in spec.params.items():
        if key in values:
            continue
        if p.required:
            raise BadInput(f"{where}: {_key_words(p.section, p.key or key)} is required "
                           f"({p.kind_words()})")
        values[key] = p.default
    header.setdefault("protocol", spec.name)
    return Loaded(spec, values, header, path, frozenset(given), free, rows)


def _rows(spec: ProtocolSpec, key: str, value: Any, where: str) -> list[dict[str, Any]]:
    """An array of tables (``[[points]]``): every row checked, defaults filled in."""
    if not isinstance(value, list) or not value or not all(isinstance(r, dict) for r in value):
        raise BadInput(f"{where}: key '{key}': expected [[{key}]] tables")
    if len(value) > spec.max_rows:
        raise BadInput(f"{where}: at most {spec.max_rows} [[{key}]] tables, got {len(value)}")
    schema = spec.rows[key]
    out = []
    for i, row in enumerate(value):
        checked = {}
        for k2, v2 in row.items():
            if k2 not in schema:
                raise BadInput(f"{where}: unknown key '{key}[{i}].{k2}' (allowed here: "
                               f"{', '.join(schema)})")
            checked[k2] = schema[k2].coerce(v2, f"{where}: key '{key}[{i}].{k2}'")
        for k2, p in schema.items():
            if k2 not in checked:
                if p.required:
                    raise BadInput(f"{where}: key '{key}[{i}].{k2}' is required")
                checked[k2] = p.default
        out.append(checked)
    return out
