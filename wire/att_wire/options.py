"""Command-line options from configuration dataclasses: one declaration gives the parser, the defaults, ``--help``
and the inverse (:func:`to_argv`), for every service and every ``att`` command alike.

Each field becomes ``--name`` (underscores as dashes) with its ``metadata["help"]``; a nested dataclass field
(``server: ServerConfig``) contributes ``--server-port``, ``--server-metrics-port``, ... A boolean is a switch,
``--x`` / ``--no-x``. Durations are seconds and say so in their name (``--timeout-s``). The metadata of a field
may also carry:

- ``flag``: the option's name when it is not the field's (``"calibrate"`` for ``run_lerobot_calibration``);
  ``invert``: the switch says the opposite of the field (``--pipelined`` sets ``sync`` false).
- ``option=False``: no option; the command fills the field itself (a path it derives, the interpreter).
- ``positional``: a positional argument; ``nargs`` (``"?"``, ``"*"``, ``argparse.REMAINDER``) when not the type's.
- ``parse``: text -> value for one token (``NAME=PATH``, a comma-separated list), a ``ValueError`` naming what is
  wrong; ``format``: value -> that text, for :func:`to_argv` (default ``str``). :func:`comma_list` gives both.
  With ``nargs`` a tuple's items are tokens of their own, each read by ``parse`` (``--cameras front=0 wrist=2``).
- ``append``: the option is repeated, one item each time: a ``tuple`` of items, or for a ``dict`` field
  ``key=value`` pairs (``dict[str, list[str]]`` groups the values of a key).
- ``keys`` and ``key_help``: a ``dict`` field written as one option per key, ``flag`` a pattern such as
  ``"{key}-port"`` (``--gateway-port``, ``--router-port``, ...), ``key_help(key)`` its help.
- ``choices``, ``metavar``, ``required`` (default: a field without a default is required), ``group`` (the title
  of the ``--help`` section its option, or a nested dataclass's options, go under).
- ``env``: an environment variable read when the option is not given (``ATT_TOKEN``).
- ``aliases`` / ``negative_aliases``: old names that keep working for one release, each use logging a warning
  that names the new spelling (``negative_aliases`` mean ``--no-<flag>``).
- ``default_text``: what ``--help`` says the default is, when it is decided elsewhere (None: nothing); every
  other option with a default shows ``(default: ...)``, as its option writes it.

A nested dataclass field takes ``flatten`` (its fields under their own names: a core's settings inside its
service's configuration), ``prefix`` (its options' prefix, default the field's name), and ``fields``: a mapping
field name -> metadata that only those fields become options, with that metadata over their own (so a command
offers the few settings of a library dataclass it exposes, under the names it has always had).

The parsers of :func:`config_parser` also read a switch written with a value, ``--x true`` / ``--x=yes``, the
services' older form: it still works for one release, with the warning; ``--x=true`` / ``--x=false`` stay, for
deployment templates that substitute the value (docker compose cannot choose between two option names).

Only the options given land in the parsed namespace: :func:`dataclass_from_args` fills the others from
``values`` (what a tool wires: targets, ports, paths; the options the user gave win), then ``env``, then the
defaults. :func:`to_argv` writes the options that rebuild a configuration, only what differs from its defaults.

Standard library only, Python >= 3.10: the wire package, the libraries, the clients and the services import it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NoReturn, TypeVar

T = TypeVar("T")

logger = logging.getLogger(__name__)

_NONE_WORDS = {"", "none", "null"}
TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off")
# The value form of a switch kept without a warning: what a deployment template writes (--x=${VAR:-true}).
_TEMPLATE_WORDS = ("true", "false")


class ConfigError(ValueError):
    """Options that make no configuration (an unknown option, a bad value, a failed check); the parser's message,
    which names the option."""


def deprecated(old: str, new: str) -> None:
    """Tells the user (stderr, through logging) that ``old`` goes in the next release and ``new`` replaces it."""
    logger.warning("%s is deprecated and goes in the next release: write %s", old, new)


# ---------------------------------------------------------------------------------------------------------------
# Parsers


class OptionParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that also reads the older value form of its switches (``--x true``, ``--x=no``).

    Sub-parsers (``add_subparsers``) are of the same class, so a command's switches are read alike.
    """

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(self._switches_without_values(argv), namespace)

    def _switches_without_values(self, argv: list[str]) -> list[str]:
        switches = {a.option_strings[0]: a for a in self._actions if isinstance(a, _Switch)}
        out: list[str] = []
        i = 0
        while i < len(argv):
            arg = argv[i]
            if arg == "--":
                return out + argv[i:]
            name, sep, value = arg.partition("=")
            action = switches.get(name)
            if action is None:
                out.append(arg)
            elif sep:
                out.append(self._switch(action, value, warn=value.strip().lower() not in _TEMPLATE_WORDS))
            elif i + 1 < len(argv) and argv[i + 1].strip().lower() in TRUE_WORDS + FALSE_WORDS:
                i += 1
                out.append(self._switch(action, argv[i], warn=True))
            else:
                out.append(arg)
            i += 1
        return out

    def _switch(self, action: _Switch, value: str, warn: bool) -> str:
        positive, negative = action.option_strings[:2]
        low = value.strip().lower()
        if low not in TRUE_WORDS + FALSE_WORDS:
            self.error(
                f"argument {positive}: {positive}: expected true/false (better: {positive} or {negative}), "
                f"got {value!r}"
            )
        chosen = positive if low in TRUE_WORDS else negative
        if warn:
            deprecated(f"{positive} {value}", chosen)
        return chosen


class _RaisingParser(OptionParser):
    """Raises ConfigError where ArgumentParser prints its usage and exits."""

    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


class _Switch(argparse.Action):
    """``--x`` / ``--no-x``; with ``invert`` the switch says the opposite of the field."""

    def __init__(self, option_strings: list[str], dest: str, invert: bool = False, **kwargs: Any) -> None:
        (flag,) = option_strings
        super().__init__([flag, "--no-" + flag[2:]], dest, nargs=0, **kwargs)
        self.invert = invert

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: str | None = None) -> None:
        setattr(namespace, self.dest, (option_string == self.option_strings[0]) != self.invert)

    def format_usage(self) -> str:
        return " | ".join(self.option_strings)


class _Deprecated(argparse.Action):
    """An old option name: does what the new one does, after a warning naming it."""

    def __init__(
        self, option_strings: list[str], dest: str, new: str, append: bool = False, **kwargs: Any
    ) -> None:
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kwargs)
        self.new, self.append = new, append

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: str | None = None) -> None:
        deprecated(str(option_string), self.new)
        if self.nargs == 0:
            values = self.const
        if self.append:
            values = [*(getattr(namespace, self.dest, None) or []), values]
        setattr(namespace, self.dest, values)


# ---------------------------------------------------------------------------------------------------------------
# Field types and text


def _scalar_type(tp: Any) -> tuple[Any, bool]:
    """(the scalar type, whether None is allowed) of a field annotation like ``int | None``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _sequence_item(scalar: Any) -> Any | None:
    """The item type of a ``tuple[X, ...]`` / ``list[X]`` annotation, else None."""
    if typing.get_origin(scalar) in (tuple, list):
        return typing.get_args(scalar)[0] if typing.get_args(scalar) else str
    return None


def _dict_value(scalar: Any) -> Any | None:
    """The value type of a ``dict[K, V]`` annotation, else None."""
    if typing.get_origin(scalar) is dict:
        args = typing.get_args(scalar)
        return args[1] if len(args) == 2 else str
    return None


def _parser_for(scalar: Any, optional: bool, name: str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        if optional and text.strip().lower() in _NONE_WORDS:
            return None
        try:
            return scalar(text)
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(f"--{name}: {exc}") from exc

    return parse


def _checked(parse: Callable[[str], Any], name: str) -> Callable[[str], Any]:
    """A field's own ``parse``, its ValueError named after the option (argparse would hide its message)."""

    def run(text: str) -> Any:
        try:
            return parse(text)
        except argparse.ArgumentTypeError:
            raise
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(f"--{name}: {exc}") from exc

    return run


def comma_list(item: Callable[[str], Any] = str, *, none: str | None = None) -> dict[str, Any]:
    """``parse`` / ``format`` metadata of a tuple written as one comma-separated token (``--suites a,b``);
    ``none`` names the word that stands for the empty list (``--baselines none``)."""

    def parse(text: str) -> tuple[Any, ...]:
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if none is not None and parts == [none]:
            return ()
        return tuple(item(p) for p in parts)

    def format(values: Sequence[Any]) -> str:
        if not values and none is not None:
            return none
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)

    return {"parse": parse, "format": format}


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    return str(value)


# ---------------------------------------------------------------------------------------------------------------
# The fields of a dataclass as options


@dataclasses.dataclass(frozen=True)
class _Field:
    """One field as the command line sees it: where it lands in the namespace and what its option is."""

    field: dataclasses.Field  # type: ignore[type-arg]
    tp: Any
    meta: Mapping[str, Any]
    prefix: str
    group: str | None

    @property
    def dest(self) -> str:
        return f"{self.prefix}{self.field.name}"

    @property
    def flag(self) -> str:
        return f"{self.prefix}{self.meta.get('flag') or self.field.name}".replace("_", "-")

    @property
    def nested(self) -> bool:
        return dataclasses.is_dataclass(self.tp) and "parse" not in self.meta

    @property
    def is_option(self) -> bool:
        return self.meta.get("option", True) is not False and self.field.init

    @property
    def default(self) -> Any:
        return _field_default(self.field)

    def nested_prefix(self) -> str:
        if self.meta.get("flatten"):
            return self.prefix
        return f"{self.prefix}{self.meta.get('prefix', self.field.name)}_"


def _fields(
    cls: Any, prefix: str, overrides: Mapping[str, Mapping[str, Any]] | None, group: str | None
) -> Iterator[_Field]:
    """The fields of ``cls`` (only those named in ``overrides`` when it is given, with that metadata on top)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if overrides is None:
            meta: Mapping[str, Any] = f.metadata
        elif f.name in overrides:
            meta = {**f.metadata, **overrides[f.name]}
        else:
            meta = {**f.metadata, "option": False}
        yield _Field(f, hints[f.name], meta, prefix, meta.get("group", group))


def _field_default(f: dataclasses.Field) -> Any:  # type: ignore[type-arg]
    """The field's default (a fresh ``default_factory()`` where it has one); MISSING where it has none."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of dataclass ``cls``, e.g. a service's own ``ServerConfig`` to wire."""
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name == name:
            value = _field_default(f)
            if value is dataclasses.MISSING:
                raise TypeError(f"{cls.__name__}.{name} has no default")
            return value
    raise TypeError(f"{cls.__name__} has no field {name!r}")


def _help(spec: _Field, default: Any = dataclasses.MISSING) -> str:
    """The field's help and ``(default: ...)``: its ``default_text`` if it has one (None: nothing), else the
    default as the option writes it."""
    text = str(spec.meta.get("help", ""))
    default = spec.default if default is dataclasses.MISSING else default
    if spec.meta.get("required"):
        return f"{text} (required)"
    if "default_text" in spec.meta:
        if spec.meta["default_text"] is None:
            return text
        shown = str(spec.meta["default_text"])
    elif default is dataclasses.MISSING:
        return text
    elif spec.meta.get("append"):
        shown = " ".join(_item_texts(spec, default)) or "none"
    elif "format" in spec.meta:
        shown = str(spec.meta["format"](default))
    elif isinstance(default, (tuple, list)):
        shown = " ".join(str(v) for v in default)
    else:
        shown = str(default)
    shown = shown.replace("%", "%%")
    return f"{text} (default: {shown})" if text else f"default: {shown}"


def add_dataclass_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    prefix: str = "",
    *,
    provided: Sequence[str] = (),
) -> None:
    """Adds the options of ``cls``'s fields (recursing into dataclass-typed fields) to ``parser``.

    ``provided``: fields the tool fills itself (``values`` of :func:`dataclass_from_args`), so not required.
    """
    groups: dict[str, Any] = {g.title: g for g in parser._action_groups if g.title}
    _add(parser, groups, cls, prefix, None, None, set(provided))


def _add(
    parser: argparse.ArgumentParser,
    groups: dict[str, Any],
    cls: Any,
    prefix: str,
    overrides: Mapping[str, Mapping[str, Any]] | None,
    group: str | None,
    provided: set[str],
) -> None:
    for spec in _fields(cls, prefix, overrides, group):
        if not spec.is_option:
            continue
        if spec.nested:
            _add(parser, groups, spec.tp, spec.nested_prefix(), spec.meta.get("fields"), spec.group, set())
            continue
        target: Any = parser
        if spec.group is not None:
            if spec.group not in groups:
                groups[spec.group] = parser.add_argument_group(spec.group)
            target = groups[spec.group]
        if spec.meta.get("positional"):
            _add_positional(target, spec)
        elif "keys" in spec.meta:
            _add_keyed(target, spec)
        elif _is_switch(spec):
            _add_switch(target, spec, spec.field.name in provided)
        else:
            _add_option(target, spec, spec.field.name in provided)


def _is_switch(spec: _Field) -> bool:
    scalar, optional = _scalar_type(spec.tp)
    return scalar is bool and not optional and "parse" not in spec.meta


def _required(spec: _Field, provided: bool) -> bool:
    """Whether argparse requires the option: not where an old name may stand for it (argparse would not count
    that one) or where the tool provides the field; :func:`dataclass_from_args` names what is still missing."""
    if spec.meta.get("aliases") or spec.meta.get("negative_aliases"):
        return False
    return bool(spec.meta.get("required", spec.default is dataclasses.MISSING and not provided))


def _add_positional(parser: Any, spec: _Field) -> None:
    scalar, optional = _scalar_type(spec.tp)
    item = _sequence_item(scalar)
    nargs = spec.meta.get("nargs")
    if nargs is None:
        nargs = "*" if item is not None else "?" if spec.default is not dataclasses.MISSING else None
    kwargs: dict[str, Any] = {}
    if nargs != argparse.REMAINDER:
        kwargs["type"] = (
            _checked(spec.meta["parse"], spec.dest)
            if "parse" in spec.meta
            else _parser_for(item or scalar, optional, spec.dest)
        )
    parser.add_argument(
        spec.dest,
        nargs=nargs,
        # None / [] stand for "not given": argparse cannot leave an optional positional out of the namespace.
        default=None if nargs in ("?", "*", argparse.REMAINDER) else argparse.SUPPRESS,
        choices=spec.meta.get("choices"),
        metavar=spec.meta.get("metavar"),
        help=_help(spec),
        **kwargs,
    )


def _add_keyed(parser: Any, spec: _Field) -> None:
    value_type = _dict_value(_scalar_type(spec.tp)[0]) or str
    for key in spec.meta["keys"]:
        name = spec.flag.replace("{key}", key)
        parser.add_argument(
            f"--{name}",
            dest=f"{spec.dest}.{key}",
            type=_parser_for(value_type, False, name),
            default=argparse.SUPPRESS,
            metavar=name.upper().replace("-", "_"),
            help=spec.meta["key_help"](key).replace("%", "%%"),
        )


def _add_switch(parser: Any, spec: _Field, provided: bool) -> None:
    invert = bool(spec.meta.get("invert"))
    default = spec.default
    parser.add_argument(
        f"--{spec.flag}",
        dest=spec.dest,
        action=_Switch,
        invert=invert,
        default=argparse.SUPPRESS,
        required=_required(spec, provided),
        help=_help(spec, (not default) if invert and isinstance(default, bool) else default),
    )
    for old, sets in [(a, True) for a in spec.meta.get("aliases", ())] + [
        (a, False) for a in spec.meta.get("negative_aliases", ())
    ]:
        new = f"--{spec.flag}" if sets else f"--no-{spec.flag}"
        parser.add_argument(
            f"--{old}",
            dest=spec.dest,
            action=_Deprecated,
            new=new,
            nargs=0,
            const=sets != invert,
            default=argparse.SUPPRESS,
        )


def _add_option(parser: Any, spec: _Field, provided: bool) -> None:
    meta, flag = spec.meta, spec.flag
    scalar, optional = _scalar_type(spec.tp)
    item = _sequence_item(scalar)
    append = bool(meta.get("append"))
    if "parse" in meta:
        parse = _checked(meta["parse"], flag)
    elif append and _dict_value(scalar) is not None:
        parse = _checked(_pair, flag)
    elif item is not None:
        parse = _parser_for(item, False, flag)
    else:
        parse = _parser_for(scalar, optional, flag)
    kwargs: dict[str, Any] = {
        "type": parse,
        "default": argparse.SUPPRESS,
        "choices": meta.get("choices"),
        "metavar": meta.get("metavar", None if meta.get("choices") else flag.upper().replace("-", "_")),
    }
    if item is not None and not append and ("parse" not in meta or "nargs" in meta):
        kwargs["nargs"] = meta.get("nargs", "*")
    parser.add_argument(
        f"--{flag}",
        dest=spec.dest,
        action="append" if append else "store",
        required=_required(spec, provided),
        help=_help(spec),
        **kwargs,
    )
    for old in meta.get("aliases", ()):
        parser.add_argument(
            f"--{old}", dest=spec.dest, action=_Deprecated, new=f"--{flag}", append=append, **kwargs
        )


def _pair(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def config_parser(
    cls: type, description: str = "", *, exit_on_error: bool = True, provided: Sequence[str] = ()
) -> argparse.ArgumentParser:
    """A parser with one option per field of ``cls``; only the options given land in its namespace.

    With ``exit_on_error=False`` a bad command line raises :class:`ConfigError` instead of exiting (a tool that
    parses options meant for a service it starts, e.g. ``att stack up --service-arg``).
    """
    factory = OptionParser if exit_on_error else _RaisingParser
    parser = factory(description=description or cls.__doc__)
    add_dataclass_arguments(parser, cls, provided=provided)
    return parser


# ---------------------------------------------------------------------------------------------------------------
# From the parsed options


def dataclass_from_args(
    cls: type[T], args: argparse.Namespace, prefix: str = "", values: Mapping[str, Any] | None = None
) -> T:
    """Builds ``cls`` from parsed options; the others come from ``values`` (field name -> value), the field's
    ``env`` variable, else its default.

    A nested dataclass field starts from its entry in ``values`` (an instance, or a mapping of its fields), else
    its default (a ``default_factory`` instance: a service can default to, e.g., more server workers than
    ServerConfig does) and takes only the options given. A field with no default that nothing fills is a
    :class:`ConfigError` naming its option; a check of the dataclass itself raises its own ValueError.
    """
    missing: list[str] = []
    built = _build(cls, vars(args), prefix, dict(values or {}), None, missing)
    if missing:
        raise ConfigError(f"the following arguments are required: {', '.join(missing)}")
    return built  # type: ignore[no-any-return]


def _build(
    cls: Any,
    given: Mapping[str, Any],
    prefix: str,
    values: dict[str, Any],
    overrides: Mapping[str, Mapping[str, Any]] | None,
    missing: list[str],
    defaults: Mapping[str, Any] | None = None,
) -> Any:
    """``cls`` from the options given, else the tool's ``values``, else the fields' env, else ``defaults`` (a
    nested field's default instance) and the fields' own defaults; None when a field is missing."""
    kwargs: dict[str, Any] = dict(defaults or {})
    lacking = len(missing)
    for spec in _fields(cls, prefix, overrides, None):
        name = spec.field.name
        if spec.nested and not spec.is_option:
            if name in values:
                kwargs[name] = values[name]
            continue
        if spec.nested:
            wired = values.get(name, dataclasses.MISSING)
            start = {} if wired is dataclasses.MISSING else _init_values(wired)
            default = _init_values(spec.default) if spec.default is not dataclasses.MISSING else {}
            kwargs[name] = _build(
                spec.tp, given, spec.nested_prefix(), start, spec.meta.get("fields"), missing, default
            )
            continue
        value = _given(spec, given) if spec.is_option else dataclasses.MISSING
        if value is dataclasses.MISSING and name in values:
            value = values[name]
        if value is dataclasses.MISSING and spec.is_option and spec.meta.get("env"):
            text = os.environ.get(spec.meta["env"], "").strip()
            if text:
                value = _parse_env(spec, text)
        if value is not dataclasses.MISSING:
            kwargs[name] = value
        elif spec.field.init and (
            (spec.is_option and spec.meta.get("required"))
            or (spec.default is dataclasses.MISSING and name not in kwargs)
        ):
            missing.append(f"--{spec.flag}" if not spec.meta.get("positional") else spec.dest)
    if len(missing) > lacking:
        return None
    return cls(**kwargs)


def _given(spec: _Field, given: Mapping[str, Any]) -> Any:
    """The field's value from the options given, MISSING when none was."""
    scalar = _scalar_type(spec.tp)[0]
    if "keys" in spec.meta:
        chosen = {k: given[f"{spec.dest}.{k}"] for k in spec.meta["keys"] if f"{spec.dest}.{k}" in given}
        return chosen if chosen else dataclasses.MISSING
    if spec.dest not in given:
        return dataclasses.MISSING
    value = given[spec.dest]
    if spec.meta.get("positional") and value in (None, []):
        return dataclasses.MISSING
    if spec.meta.get("append") and _dict_value(scalar) is not None:
        if typing.get_origin(_dict_value(scalar)) in (list, tuple):
            grouped: dict[Any, list[Any]] = {}
            for key, item in value:
                grouped.setdefault(key, []).append(item)
            return grouped
        return dict(value)
    if isinstance(value, list) and typing.get_origin(scalar) is tuple:
        return tuple(value)
    return value


def _parse_env(spec: _Field, text: str) -> Any:
    scalar, optional = _scalar_type(spec.tp)
    parse = spec.meta.get("parse") or _parser_for(scalar, optional, spec.flag)
    try:
        return parse(text)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{spec.meta['env']} (for --{spec.flag}): {exc}") from None


def _init_values(instance: Any) -> dict[str, Any]:
    if isinstance(instance, Mapping):
        return dict(instance)
    return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance) if f.init}


def parse_config(
    cls: type[T],
    argv: Sequence[str] | None = None,
    description: str = "",
    *,
    values: Mapping[str, Any] | None = None,
    exit_on_error: bool = True,
) -> T:
    """``argparse`` over ``cls`` in one call, for ``__main__.py``; configuration errors exit with a message.

    ``values`` and ``exit_on_error`` as in :func:`dataclass_from_args` and :func:`config_parser`.
    """
    parser = config_parser(cls, description, exit_on_error=exit_on_error, provided=tuple(values or ()))
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        return dataclass_from_args(cls, args, values=values)
    except ValueError as exc:
        parser.error(str(exc))


# ---------------------------------------------------------------------------------------------------------------
# Back to options


def to_argv(config: Any, prefix: str = "") -> list[str]:
    """The options that ``parse_config(type(config), ...)`` turns back into ``config``.

    Only fields that differ from their default are written (a nested dataclass from its default, e.g. its
    ``default_factory`` instance), so the command lines a tool writes stay short and read as what was changed;
    positional arguments come last. A value the parser would read back as something else (an optional str that
    is empty or "none", which reads as None) raises ValueError rather than start a program with another
    configuration. Fields that are no option (``option=False``) are the tool's to fill: they are not written.
    """
    options: list[str] = []
    positionals: list[tuple[_Field, Any, bool]] = []
    _write(config, _defaults(type(config)), prefix, None, options, positionals)
    last = max((i for i, (_, _, changed) in enumerate(positionals) if changed), default=-1)
    for spec, value, _ in positionals[: last + 1]:
        options += _positional(spec, value)
    return options


def _defaults(cls: Any) -> Any:
    try:
        return cls()
    except (TypeError, ValueError):  # a required field, or defaults that do not validate alone
        return None


def _write(
    config: Any,
    default: Any,
    prefix: str,
    overrides: Mapping[str, Mapping[str, Any]] | None,
    out: list[str],
    positionals: list[tuple[_Field, Any, bool]],
) -> None:
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"to_argv: expected a dataclass instance, got {type(config).__name__}")
    for spec in _fields(type(config), prefix, overrides, None):
        value = getattr(config, spec.field.name)
        if not spec.is_option:
            continue
        if spec.nested:
            if default is not None:
                nested_default = getattr(default, spec.field.name)
            else:
                nested_default = spec.default
                if nested_default is dataclasses.MISSING:
                    nested_default = _defaults(spec.tp)
            _write(value, nested_default, spec.nested_prefix(), spec.meta.get("fields"), out, positionals)
            continue
        unchanged = getattr(default, spec.field.name) if default is not None else spec.default
        changed = unchanged is dataclasses.MISSING or unchanged != value or bool(spec.meta.get("required"))
        if spec.meta.get("positional"):
            positionals.append((spec, value, changed))
        elif "keys" in spec.meta:
            out += _keyed(spec, value, {} if unchanged is dataclasses.MISSING else unchanged)
        elif changed:
            out += _option(spec, value)


def _format(spec: _Field, value: Any) -> str:
    return str(spec.meta["format"](value)) if "format" in spec.meta else _text(value)


def _reads_back(spec: _Field, name: str, value: Any, text: str, parse: Callable[[str], Any]) -> None:
    try:
        back = parse(text)
    except (TypeError, ValueError, argparse.ArgumentTypeError) as exc:
        raise ValueError(f"--{name}: {value!r} would not read back ({exc})") from None
    if back != value and not (isinstance(value, tuple) and isinstance(back, list) and tuple(back) == value):
        raise ValueError(f"--{name}: {value!r} would be read back as {back!r}")


def _option(spec: _Field, value: Any) -> list[str]:
    """``--name=text`` (``--name`` / ``--no-name`` for a switch, ``--name item ...`` for a list) that the parser
    reads back as ``value``."""
    name, meta = spec.flag, spec.meta
    scalar, optional = _scalar_type(spec.tp)
    item = _sequence_item(scalar)
    if _is_switch(spec):
        return [f"--{name}" if bool(value) != bool(meta.get("invert")) else f"--no-{name}"]
    if meta.get("append"):
        items, texts = _items(spec, value), _item_texts(spec, value)
        parse = meta.get("parse") or (
            _pair if _dict_value(scalar) is not None else _parser_for(item or str, False, name)
        )
        for one, text in zip(items, texts, strict=True):
            _reads_back(spec, name, one, text, parse)
        return [f"--{name}={text}" for text in texts]
    if item is None or ("parse" in meta and "nargs" not in meta):
        text = _format(spec, value)
        parse = meta.get("parse") or _parser_for(scalar, optional, name)
        _reads_back(spec, name, value, text, parse)
        return [f"--{name}={text}"]
    if value is None:
        raise ValueError(f"--{name}: None cannot be written as a list of options")
    texts = [_format(spec, v) for v in value]
    if item is str and any(t.startswith("-") for t in texts):
        raise ValueError(f"--{name}: an item of {value!r} would be read as an option")
    parse_item = meta.get("parse") or _parser_for(item, False, name)
    _reads_back(spec, name, value, " ".join(texts), lambda _: type(value)(parse_item(t) for t in texts))
    return [f"--{name}", *texts]


def _items(spec: _Field, value: Any) -> list[Any]:
    """The items a repeated option writes one at a time (``key, value`` pairs of a dict)."""
    if _dict_value(_scalar_type(spec.tp)[0]) is None:
        return list(value)
    return [(k, v) for k, vs in value.items() for v in (vs if isinstance(vs, (list, tuple)) else [vs])]


def _item_texts(spec: _Field, value: Any) -> list[str]:
    pairs = _dict_value(_scalar_type(spec.tp)[0]) is not None
    return [
        _format(spec, one) if "format" in spec.meta or not pairs else f"{one[0]}={one[1]}"
        for one in _items(spec, value)
    ]


def _keyed(spec: _Field, value: Mapping[str, Any], default: Mapping[str, Any]) -> list[str]:
    unknown = set(value) - set(spec.meta["keys"])
    gone = set(default) - set(value)
    if unknown or gone:
        raise ValueError(f"--{spec.flag}: keys {sorted(unknown | gone)} cannot be written as options")
    return [
        f"--{spec.flag.replace('{key}', key)}={_text(value[key])}"
        for key in spec.meta["keys"]
        if key in value and default.get(key, dataclasses.MISSING) != value[key]
    ]


def _positional(spec: _Field, value: Any) -> list[str]:
    scalar = _scalar_type(spec.tp)[0]
    values = list(value) if _sequence_item(scalar) is not None else [value]
    texts = [_format(spec, v) if _sequence_item(scalar) is None else _text(v) for v in values]
    if spec.meta.get("nargs") != argparse.REMAINDER and any(t.startswith("-") for t in texts):
        raise ValueError(f"{spec.dest}: {value!r} would be read as an option")
    return texts
