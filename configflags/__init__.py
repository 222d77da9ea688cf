"""Command-line flags derived from config dataclasses, so that every setting is declared once.

A setting lives in the frozen dataclass that owns it, with its default, its type and (in the class docstring's
Google-style ``Attributes:`` section) its description; the command's parser is built from that declaration::

    @dataclass(frozen=True)
    class RunConfig:
        \"\"\"A run.

        Attributes:
            episodes_per_iteration: rollouts per iteration.
            max_episode_s: cap on each rollout (None: no cap).
        \"\"\"

        episodes_per_iteration: int = field(default=20, metadata=flag(aliases=("--episodes",)))
        max_episode_s: float | None = None

    parser = argparse.ArgumentParser()
    add_config_flags(parser, RunConfig)
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=RunConfig())

Rules:

- The flag is ``--`` + the field's name with ``_`` -> ``-`` (``flag(name=...)`` renames it, ``aliases`` adds
  spellings); the help is the docstring's entry with the default appended. A field with no entry is refused
  when the parser is built, so ``--help`` documents every flag (the unit is in the field's name).
- ``bool`` -> ``--x`` / ``--no-x``; ``int``, ``float``, ``str``, ``Path``; ``Literal[...]`` and ``Enum`` ->
  choices; ``tuple[T, ...]`` -> a comma-separated list; ``X | None`` also takes ``none``; a nested dataclass
  recurses, its flags prefixed by ``--<field>-`` (nested configs rather than flattened copies). Any other type
  needs ``flag(parse=...)`` or ``flag(skip=True)``.
- Flags default to *absent*: ``config_from_args`` replaces only the fields whose flags were given, on whatever
  ``base`` the command chose (a preset, a file), so a preset's values are never shadowed by the dataclass's.
- Stdlib only: every package may import it, the onboard runtime included (``docs/DESIGN.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import inspect
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

__all__ = ["FlagSpec", "add_config_flags", "attribute_docs", "config_from_args", "config_overrides", "flag"]

_FLAG_KEY = "configflags"
T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class FlagSpec:
    """How one field appears on the command line (``flag`` builds it into a field's metadata).

    Attributes:
        name: the flag's spelling (default ``--`` + the field's name with dashes).
        aliases: other spellings that set the same field.
        help: the help text (default: the class docstring's ``Attributes:`` entry).
        metavar: the value's placeholder in ``--help``.
        choices: the accepted values.
        parse: turns the flag's text into the field's value (for types the rules do not cover).
        show: turns the default into the text ``--help`` shows (with ``parse``: its inverse).
        nargs: for a ``tuple[T, ...]`` field, how its values are written when not comma-separated: ``"+"``
            space-separated after one flag (``--sets train test``), ``"append"`` one per repetition of the flag
            (``--continue-from A --continue-from B``); ``parse`` and ``choices`` then apply to each value.
        skip: the field has no flag.
    """

    name: str | None = None
    aliases: tuple[str, ...] = ()
    help: str | None = None
    metavar: str | None = None
    choices: tuple[Any, ...] | None = None
    parse: Callable[[str], Any] | None = None
    show: Callable[[Any], str] | None = None
    nargs: Literal["+", "append"] | None = None
    skip: bool = False


def flag(
    *,
    name: str | None = None,
    aliases: Iterable[str] = (),
    help: str | None = None,
    metavar: str | None = None,
    choices: Iterable[Any] | None = None,
    parse: Callable[[str], Any] | None = None,
    show: Callable[[Any], str] | None = None,
    nargs: Literal["+", "append"] | None = None,
    skip: bool = False,
) -> dict[str, FlagSpec]:
    """Field metadata that adjusts how the field appears as a flag: ``field(default=..., metadata=flag(...))``."""
    return {
        _FLAG_KEY: FlagSpec(
            name=name,
            aliases=tuple(aliases),
            help=help,
            metavar=metavar,
            choices=None if choices is None else tuple(choices),
            parse=parse,
            show=show,
            nargs=nargs,
            skip=skip,
        )
    }


_ENTRY = re.compile(r"^(\w+)(?:\s*\([^)]*\))?\s*:\s*(.*)$")


def attribute_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` entries of a class's docstring and its bases' (Google style), by attribute name.

    A subclass's entry wins over its base's; continuation lines are joined with single spaces.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        doc = klass.__dict__.get("__doc__")
        if isinstance(doc, str):
            docs.update(_parse_attributes(inspect.cleandoc(doc)))
    return docs


def _parse_attributes(doc: str) -> dict[str, str]:
    entries: dict[str, str] = {}
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return entries
    section_indent = len(lines[start]) - len(lines[start].lstrip())
    entry_indent: int | None = None
    current: str | None = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if indent <= section_indent:
            break
        if entry_indent is None:
            entry_indent = indent
        m = _ENTRY.match(line.strip())
        if indent == entry_indent and m:
            current = m.group(1)
            entries[current] = m.group(2).strip()
        elif current is not None:
            entries[current] = f"{entries[current]} {line.strip()}".strip()
    return entries


def _spec(f: dataclasses.Field[Any]) -> FlagSpec:
    spec = f.metadata.get(_FLAG_KEY, FlagSpec())
    if not isinstance(spec, FlagSpec):
        raise TypeError(f"field {f.name}: metadata[{_FLAG_KEY!r}] must come from configflags.flag()")
    return spec


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _scalar_parser(tp: Any) -> Callable[[str], Any] | None:
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return typing.cast(Callable[[str], Any], tp)
    if tp is Path:
        return Path
    if inspect.isclass(tp) and issubclass(tp, enum.Enum):
        enum_cls = tp

        def parse_enum(text: str) -> Any:
            for member in enum_cls:
                if text in (str(member.value), member.name, member.name.lower()):
                    return member
            raise argparse.ArgumentTypeError(
                f"{text!r} is not one of {', '.join(str(m.value) for m in enum_cls)}"
            )

        return parse_enum
    return None


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (true/false)")


def _parser_for(tp: Any, where: str) -> tuple[Callable[[str], Any], str | None, tuple[Any, ...] | None]:
    """The text -> value function for type ``tp``, a metavar and the choices."""
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        values = typing.get_args(tp)
        by_text = {str(v): v for v in values}

        def parse_literal(text: str) -> Any:
            if text not in by_text:
                raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(by_text)}")
            return by_text[text]

        return parse_literal, "{" + ",".join(by_text) + "}", None
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            raise TypeError(f"{where}: only tuple[T, ...] is supported as a list flag, got {tp}")
        item = _scalar_parser(args[0]) if args else str
        if item is None:
            raise TypeError(f"{where}: unsupported list item type {args[0]}; give flag(parse=...)")
        item_name = getattr(args[0], "__name__", "X").upper()

        def parse_list(text: str) -> Any:
            values = tuple(item(part.strip()) for part in text.split(",") if part.strip())
            return values if origin is tuple else list(values)

        return parse_list, f"{item_name},{item_name},...", None
    scalar = _scalar_parser(tp)
    if scalar is None:
        raise TypeError(f"{where}: unsupported flag type {tp}; give flag(parse=...) or flag(skip=True)")
    if inspect.isclass(tp) and issubclass(tp, enum.Enum):
        return scalar, "{" + ",".join(str(m.value) for m in tp) + "}", None
    return scalar, None, None


def _with_none(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse_optional(text: str) -> Any:
        return None if text.strip().lower() == "none" else parse(text)

    return parse_optional


def _format_default(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, tuple | list):
        return ",".join(_format_default(v) for v in value) if value else "empty"
    return str(value)


def _field_default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def add_config_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    defaults: object | None = None,
    prefix: str = "",
    exclude: Iterable[str] = (),
    namespace: str = "config",
) -> None:
    """Adds one flag per field of the dataclass ``cls`` (recursing into nested dataclass fields).

    Args:
        parser: the parser (or argument group) to add to.
        cls: a dataclass type.
        defaults: the instance whose values ``--help`` shows as defaults (a preset); default: the fields'.
        prefix: put after ``--`` in every flag name of this config (``"sim-"`` -> ``--sim-seed``).
        exclude: fields without a flag (dotted for nested fields: ``"expert.seed"``).
        namespace: where ``config_from_args`` finds the values (one per config in a parser).

    Raises:
        TypeError: a field has no description, or a type the rules do not cover.
    """
    if not (inspect.isclass(cls) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass type")
    _add(parser, cls, defaults, prefix, frozenset(exclude), namespace, path="")


def _add(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    defaults: object | None,
    prefix: str,
    exclude: frozenset[str],
    namespace: str,
    path: str,
) -> None:
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    for f in dataclasses.fields(cls):
        dotted = f"{path}{f.name}"
        spec = _spec(f)
        if not f.init or spec.skip or dotted in exclude:
            continue
        where = f"{cls.__name__}.{f.name}"
        default = getattr(defaults, f.name) if defaults is not None else _field_default(f)
        tp, optional = _strip_optional(hints[f.name])
        if inspect.isclass(tp) and dataclasses.is_dataclass(tp) and spec.parse is None:
            nested_defaults = default if default is not dataclasses.MISSING and default is not None else None
            _add(
                parser,
                tp,
                nested_defaults,
                f"{prefix}{f.name.replace('_', '-')}-",
                exclude,
                namespace,
                path=f"{dotted}.",
            )
            continue
        text = spec.help if spec.help is not None else docs.get(f.name)
        if text:
            text = text.replace("``", "'")  # reST literals read as quotes in a terminal
        if not text:
            raise TypeError(
                f"{where} has no description: add it to the class docstring's Attributes section "
                "or give flag(help=...)"
            )
        if default is not dataclasses.MISSING:
            if spec.show is not None:
                shown = spec.show(default)
            elif spec.nargs is not None and isinstance(default, tuple) and default:
                shown = " ".join(_format_default(v) for v in default)
            else:
                shown = _format_default(default)
            text = f"{text} (default: {shown})"
        names = [spec.name or f"--{prefix}{f.name.replace('_', '-')}", *spec.aliases]
        kwargs: dict[str, Any] = {
            "dest": f"{namespace}.{dotted}",
            "default": argparse.SUPPRESS,
            "help": text.replace("%", "%%"),
        }
        if spec.nargs is not None:
            _add_multi(parser, names, tp, spec, where, kwargs)
            continue
        if tp is bool and spec.parse is None:
            parser.add_argument(*names, action=argparse.BooleanOptionalAction, **kwargs)
            continue
        if spec.parse is not None:
            parse, metavar, choices = spec.parse, None, None
        else:
            parse, metavar, choices = _parser_for(tp, where)
        if optional:
            parse = _with_none(parse)
        if spec.choices is not None:
            choices = spec.choices
        parser.add_argument(
            *names,
            type=parse,
            metavar=spec.metavar or metavar or f.name.upper(),
            choices=choices,
            **kwargs,
        )


class _StoreTuple(argparse.Action):
    """Stores the flag's values as a tuple, what a ``tuple[T, ...]`` field holds."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, tuple(values or ()))


class _AppendTuple(argparse.Action):
    """Appends the flag's value to a tuple, one per repetition of the flag."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, (*getattr(namespace, self.dest, ()), values))


def _add_multi(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    names: list[str],
    tp: Any,
    spec: FlagSpec,
    where: str,
    kwargs: dict[str, Any],
) -> None:
    """A ``tuple[T, ...]`` field written space-separated (``nargs="+"``) or by repeating the flag."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is not tuple or not (len(args) == 2 and args[1] is Ellipsis):
        raise TypeError(f"{where}: flag(nargs=...) needs a tuple[T, ...] field, got {tp}")
    item = spec.parse or _scalar_parser(args[0])
    if item is None:
        raise TypeError(f"{where}: unsupported list item type {args[0]}; give flag(parse=...)")
    parser.add_argument(
        *names,
        type=item,
        choices=spec.choices,
        metavar=spec.metavar or names[0].lstrip("-").replace("-", "_").upper(),
        nargs="+" if spec.nargs == "+" else None,
        action=_StoreTuple if spec.nargs == "+" else _AppendTuple,
        **kwargs,
    )


def config_overrides(args: argparse.Namespace, *, namespace: str = "config") -> dict[str, Any]:
    """The values of the flags that were given, by dotted field path (``{"expert.seed": 3}``)."""
    lead = f"{namespace}."
    return {k[len(lead) :]: v for k, v in vars(args).items() if k.startswith(lead)}


def _replace(base: T, overrides: Mapping[str, Any]) -> T:
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for dotted, value in overrides.items():
        head, _, rest = dotted.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        direct[head] = _replace(getattr(base, head), sub)
    return dataclasses.replace(base, **direct) if direct else base  # type: ignore[type-var]


def config_from_args(
    parser: argparse.ArgumentParser, args: argparse.Namespace, base: T, *, namespace: str = "config"
) -> T:
    """``base`` with the fields whose flags were given replaced (nested configs too).

    A ``ValueError`` from the config's validation (``__post_init__``) becomes ``parser.error``: one line that
    names the problem, exit status 2, no traceback.
    """
    try:
        return _replace(base, config_overrides(args, namespace=namespace))
    except ValueError as exc:
        parser.error(str(exc))
