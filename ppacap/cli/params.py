"""Typer options generated from a stage's pydantic Params model: one source for --help and the cache key."""

from __future__ import annotations

import inspect
import types
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, TypeGuard, Union, get_args, get_origin

import annotated_types
import typer
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from ppacap.errors import PpacapError
from ppacap.pipeline.stage import P, Params


def _option_type(annotation: Any) -> Any:
    origin = get_origin(annotation)
    if origin in (Union, types.UnionType):
        members = [a for a in get_args(annotation) if a is not type(None)]
        if len(members) == 1:
            return _option_type(members[0]) | None
    if origin is list:
        item = get_args(annotation)[0]
        if get_origin(item) is Annotated:  # list[NonNegativeInt]: typer takes the bare item type
            item = get_args(item)[0]
        return types.GenericAlias(list, (item,))  # list[item], built at run time
    return annotation


_BOUNDS = (
    (annotated_types.Gt, "gt", "{} < "),
    (annotated_types.Ge, "ge", "{} <= "),
    (annotated_types.Lt, "lt", " < {}"),
    (annotated_types.Le, "le", " <= {}"),
)


def _range_text(info: FieldInfo) -> str:
    """A field's bounds (its items' for a list) for --help: ``0 < x <= 3600``; empty when unbounded."""
    constraints = info.metadata
    if get_origin(info.annotation) is list:
        item = get_args(info.annotation)[0]
        constraints = list(get_args(item)[1:]) if get_origin(item) is Annotated else []
    lower = upper = ""
    for constraint in constraints:
        for kind, attribute, form in _BOUNDS:
            if isinstance(constraint, kind):
                text = form.format(getattr(constraint, attribute))
                lower, upper = (text, upper) if attribute.startswith("g") else (lower, text)
    return f"{lower}x{upper}" if lower or upper else ""


@dataclass(frozen=True)
class _Leaf:
    """One option of a flattened model: a field at ``path``, or the kind of a union of configs."""

    path: tuple[str, ...]
    info: FieldInfo
    default: Any
    flags: tuple[str, ...]
    panel: str | None = None
    kinds: type[Enum] | None = None
    """For a union's kind option: its choices (the ``info.discriminator`` values of its members)."""
    variant: tuple[tuple[str, ...], str] | None = None
    """For a union member's field: the union's path and the member's kind."""

    @property
    def identifier(self) -> str:
        return "__".join(self.path)


def _is_model(annotation: Any) -> TypeGuard[type[BaseModel]]:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _leaves(model: type[Params], *, names: dict[str, str], aliases: dict[str, str]) -> list[_Leaf]:
    """Every option of ``model``: its fields, nested models' fields (``--plan.margin-m``) and for a
    discriminated union of configs its kind (``--drone``) and every member's fields (``--drone.connect``).
    Defaults come from the enclosing field's default; ``model.INHERITED`` fields are no options."""
    leaves: list[_Leaf] = []

    def flags(path: tuple[str, ...]) -> tuple[str, ...]:
        dotted = ".".join(path)
        primary = names.get(dotted, "--" + ".".join(part.replace("_", "-") for part in path))  # --drone.link-timeout-s
        return (primary, aliases[dotted]) if dotted in aliases else (primary,)

    def walk(
        current: type[BaseModel],
        prefix: tuple[str, ...],
        base: Any,
        panel: str | None,
        variant: tuple[tuple[str, ...], str] | None,
        skip: str,
    ) -> None:
        """``current``'s fields under ``prefix``; ``base`` is the enclosing default (None: the fields' own), ``skip`` a union's kind."""
        for name, info in current.model_fields.items():
            path = (*prefix, name)
            if name == skip or ".".join(path) in model.INHERITED:
                continue
            default = getattr(base, name) if base is not None else info.get_default(call_default_factory=True)
            grouped = info.discriminator is not None or _is_model(info.annotation)
            section = panel or (name.capitalize() if grouped else None)
            if _is_model(info.annotation):
                walk(info.annotation, path, default, section, variant, "")
            elif isinstance(info.discriminator, str):
                members = {member.model_fields[info.discriminator].default: member for member in get_args(info.annotation)}
                kinds = Enum(f"{name.capitalize()}Kind", {kind: kind for kind in members}, type=str)  # type: ignore[misc]
                chosen = getattr(default, info.discriminator)
                leaves.append(_Leaf(path, info, kinds(chosen), flags(path), section, kinds=kinds))
                for kind, member in members.items():
                    walk(member, path, default if kind == chosen else None, section, (path, kind), info.discriminator)
            else:
                leaves.append(_Leaf(path, info, default, flags(path), panel, variant=variant))

    walk(model, (), None, None, None, "")
    return leaves


def params_signature(
    model: type[Params], *, names: dict[str, str] | None = None, aliases: dict[str, str] | None = None
) -> list[inspect.Parameter]:
    """Keyword-only typer options, one per field (nested models flattened), with the field's description as help.

    ``names`` replaces the option of a field (``{"duration_s": "--duration"}``), ``aliases`` adds
    one (``{"drone.connect": "--connect"}``). The help ends with the field's bounds
    (``0 < x <= 3600``); build_params checks them, naming the option.
    """
    parameters = []
    for leaf in _leaves(model, names=names or {}, aliases=aliases or {}):
        bounds = _range_text(leaf.info)
        help_text = f"{leaf.info.description} ({bounds})" if bounds else leaf.info.description
        if leaf.variant is not None:
            help_text = f"{help_text} [--{leaf.variant[0][-1]} {leaf.variant[1]}]"
        option = typer.Option(*leaf.flags, help=help_text, show_default=leaf.default not in (None, []), rich_help_panel=leaf.panel)
        annotation = leaf.kinds if leaf.kinds is not None else _option_type(leaf.info.annotation)
        parameters.append(
            inspect.Parameter(
                leaf.identifier, inspect.Parameter.KEYWORD_ONLY, annotation=Annotated[annotation, option], default=leaf.default
            )
        )
    return parameters


def build_params(
    model: type[P], values: dict[str, Any], *, names: dict[str, str] | None = None, aliases: dict[str, str] | None = None
) -> P:
    """Validate CLI values into the model; a bad value, or a setting of a backend not chosen, is a user error naming its option."""
    leaves = _leaves(model, names=names or {}, aliases=aliases or {})
    chosen = {leaf.path: values[leaf.identifier].value for leaf in leaves if leaf.kinds is not None}
    data: dict[str, Any] = {}
    for leaf in leaves:
        value = values[leaf.identifier]
        if leaf.kinds is not None:
            value = {str(leaf.info.discriminator): value.value}
        elif leaf.variant is not None and chosen[leaf.variant[0]] != leaf.variant[1]:
            if value != leaf.default:
                union = leaf.flags[0].split(".")[0]
                raise PpacapError(f"{leaf.flags[-1]} is a setting of {union} {leaf.variant[1]}, not of {union} {chosen[leaf.variant[0]]}")
            continue
        target = data
        for part in leaf.path[:-1]:
            target = target.setdefault(part, {})
        if isinstance(value, dict):
            target.setdefault(leaf.path[-1], {}).update(value)
        else:
            target[leaf.path[-1]] = value
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        by_path = {leaf.path: leaf.flags[-1] for leaf in leaves}
        problems = "; ".join(
            f"{_where(err['loc'], by_path, set(chosen))}: {err['msg'].removeprefix('Value error, ')}" for err in exc.errors()
        )
        raise PpacapError(problems) from None


def _where(loc: tuple[int | str, ...], by_path: dict[tuple[str, ...], str], unions: set[tuple[str, ...]]) -> str:
    """The option an error's location names: its longest prefix that is one (a list item's error
    names the list; pydantic puts a union member's kind after the union's name)."""
    path: tuple[str, ...] = ()
    found = ""
    parts = iter(str(part) for part in loc)
    for part in parts:
        path = (*path, part)
        found = by_path.get(path, found)
        if path in unions:
            next(parts, None)
    return found or ".".join(path) or "params"


def with_signature(function: Callable[..., Any], parameters: list[inspect.Parameter]) -> Callable[..., Any]:
    function.__signature__ = inspect.Signature(parameters)  # type: ignore[attr-defined]
    return function


INPUTS = inspect.Parameter(
    "inputs",
    inspect.Parameter.POSITIONAL_OR_KEYWORD,
    annotation=Annotated[list[Path], typer.Argument(help="Input MCAP files, read merged by log time.")],
)
OUT = inspect.Parameter(
    "out",
    inspect.Parameter.KEYWORD_ONLY,
    annotation=Annotated[Path, typer.Option("--out", "-o", help="Output MCAP file.")],
)
MKDIR = inspect.Parameter(
    "mkdir",
    inspect.Parameter.KEYWORD_ONLY,
    annotation=Annotated[
        bool, typer.Option("--mkdir", help="Create the output's missing directories (without it, a missing one is an error).")
    ],
    default=False,
)
