"""Settings as flags: every flag that sets a setting is made from its field, and read back in one place.

A field of :class:`service.config.Settings` (or of :class:`service.config.ExecutorSettings`)
becomes the flag ``--<field>`` (a few are spelled otherwise, :data:`SPELLED`) with the field's
description, its environment variable and default in the help, and an argument type from its
annotation and bounds (``ge=1`` refuses 0 while parsing, in one line). The flag's value lands in
``args.<field>``, so :func:`settings_from` and :func:`executor_settings_from` read every one back
without naming any: command-line flag > environment variable > default.
"""
from __future__ import annotations

import argparse
import typing
from pathlib import Path
from typing import Any

from .parsing import comma_list, number, whole

#: Where the data is: the models store and its database (every verb that works on them).
STORE = ("data_dir", "database_url")
#: Where a server listens.
PORTS = ("host", "http_port", "grpc_port")
#: A server's TLS.
SERVER_TLS = ("tls_cert", "tls_key", "tls_client_ca", "insecure")
#: TLS of a client verb (``--grpc`` / ``--http``).
CLIENT_TLS = ("tls_ca", "tls_client_cert", "tls_client_key")
#: What a client verb talks to.
CLIENT = ("grpc", "http", "api_key", *CLIENT_TLS)
#: How the executor runs jobs (ExecutorSettings fields).
EXECUTOR = ("executor", "ray_address")

#: Flags spelled otherwise than ``--<field>`` (and how they take their value). A yes/no setting's
#: flag sets the other value than its default.
SPELLED: dict[str, dict[str, Any]] = {
    "api_key": {"flag": "--key"},
    "auth": {"flag": "--no-auth"},
    "dataset_roots": {"flag": "--dataset-root", "action": "append", "metavar": "DIR"},
}
#: Placeholders other than the one made from the field's name and type.
METAVARS = {"http": "URL", "grpc": "HOST:PORT", "session_store": "URL"}
#: Settings that are never a flag: a secret on the command line shows in ``ps``.
ENVIRONMENT_ONLY = {"session_store_secret"}
#: Settings fields that are no ``--<field>`` flag of `vprloc serve`: the client verbs', the
#: environment-only ones and those spelled otherwise.
NOT_SERVE_FLAGS = set(CLIENT) | ENVIRONMENT_ONLY | {name for name, how in SPELLED.items() if "flag" in how}

#: What a verb's ``--http`` / ``--key`` mean there (the field's description says what they are).
THROUGH_API = "HTTP API base URL: act through the server's API"
MANAGE_HELP = {"http": THROUGH_API + " instead of the data directory", "api_key": "with --http: an operator API key"}


def _models():
    from ..config import ExecutorSettings, Settings

    return Settings, ExecutorSettings


def flags(parser, *names: str, help: dict[str, str] | None = None) -> None:
    """Add the flags of the settings ``names`` (Settings or ExecutorSettings fields) to ``parser``
    (a parser or an argument group); ``help`` replaces a field's description for this verb."""
    settings, executor = _models()
    for name in names:
        model = settings if name in settings.model_fields else executor
        _add(parser, model, name, (help or {}).get(name))


def every_other_setting(parser: argparse.ArgumentParser) -> None:
    """A flag for every server setting ``parser`` has no flag for yet (`vprloc serve`: every setting
    of the server is a flag, tests/cli/test_cli_flags.py checks it)."""
    settings, _ = _models()
    group = parser.add_argument_group("every other setting (each also VPRLOC_<NAME>)")
    taken = {a.dest for a in parser._actions}
    for name in settings.model_fields:
        if name not in taken and name not in CLIENT and name not in ENVIRONMENT_ONLY:
            _add(group, settings, name, None)


def settings_from(args):
    """The :class:`service.config.Settings` of a parsed command line."""
    from ..config import load_settings

    settings, _ = _models()
    return load_settings(**{name: getattr(args, name, None) for name in settings.model_fields})


def executor_settings_from(args):
    """The :class:`service.config.ExecutorSettings` of a parsed command line (``VPRLOC_JOBS_*`` and
    ``RAY_ADDRESS`` under the flags)."""
    _, executor = _models()
    given = {name: getattr(args, name, None) for name in executor.model_fields}
    return executor(**{k: v for k, v in given.items() if v is not None})


def techniques_from(text: str | None, settings) -> tuple[str, ...]:
    """``--techniques a,b`` as a tuple; without it, the settings' default techniques."""
    return comma_list(text) if text else tuple(settings.default_techniques)


def _add(parser, model, name: str, help_text: str | None) -> None:
    field = model.model_fields[name]
    spelled = SPELLED.get(name, {})
    flag = spelled.get("flag", "--" + name.replace("_", "-"))
    described = help_text or field.description or name.replace("_", " ")
    text = f"{described} ({_environment(model, name, field)}; default {shown_default(field)})"
    kind = _kind(field.annotation)
    if kind is bool:
        parser.add_argument(flag, dest=name, action="store_const", const=not field.default, default=None, help=text)
    elif "action" in spelled:
        parser.add_argument(flag, dest=name, action=spelled["action"], metavar=spelled["metavar"], help=text)
    elif isinstance(kind, tuple) and kind and kind[0] == "choices":
        parser.add_argument(flag, dest=name, choices=list(kind[1]), help=text)
    elif kind is tuple:
        parser.add_argument(flag, dest=name, metavar="A,B", type=comma_list, help=text)
    else:
        parser.add_argument(flag, dest=name, type=_value_type(kind, field), metavar=_metavar(name, kind), help=text)


def _kind(annotation):
    """bool, int, float, Path, tuple (comma-separated), ("choices", values) or str for a field's annotation."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _kind(args[0])
    if origin is typing.Literal:
        return ("choices", tuple(args))
    if origin is tuple:
        return tuple
    if args and origin is not None:  # X | None
        return _kind(args[0])
    return annotation if annotation in (bool, int, float, Path) else str


def _value_type(kind, field):
    """The argument type: the field's bounds checked while parsing, for a number."""
    bounds = {name: getattr(m, name) for m in field.metadata for name in ("ge", "gt", "le", "lt") if hasattr(m, name)}
    if kind is int:
        low = bounds.get("ge", bounds["gt"] + 1 if "gt" in bounds else None)
        high = bounds.get("le", bounds["lt"] - 1 if "lt" in bounds else None)
        return whole(low, high)
    if kind is float:
        return number(**bounds)
    return None  # the field's own type: pydantic reads the text


def _metavar(name: str, kind) -> str:
    if name in METAVARS:
        return METAVARS[name]
    unit = name.rsplit("_", 1)[-1]
    if kind in (int, float):
        return unit.upper() if unit in ("s", "ms", "us") else "N"
    if kind is Path:
        return "DIR" if unit == "dir" else "FILE"
    return unit.upper()


def _environment(model, name: str, field) -> str:
    """The environment variable(s) of a field: ``VPRLOC_<NAME>`` (or the aliases it reads)."""
    aliases = getattr(field.validation_alias, "choices", None)
    if aliases:
        return " or ".join(a for a in aliases if isinstance(a, str) and a.isupper())
    return (model.model_config.get("env_prefix") or "") + name.upper()


def shown_default(field) -> str:
    """A field's default as the help and the README's settings table show it."""
    if field.default_factory is not None:
        return "the core count"
    value = field.default
    if value is None or value == ():
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    if isinstance(value, Path):
        return f"./{value}"
    return str(value)
