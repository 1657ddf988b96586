"""What every JSON request body of the console's API shares.

`RequestBody` refuses unknown keys, non-finite numbers and, before anything else is
looked at, a body with more than MAX_BODY_KEYS keys (so that a 64 KiB body of unknown
keys costs microseconds, not thousands of error records). `Number` is a float that
takes JSON numbers only: `false` or `"1"` is not a number. `body_for` makes a
request's body (controller.requests) from its definition, `to_request` the request back.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, create_model, model_validator

from controller.bounds import Bounds
from controller.params import PARAMS
from controller.requests import Request, SetParams

# No body of the API has more keys than this (SetParamsBody has 11).
MAX_BODY_KEYS = 32

# A number, strictly: ints and floats, not booleans or strings.
Number = Annotated[float, Strict()]


class RequestBody(BaseModel):
    """The base of the API's request bodies (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _few_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and len(data) > MAX_BODY_KEYS:
            raise ValueError(f"a request body has at most {MAX_BODY_KEYS} keys, "
                             f"got {len(data)}")
        return data



def _limits(bounds: Bounds) -> dict[str, float]:
    """The bounds as pydantic's ge/gt/le/lt."""
    limits = {("gt" if bounds.open_low else "ge"): bounds.low,
              ("lt" if bounds.open_high else "le"): bounds.high}
    return {k: v for k, v in limits.items() if v is not None}


def _body_field(f: dataclasses.Field[Any]) -> tuple[Any, Any]:
    """(type, Field) of the body for one request field, from its metadata."""
    default = ... if f.default is dataclasses.MISSING else f.default
    bounds: Bounds | None = f.metadata.get("bounds")
    if bounds is None:  # a name
        return str, Field(default, min_length=1, max_length=f.metadata["max_chars"],
                          description=f.metadata["meaning"])
    if "size" not in f.metadata:
        return Number, Field(default, description=bounds.description, **_limits(bounds))
    smallest = f.metadata["min_magnitude"]
    components = (Annotated[Number, Field(**_limits(bounds))],) * f.metadata["size"]
    return tuple[components], Field(  # type: ignore[valid-type]
        default, description=f"{f.metadata['meaning']}; components within "
                             f"{bounds.range_text()}, one of at least {smallest:g} in "
                             "magnitude",
        json_schema_extra={"contains": {"anyOf": [{"minimum": smallest},
                                                  {"maximum": -smallest}]}})


def _param_field(bounds: Bounds) -> tuple[Any, Any]:
    """(type, Field) of one optional controller parameter (null: unchanged)."""
    if bounds.choices is not None:
        return Literal[bounds.choices] | None, Field(  # type: ignore[valid-type]
            None, description=bounds.description)
    return Number | None, Field(None, description=bounds.description, **_limits(bounds))


def body_for(request: type[Request]) -> type[RequestBody] | None:
    """The JSON body of a request's route (None: it takes none), named after it.

    `SetParams` takes each parameter of PARAMS, optional; any other request its own
    fields but `source`. A body that builds a request that does not `check()` is
    answered 422 as any other bad body."""
    if request is SetParams:
        fields = {name: _param_field(bounds) for name, bounds in PARAMS.items()}
        doc = "A partial change of controller parameters; keys left out or null keep "\
              "their value."
    else:
        fields = {f.name: _body_field(f) for f in dataclasses.fields(request)
                  if f.name != "source"}
        doc = request.__doc__ or request.__name__
    if not fields:
        return None

    def checked(body: RequestBody) -> RequestBody:
        to_request(request, body).check()
        return body

    return create_model(f"{request.__name__}Body", __base__=RequestBody, __doc__=doc,
                        __validators__={"_checked": model_validator(mode="after")(checked)},
                        **fields)


def to_request(request: type[Request], body: RequestBody | None,
               source: str = "api") -> Request:
    """The request a body stands for."""
    if body is None:
        return request(source=source)
    values = body.model_dump(exclude_none=True)
    if request is SetParams:
        return SetParams(values, source=source)
    return request(**values, source=source)
