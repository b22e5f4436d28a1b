"""Command-line flags declared from the option models of :mod:`pipeline.options`.

:func:`flag` makes a ``typer.Option`` whose default, help text and list of choices come from a
model field, and records which flag stands for which field, so that :func:`explain` can turn a
pydantic ``ValidationError`` into lines that name the flags the user typed
(``--solver 'foo': not a known solver; use one of necf, qr, svd, lts``). The command line's error
handler (:func:`workers.cli.main`) calls it.
"""

from __future__ import annotations

import re
from typing import Any

import typer
from pydantic import BaseModel, ValidationError

from pipeline.options import choices

__all__ = ["FLAG_NAMES", "explain", "field_info", "flag", "help_text", "named_as_flags"]


def named_as_flags(message: str, flags: dict[str, str]) -> str:
    """A kernel's message (``mode='pbr' is not valid``) with each ``field=`` as its flag (``--render 'pbr'``)."""
    for field, name in flags.items():
        message = re.sub(rf"(?<![\w-]){re.escape(field)}=", f"{name} ", message)
    return message

#: (model name, field path) -> the flag that sets it, filled by :func:`flag`
FLAG_NAMES: dict[tuple[str, tuple[str, ...]], str] = {}


def field_info(model: type[BaseModel], path: str) -> tuple[type[BaseModel], str]:
    """The model that holds the field at the dotted ``path`` of ``model``, and its name."""
    parts = path.split(".")
    for part in parts[:-1]:
        model = model.model_fields[part].annotation
    if parts[-1] not in model.model_fields:
        raise KeyError(f"{model.__name__} has no field {parts[-1]!r}")
    return model, parts[-1]


def help_text(model: type[BaseModel], path: str, extra: str = "") -> str:
    """A field's description, then its valid choices (as the OpenAPI schema lists them)."""
    owner, name = field_info(model, path)
    text = owner.model_fields[name].description or ""
    try:
        text += f" One of: {', '.join(map(str, choices(owner, name)))}."
    except KeyError:
        pass
    return f"{text} {extra}".strip()


_UNSET = object()


def flag(model: type[BaseModel], path: str, *names: str, default: Any = _UNSET, help_extra: str = "",
         **kwargs) -> Any:
    """A ``typer.Option`` for the field at ``path`` of ``model``.

    ``names`` default to ``--field-name``; ``default`` to the field's default (pass one when the
    flag's value is text the command parses, or None when unset means "the model's default").
    """
    owner, name = field_info(model, path)
    names = names or ("--" + name.replace("_", "-"),)
    FLAG_NAMES[(model.__name__, tuple(path.split(".")))] = names[0]
    if default is _UNSET:
        info = owner.model_fields[name]
        default = ... if info.is_required() else info.get_default(call_default_factory=True)
    return typer.Option(default, *names, help=help_text(model, path, help_extra), **kwargs)


def _name(title: str, loc: tuple) -> tuple[str | None, tuple]:
    """The flag of the longest prefix of ``loc`` that has one, and the rest of ``loc``."""
    for k in range(len(loc), 0, -1):
        key = (title, tuple(str(p) for p in loc[:k]))
        if key in FLAG_NAMES:
            return FLAG_NAMES[key], loc[k:]
    return None, loc


def _flags_for_fields(title: str, loc: tuple, msg: str) -> str:
    """``msg`` with the names of the fields beside the one refused (``n_classes``) as their flags."""
    for (model, path), name in FLAG_NAMES.items():
        if model == title and path[:-1] == loc[:-1] and path != loc:
            msg = re.sub(rf"(?<![\w'-]){re.escape(path[-1])}(?![\w'])", name, msg)  # not a quoted value
    return msg


def explain(exc: ValidationError) -> str:
    """One line per problem of ``exc``, naming the flag of each field (or its path if none)."""
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        name, rest = _name(exc.title, loc)
        msg = err["msg"].removeprefix("Value error, ")
        msg = _flags_for_fields(exc.title, tuple(str(p) for p in loc), msg[:1].lower() + msg[1:])
        if name is None:
            lines.append(f"option {'.'.join(map(str, loc))}: {msg}")
            continue
        where = "".join(f"[{p}]" for p in rest)
        shown = err.get("input")
        shown = list(shown) if isinstance(shown, tuple) else shown
        value = f" {shown!r}" if not rest and not isinstance(shown, dict) else ""
        lines.append(f"{name}{where}{value}: {msg}")
    return "\n".join(lines)
