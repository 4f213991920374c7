"""Typer options generated from a stage's pydantic Params model: one source for --help and the cache key."""

from __future__ import annotations

import inspect
import types
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Union, get_args, get_origin

import annotated_types
import typer
from pydantic import ValidationError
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


def option_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def params_signature(model: type[Params], *, names: dict[str, str] | None = None) -> list[inspect.Parameter]:
    """Keyword-only typer options, one per field, with the field's description as help.

    ``names`` overrides the option of a field (``{"duration_s": "--duration"}``). The help ends with
    the field's bounds (``0 < x <= 3600``); build_params checks them, naming the option.
    """
    parameters = []
    names = names or {}
    for name, info in model.model_fields.items():
        default = info.get_default(call_default_factory=True)
        flag = names.get(name, option_name(name))
        bounds = _range_text(info)
        help_text = f"{info.description} ({bounds})" if bounds else info.description
        option = typer.Option(flag, help=help_text, show_default=default not in (None, []))
        parameters.append(
            inspect.Parameter(
                name,
                inspect.Parameter.KEYWORD_ONLY,
                annotation=Annotated[_option_type(info.annotation), option],
                default=default,
            )
        )
    return parameters


def build_params(model: type[P], values: dict[str, Any], *, names: dict[str, str] | None = None) -> P:
    """Validate CLI values into the model; a bad value is a user error naming its option."""
    names = names or {}
    try:
        return model.model_validate({name: values[name] for name in model.model_fields})
    except ValidationError as exc:
        problems = "; ".join(
            f"{names.get(str(err['loc'][0]), option_name(str(err['loc'][0]))) if err['loc'] else 'params'}: {err['msg']}"
            for err in exc.errors()
        )
        raise PpacapError(problems) from None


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
