"""Command-line options from configuration dataclasses, so each ``__main__.py`` only parses configuration.

Fields become ``--name`` options (underscores as dashes) with the field's ``metadata["help"]``; a nested dataclass
field (e.g. ``server: ServerConfig``) contributes ``--server-port``, ``--server-metrics-port``, ... A nested field
with ``metadata["flatten"]`` (a service core's frozen settings inside its service config) contributes its fields
under their own names, so the core's settings are declared once and the command line stays flat.

:func:`to_argv` is the inverse: the options that rebuild a given configuration, so a tool that starts a service
(``att stack``) builds the configuration object and passes it on, instead of typing flags by hand. Such a tool
builds it from its own wiring (``values``: targets, ports, paths) and the options its user gave, which win.

:func:`cache_dir` is the one place that resolves ``ATT_CACHE_DIR`` (deploy wiring: the Makefile exports it).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

_NONE_WORDS = {"", "none", "null"}
TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off")


class ConfigError(ValueError):
    """Options that make no configuration (an unknown option, a bad value, a failed check); the parser's message,
    which names the option."""


class _RaisingParser(argparse.ArgumentParser):
    """Raises ConfigError where ArgumentParser prints its usage and exits."""

    def error(self, message: str) -> typing.NoReturn:
        raise ConfigError(message)


def _scalar_type(tp: Any) -> tuple[Any, bool]:
    """(the scalar type, whether None is allowed) of a field annotation like ``int | None``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _parser_for(scalar: Any, optional: bool, name: str) -> Any:
    def parse(text: str) -> Any:
        if optional and text.strip().lower() in _NONE_WORDS:
            return None
        if scalar is bool:
            low = text.strip().lower()
            if low in TRUE_WORDS:
                return True
            if low in FALSE_WORDS:
                return False
            raise argparse.ArgumentTypeError(f"--{name}: expected true/false, got {text!r}")
        try:
            return scalar(text)
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(f"--{name}: {exc}") from exc

    return parse


def _sequence_item(scalar: Any) -> Any | None:
    """The item type of a ``tuple[X, ...]`` / ``list[X]`` annotation, else None."""
    if typing.get_origin(scalar) in (tuple, list):
        return typing.get_args(scalar)[0] if typing.get_args(scalar) else str
    return None


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """Adds one option per field of ``cls`` (recursing into dataclass-typed fields)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = f"{prefix}{f.name}".replace("_", "-")
        if dataclasses.is_dataclass(tp):
            add_dataclass_arguments(parser, tp, prefix=_nested_prefix(f, prefix))  # type: ignore[arg-type]
            continue
        scalar, optional = _scalar_type(tp)
        default = f.default if f.default is not dataclasses.MISSING else None
        item = _sequence_item(scalar)
        if item is not None:
            parser.add_argument(
                f"--{name}",
                dest=f"{prefix}{f.name}",
                nargs="*",
                type=_parser_for(item, False, name),
                default=argparse.SUPPRESS,
                help=f.metadata.get("help", ""),
            )
            continue
        parser.add_argument(
            f"--{name}",
            dest=f"{prefix}{f.name}",
            type=_parser_for(scalar, optional, name),
            default=argparse.SUPPRESS,
            help=f"{f.metadata.get('help', '')} (default: {default})",
        )


def _nested_prefix(f: dataclasses.Field, prefix: str) -> str:
    return prefix if f.metadata.get("flatten") else f"{prefix}{f.name}_"


def _field_default(f: dataclasses.Field) -> Any:
    """The field's default (a fresh ``default_factory()`` where it has one); MISSING where it has none."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of dataclass ``cls``, e.g. a service's own ``ServerConfig`` to wire."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            value = _field_default(f)
            if value is dataclasses.MISSING:
                raise TypeError(f"{cls.__name__}.{name} has no default")
            return value
    raise TypeError(f"{cls.__name__} has no field {name!r}")


def config_parser(cls: type, description: str = "", *, exit_on_error: bool = True) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one option per field of ``cls``; only the options given land in its namespace.

    With ``exit_on_error=False`` a bad command line raises :class:`ConfigError` instead of exiting (a tool that
    parses options meant for a service it starts, e.g. ``att stack up --service-arg``).
    """
    factory = argparse.ArgumentParser if exit_on_error else _RaisingParser
    parser = factory(description=description or cls.__doc__)
    add_dataclass_arguments(parser, cls)
    return parser


def dataclass_from_args[T](
    cls: type[T], args: argparse.Namespace, prefix: str = "", values: Mapping[str, Any] | None = None
) -> T:
    """Builds ``cls`` from parsed options; unset options keep ``values`` (field name -> value), else the defaults.

    A nested dataclass field starts from its entry in ``values``, else its default (a ``default_factory``
    instance: a service can default to, e.g., more server workers than ServerConfig does) and takes only the
    options given.
    """
    return _from_args(cls, args, prefix, values or {})


def _from_args(cls: Any, args: argparse.Namespace, prefix: str, values: Mapping[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    given = vars(args)
    kwargs = dict(values)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            start = kwargs[f.name] if f.name in kwargs else _field_default(f)
            nested = {} if start is dataclasses.MISSING else _init_values(start)
            kwargs[f.name] = _from_args(tp, args, _nested_prefix(f, prefix), nested)
        elif key in given:
            value = given[key]
            kwargs[f.name] = tuple(value) if typing.get_origin(_scalar_type(tp)[0]) is tuple else value
    return cls(**kwargs)


def _init_values(instance: Any) -> dict[str, Any]:
    return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance) if f.init}


def parse_config[T](
    cls: type[T],
    argv: list[str] | None = None,
    description: str = "",
    *,
    values: Mapping[str, Any] | None = None,
    exit_on_error: bool = True,
) -> T:
    """``argparse`` over ``cls`` in one call, for ``__main__.py``; configuration errors exit with a message.

    ``values`` and ``exit_on_error`` as in :func:`dataclass_from_args` and :func:`config_parser`.
    """
    parser = config_parser(cls, description, exit_on_error=exit_on_error)
    args = parser.parse_args(argv)
    try:
        return dataclass_from_args(cls, args, values=values)
    except ValueError as exc:
        parser.error(str(exc))
        raise  # pragma: no cover


def to_argv(config: Any, prefix: str = "") -> list[str]:
    """The options that ``parse_config(type(config), ...)`` turns back into ``config``.

    Only fields that differ from their default are written (a nested dataclass from its default, e.g. its
    ``default_factory`` instance), so the command lines a tool writes stay short and read as what was changed.
    A value the parser would read back as something else (an optional str that is empty or "none", which reads
    as None) raises ValueError rather than start a service with another configuration.
    """
    return _to_argv(config, _defaults(type(config)), prefix)


def _defaults(cls: Any) -> Any:
    try:
        return cls()
    except (TypeError, ValueError):  # a required field, or defaults that do not validate alone
        return None


def _to_argv(config: Any, default: Any, prefix: str) -> list[str]:
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"to_argv: expected a dataclass instance, got {type(config).__name__}")
    hints = typing.get_type_hints(type(config))
    argv: list[str] = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            if default is not None:
                nested_default = getattr(default, f.name)
            else:
                nested_default = _field_default(f)
                if nested_default is dataclasses.MISSING:
                    nested_default = _defaults(tp)
            argv += _to_argv(value, nested_default, _nested_prefix(f, prefix))
            continue
        unchanged = getattr(default, f.name) if default is not None else f.default
        if unchanged is not dataclasses.MISSING and unchanged == value:
            continue
        argv += _option(f"{prefix}{f.name}".replace("_", "-"), tp, value)
    return argv


def _option(name: str, tp: Any, value: Any) -> list[str]:
    """``--name=text`` (or ``--name item ...`` for a sequence) that the parser reads back as ``value``."""
    scalar, optional = _scalar_type(tp)
    item = _sequence_item(scalar)
    if item is None:
        text = _text(value)
        _check_reads_back(name, value, _parser_for(scalar, optional, name)(text))
        return [f"--{name}={text}"]
    if value is None:
        raise ValueError(f"--{name}: None cannot be written as a list of options")
    texts = [_text(v) for v in value]
    if item is str and any(t.startswith("-") for t in texts):
        raise ValueError(f"--{name}: an item of {value!r} would be read as an option")
    parse = _parser_for(item, False, name)
    _check_reads_back(name, value, type(value)(parse(t) for t in texts))
    return [f"--{name}", *texts]


def _check_reads_back(name: str, value: Any, back: Any) -> None:
    if back != value:
        raise ValueError(f"--{name}: {value!r} would be read back as {back!r}")


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return TRUE_WORDS[1] if value else FALSE_WORDS[1]
    if value is None:
        return "none"
    return str(value)


def cache_dir() -> Path:
    """Where caches live (tiny checkpoints, bundles, demonstrations, the stack's run folder): ``$ATT_CACHE_DIR``,
    else ``./.cache``, as an absolute path."""
    return Path(os.environ.get("ATT_CACHE_DIR") or ".cache").resolve()
