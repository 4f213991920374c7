"""Typer options generated from a stage's pydantic Params model: one source for --help and the cache key."""

from __future__ import annotations

import inspect
import types
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Union, get_args, get_origin

import typer
from pydantic import ValidationError

from ppacap.errors import PpacapError
from ppacap.pipeline.stage import P, Params


def _option_type(annotation: Any) -> Any:
    origin = get_origin(annotation)
    if origin in (Union, types.UnionType):
        members = [a for a in get_args(annotation) if a is not type(None)]
        if len(members) == 1:
            return _option_type(members[0]) | None
    if origin is list:
        return types.GenericAlias(list, (get_args(annotation)[0],))  # list[item], built at run time
    return annotation


def option_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def params_signature(model: type[Params], *, names: dict[str, str] | None = None) -> list[inspect.Parameter]:
    """Keyword-only typer options, one per field, with the field's description as help.

    ``names`` overrides the option of a field (``{"duration_s": "--duration"}``).
    """
    parameters = []
    names = names or {}
    for name, info in model.model_fields.items():
        default = info.get_default(call_default_factory=True)
        flag = names.get(name, option_name(name))
        option = typer.Option(flag, help=info.description, show_default=default not in (None, []))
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
