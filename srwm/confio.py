"""Typed TOML files -> dataclasses, and file hashes: the one copy every registered file uses.

Data manifests (`datasets.manifest`), eval run configs (`eval.protocol`), table specs and train
configs all read a TOML file whose errors must name the file, the table and the key, and all hash
input files and their own config (``config_hash``) for provenance. Like `vocab`, this module sits
below every stage and imports none.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from pathlib import Path


def read_toml(path: str | Path, what: str, error: type[Exception] = ValueError) -> dict:
    """The parsed TOML of `path`; a missing or malformed file raises `error` naming it as `what`."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None


def build_dataclass(cls, data, where: str, file: str, error: type[Exception],
                    internal: tuple[str, ...] = (), top: str | None = None):
    """`cls(**data)` with every field converted to its annotated type (nested dataclasses, tuples,
    optionals, bool/int/float/str checked). Unknown, missing or mistyped keys raise `error` naming
    `file`, the table `[where]` and the key. `internal` fields are never read from the file; keys
    of the `top` table are named bare (`seed`), nested ones dotted (`episodes.max_steps`)."""
    hints = typing.get_type_hints(cls)
    check_keys(data, {f.name for f in dataclasses.fields(cls) if f.name not in internal}, where, file, error)
    kw = {k: _convert(hints[k], v, k if where == top else f"{where}.{k}", file, error) for k, v in data.items()}
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in kw and f.name not in internal
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise error(f"{file}: missing required key {missing[0]!r} in [{where}]")
    return cls(**kw)


def check_keys(data, allowed, where: str, file: str, error: type[Exception] = ValueError) -> None:
    """Raise `error` naming `file`, the table `[where]` and the key when `data` is not a table or holds a
    key outside `allowed`: the one unknown-key message of every config (manifests, run, train, model,
    table specs)."""
    if not isinstance(data, dict):
        raise error(f"{file}: [{where}] must be a table, got {type(data).__name__}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise error(f"{file}: unknown key {unknown[0]!r} in [{where}] (allowed: {', '.join(sorted(allowed))})")


def config_hash(d: dict, compact: bool = False) -> str:
    """Hex sha256 of a config's JSON with sorted keys: the one config hash. ``compact`` (no spaces after
    separators) is the encoding data manifests and expert configs were registered with, the default the
    one of run and train configs; each keeps its own so that every registered hash stays valid."""
    sep = (",", ":") if compact else (", ", ": ")
    return hashlib.sha256(json.dumps(d, sort_keys=True, separators=sep).encode()).hexdigest()


def _convert(tp, v, where: str, file: str, error):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return build_dataclass(tp, v, where, file, error)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if not isinstance(v, list):
            raise error(f"{file}: {where} must be a list")
        return tuple(_convert(inner, x, f"{where}[{i}]", file, error) for i, x in enumerate(v))
    if tp is dict:
        if not isinstance(v, dict):
            raise error(f"{file}: [{where}] must be a table, got {type(v).__name__}")
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in typing.get_args(tp):  # JSON null (a saved config); TOML has none
            return None
        return _convert([a for a in typing.get_args(tp) if a is not type(None)][0], v, where, file, error)
    ok = {bool: isinstance(v, bool), int: isinstance(v, int) and not isinstance(v, bool),
          float: isinstance(v, (int, float)) and not isinstance(v, bool), str: isinstance(v, str)}
    if tp in ok and not ok[tp]:
        raise error(f"{file}: {where} must be {tp.__name__}, got {v!r}")
    return float(v) if tp is float else v


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


__all__ = ["read_toml", "build_dataclass", "check_keys", "config_hash", "sha256_file"]
