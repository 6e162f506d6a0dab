"""Command-line flags generated from the config dataclasses (`perception.config`).

Every config field (metadata from `perception.schema.doc`) becomes a flag: its name from the
field (or its `flag` metadata), its help text and default from the declaration, its type
and choices from the annotation; a bool becomes the pair --NAME / --no-NAME. Nested
configs are walked field by field (their `prefix` before the names). So no default is
restated here: the flags' argparse default is "not given", `apply_flags` writes only the
typed values over a base dict (a `--config` file, a stored config, or nothing) and
`Config.from_dict` fills in the rest from the dataclasses.
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields, is_dataclass
from typing import Any, Literal, get_args, get_origin, get_type_hints

from perception.errors import InvalidConfig


@dataclass(frozen=True)
class ConfigFlag:
    """One generated flag: its option strings, the config fields it sets (dotted paths as
    tuples; several for a shared flag), the fields' annotation, default and help, and the
    --help section it is listed in ("" for the top-level fields)."""

    names: tuple[str, ...]
    paths: tuple[tuple[str, ...], ...]
    hint: Any
    default: Any  # dataclasses.MISSING for a required field
    help: str
    group: str

    @property
    def dest(self) -> str:
        return "config:" + ",".join(".".join(p) for p in self.paths)


def config_flags(cls: type) -> list[ConfigFlag]:
    """The flags of config class `cls`: one per field (its aliases as more option strings),
    plus one per shared field name."""
    own: list[ConfigFlag] = []
    shared: dict[str, list[ConfigFlag]] = {}
    _walk(cls, None, (), "", {}, "", own, shared)
    merged = [
        ConfigFlag(
            (f"--{name}",),
            tuple(p for flag in group for p in flag.paths),
            group[0].hint,
            _common_default([flag.default for flag in group]),
            group[0].help,
            "shared by " + ", ".join(flag.group.split(":")[0] for flag in group),
        )
        for name, group in shared.items()
    ]
    out = own + merged
    seen: set[str] = set()
    for flag in out:
        clash = seen.intersection(flag.names)
        if clash:
            raise ValueError(f"{cls.__name__}: flag {sorted(clash)} generated twice")
        seen.update(flag.names)
    return out


def _walk(
    cls: type,
    base: object | None,
    path: tuple[str, ...],
    prefix: str,
    aliases: Mapping[str, str],
    group: str,
    own: list[ConfigFlag],
    shared: dict[str, list[ConfigFlag]],
) -> None:
    hints = get_type_hints(cls)
    for f in fields(cls):
        meta = f.metadata
        if not meta.get("cli", True):
            continue
        default = getattr(base, f.name) if base is not None else f.default
        if is_dataclass(hints[f.name]):
            sub_base = None if default is MISSING else default
            sub_prefix = prefix + meta.get("prefix", "")
            sub_aliases = meta.get("aliases", {})
            title = group or f"{f.name}: {meta['help']} ({hints[f.name].__name__})"
            sub_path = (*path, f.name)
            _walk(hints[f.name], sub_base, sub_path, sub_prefix, sub_aliases, title, own, shared)
            continue
        name = meta.get("flag") or f.name.replace("_", "-")
        names = (f"--{prefix}{name}", *((f"--{aliases[f.name]}",) if f.name in aliases else ()))
        flag = ConfigFlag(names, ((*path, f.name),), hints[f.name], default, meta["help"], group)
        own.append(flag)
        if meta.get("shared") and prefix:
            shared.setdefault(name, []).append(flag)


def _common_default(defaults: list[Any]) -> Any:
    return defaults[0] if all(d == defaults[0] for d in defaults) else MISSING


def _help(flag: ConfigFlag) -> str:
    if len(flag.paths) > 1:
        where = ", ".join(".".join(p) for p in flag.paths)
        text = f"{flag.help} (sets {where}"
        text += ")" if flag.default is MISSING else f"; default: {_show(flag.default)})"
    elif flag.default is MISSING:
        text = f"{flag.help} (required)"
    else:
        text = f"{flag.help} (default: {_show(flag.default)})"
    return text.replace("%", "%%")  # argparse formats help with %


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return repr(value) if value == "" else str(value)


def add_config_flags(parser: argparse.ArgumentParser, cls: type) -> list[ConfigFlag]:
    """Add the flags of config class `cls` to `parser`; returns them (for `apply_flags`)."""
    flags = config_flags(cls)
    groups: dict[str, Any] = {"": parser}
    for flag in flags:
        if flag.group not in groups:
            groups[flag.group] = parser.add_argument_group(flag.group)
        kwargs: dict[str, Any] = {
            "dest": flag.dest,
            "default": argparse.SUPPRESS,
            "help": _help(flag),
        }
        if flag.hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif get_origin(flag.hint) is Literal:
            kwargs["choices"] = get_args(flag.hint)
        else:
            kwargs["type"] = flag.hint
            kwargs["metavar"] = flag.names[0].lstrip("-").upper().replace("-", "_")
        groups[flag.group].add_argument(*flag.names, **kwargs)
    return flags


def apply_flags(
    base: Mapping[str, Any], args: argparse.Namespace, flags: Sequence[ConfigFlag]
) -> dict[str, Any]:
    """A copy of the config dict `base` with every flag given in `args` written into it; a
    shared flag first, so that a field's own flag overrides it."""
    merged = copy.deepcopy(dict(base))
    given = vars(args)
    for flag in sorted(flags, key=lambda flag: -len(flag.paths)):
        if flag.dest not in given:
            continue
        for path in flag.paths:
            node = merged
            for i, key in enumerate(path[:-1]):
                node = node.setdefault(key, {})
                if not isinstance(node, dict):
                    raise InvalidConfig(".".join(path[: i + 1]), node, "an object of fields")
            node[path[-1]] = given[flag.dest]
    return merged


def missing_flags(config: Mapping[str, Any], flags: Sequence[ConfigFlag]) -> list[str]:
    """The flags of the required fields (no default) that `config`, a merged config dict,
    does not set."""
    out = []
    for flag in flags:
        if len(flag.paths) != 1 or flag.default is not MISSING:
            continue
        node: Any = config
        for key in flag.paths[0]:
            node = node.get(key, MISSING) if isinstance(node, Mapping) else MISSING
        if node is MISSING:
            out.append(flag.names[0])
    return out
