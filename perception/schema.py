"""What the config dataclasses share: documented fields, typed dict conversion, comparison.

A config field is declared once, as `field(default=..., metadata=doc(help, ...))`: the
default, the help text (the field's documentation, also shown by `python -m perception
... --help`) and how it is spelled on the command line (read by `perception.flags`). Its
annotation gives its type. `Config.to_dict` gives a JSON-ready dict; `Config.from_dict`
reads one back, checking every value against the field's annotation and taking missing
fields from the defaults, so a partial dict (a hand-written `--config` file) is enough.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, asdict, fields, is_dataclass
from typing import Any, Literal, Self, get_args, get_origin, get_type_hints

from perception.errors import InvalidConfig


def doc(
    help: str,
    *,
    flag: str = "",
    cli: bool = True,
    free_on_resume: bool = False,
    prefix: str = "",
    aliases: Mapping[str, str] | None = None,
    shared: bool = False,
) -> dict[str, Any]:
    """The metadata of a config field: `field(default=..., metadata=doc(...))`.

    help: what the field is. Command line (`perception.flags`): `flag` is the flag name
    without the dashes (default: the field name with "-" for "_"; a bool becomes --NAME /
    --no-NAME); `cli=False` makes no flag (fixed or derived fields). On a nested config
    field: `prefix` goes before its fields' flag names and `aliases` maps one of its fields
    to one more flag name. `shared`: the flag also exists without the prefix and then sets
    this field in every nested config that has it. `free_on_resume`: the field may differ
    from the stored config when a training run is resumed (it changes nothing that is
    trained).
    """
    return {
        "help": help,
        "flag": flag,
        "cli": cli,
        "free_on_resume": free_on_resume,
        "prefix": prefix,
        "aliases": dict(aliases or {}),
        "shared": shared,
    }


class Config:
    """Base of the config dataclasses: `to_dict` and a type-checked `from_dict`."""

    def to_dict(self) -> dict[str, Any]:
        """Every field (nested configs as dicts), JSON-ready."""
        return asdict(self)  # type: ignore[call-overload]  # every subclass is a dataclass

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Build from a dict such as `to_dict` gives. Missing fields take their defaults
        (nested ones field by field); an unknown field or a value of the wrong type raises
        `InvalidConfig` naming the field's dotted path."""
        return _build(cls, data, None, "")


def _build(cls: type, data: object, base: object | None, path: str) -> Any:
    if not isinstance(data, Mapping):
        raise InvalidConfig(path.rstrip(".") or cls.__name__, data, f"an object of {cls.__name__}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InvalidConfig(f"{path}<keys>", unknown, f"fields of {cls.__name__}: {names}")
    hints = get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in fields(cls):
        where = path + f.name
        default = getattr(base, f.name) if base is not None else f.default
        if f.name not in data:
            if default is MISSING:
                raise InvalidConfig(where, "<missing>", "a value (the field has no default)")
            values[f.name] = default
        elif is_dataclass(hints[f.name]):
            sub_base = None if default is MISSING else default
            values[f.name] = _build(hints[f.name], data[f.name], sub_base, where + ".")
        else:
            values[f.name] = _value(data[f.name], hints[f.name], where)
    return cls(**values)


def _value(value: object, hint: Any, where: str) -> Any:
    """`value` checked against the annotation `hint` (an int is accepted for a float)."""
    if get_origin(hint) is Literal:
        choices = get_args(hint)
        if not isinstance(value, str) or value not in choices:
            raise InvalidConfig(where, value, f"one of {choices}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise InvalidConfig(where, value, "true or false")
        return value
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise InvalidConfig(where, value, "an integer")
        return value
    if hint is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise InvalidConfig(where, value, "a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise InvalidConfig(where, value, "a string")
        return value
    raise TypeError(f"config field {where}: annotation {hint!r} is not supported")


def config_differences(
    a: Config, b: Config, *, skip_free_on_resume: bool = False, path: str = ""
) -> list[tuple[str, Any, Any]]:
    """(dotted field path, value in a, value in b) for every field where two configs of the
    same class differ, nested configs compared field by field; `skip_free_on_resume`
    leaves out the fields declared `free_on_resume`."""
    out: list[tuple[str, Any, Any]] = []
    for f in fields(a):  # type: ignore[arg-type]  # every Config is a dataclass
        if skip_free_on_resume and f.metadata.get("free_on_resume"):
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, Config) and type(va) is type(vb):
            out += config_differences(
                va, vb, skip_free_on_resume=skip_free_on_resume, path=f"{path}{f.name}."
            )
        elif va != vb:
            out.append((path + f.name, va, vb))
    return out
