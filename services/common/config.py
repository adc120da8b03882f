"""Command-line options from configuration dataclasses, so each ``__main__.py`` only parses configuration.

Fields become ``--name`` options (underscores as dashes) with the field's ``metadata["help"]``; a nested dataclass
field (e.g. ``server: ServerConfig``) contributes ``--server-port``, ``--server-metrics-port``, ... A nested field
with ``metadata["flatten"]`` (a service core's frozen settings inside its service config) contributes its fields
under their own names, so the core's settings are declared once and the command line stays flat.

:func:`to_argv` is the inverse: the options that rebuild a given configuration, so a tool that starts a service
(``att stack``) builds the configuration object and passes it on, instead of typing flags by hand.

:func:`cache_dir` is the one place that resolves ``ATT_CACHE_DIR`` (deploy wiring: the Makefile exports it).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Any

_NONE_WORDS = {"", "none", "null"}
TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off")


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
        if typing.get_origin(scalar) in (tuple, list):
            inner = typing.get_args(scalar)[0] if typing.get_args(scalar) else str
            parser.add_argument(
                f"--{name}",
                dest=f"{prefix}{f.name}",
                nargs="*",
                type=_parser_for(inner, False, name),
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


def dataclass_from_args[T](cls: type[T], args: argparse.Namespace, prefix: str = "") -> T:
    """Builds ``cls`` from parsed options; unset options keep the dataclass defaults.

    A nested dataclass field starts from its ``default_factory`` instance (so a service can default to, e.g.,
    more server workers than ServerConfig does) and takes only the options given.
    """
    return _from_args(cls, args, prefix, base=None)


def _from_args(cls: Any, args: argparse.Namespace, prefix: str, base: Any) -> Any:
    hints = typing.get_type_hints(cls)
    values = vars(args)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            nested_base = getattr(base, f.name) if base is not None else None
            if nested_base is None and f.default_factory is not dataclasses.MISSING:
                nested_base = f.default_factory()
            kwargs[f.name] = _from_args(tp, args, _nested_prefix(f, prefix), nested_base)
        elif key in values:
            value = values[key]
            kwargs[f.name] = tuple(value) if typing.get_origin(_scalar_type(tp)[0]) is tuple else value
    if base is not None:
        return dataclasses.replace(base, **kwargs)
    return cls(**kwargs)


def parse_config[T](cls: type[T], argv: list[str] | None = None, description: str = "") -> T:
    """``argparse`` over ``cls`` in one call, for ``__main__.py``; configuration errors exit with a message."""
    parser = argparse.ArgumentParser(description=description or cls.__doc__)
    add_dataclass_arguments(parser, cls)
    args = parser.parse_args(argv)
    try:
        return dataclass_from_args(cls, args)
    except ValueError as exc:
        parser.error(str(exc))
        raise  # pragma: no cover


def _format(value: Any) -> list[str]:
    if isinstance(value, bool):
        return [TRUE_WORDS[1] if value else FALSE_WORDS[1]]
    if value is None:
        return ["none"]
    if isinstance(value, tuple | list):
        return [str(v) for v in value]
    return [str(value)]


def to_argv(config: Any, prefix: str = "") -> list[str]:
    """The options that ``parse_config(type(config), ...)`` turns back into ``config``.

    Only fields that differ from their default are written (a nested dataclass from its ``default_factory``
    instance), so the command lines a tool writes stay short and read as what was changed.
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
        if dataclasses.is_dataclass(hints[f.name]):
            nested_default = getattr(default, f.name) if default is not None else _defaults(hints[f.name])
            argv += _to_argv(value, nested_default, _nested_prefix(f, prefix))
            continue
        if default is not None and getattr(default, f.name) == value:
            continue
        if default is None and f.default is not dataclasses.MISSING and f.default == value:
            continue
        argv += [f"--{prefix}{f.name}".replace("_", "-"), *_format(value)]
    return argv


def cache_dir() -> Path:
    """Where caches live (tiny checkpoints, bundles, demonstrations, the stack's run folder): ``$ATT_CACHE_DIR``,
    else ``./.cache``, as an absolute path."""
    return Path(os.environ.get("ATT_CACHE_DIR") or ".cache").resolve()
