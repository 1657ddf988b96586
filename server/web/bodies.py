"""What every JSON request body of the console's API shares.

`RequestBody` refuses unknown keys, non-finite numbers and, before anything else is
looked at, a body with more than MAX_BODY_KEYS keys (so that a 64 KiB body of unknown
keys costs microseconds, not thousands of error records). `Number` is a float that
takes JSON numbers only: `false` or `"1"` is not a number.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Strict, model_validator

# No body of the API has more keys than this (ParamsUpdate has 11).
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
