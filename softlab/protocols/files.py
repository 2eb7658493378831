"""Protocol files (TOML in ``protocols/``): finding them and reading them, with one-line errors.

Each protocol module validates its own keys; this is the part they share.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from softlab.errors import BadInput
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
