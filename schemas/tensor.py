"""Tensor fields on the wire (docs/method.md, "Sharing across deployments").

A tensor field accepts either a (nested) JSON list of numbers or
``{"dtype": "float32", "shape": [...], "b64": "..."}`` with little-endian raw
bytes. It decodes to float32 and remembers which encoding it came in, so a
response can answer in the encoding the request used. Non-finite values,
ragged lists, a wrong rank, unknown dtypes, bad base64 and byte counts that do
not match the shape are refused (pydantic turns the ValueError into a 422 that
names the field).
"""

from __future__ import annotations

import binascii
import math
from typing import Annotated, Any, ClassVar, Literal, cast

import numpy as np
import pybase64
from pydantic import BaseModel, ConfigDict, Field, GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema

Encoding = Literal["list", "b64"]
ENCODINGS: tuple[str, ...] = ("list", "b64")
WIRE_DTYPES: dict[str, np.dtype] = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8")}
# One tensor may not hold more numbers than this; the request body limit is the
# first line of defence, this keeps a shape lie from allocating.
MAX_ELEMENTS = 1 << 24
# The largest finite float32: a number beyond it decodes to Inf and is refused, so the document says so.
FLOAT32_MAX = float(np.finfo(np.float32).max)
# Every number a request's statistics or prompt carries lies within +-MAX_VALUE. Finite is not enough:
# a library holding 3e38 overflows to Inf on its first distance (the asset map's eigensolver then
# failed with a 500). At 1e8, the scale the solver is tested at (tests/core/test_numerical_robustness.py),
# a squared W2 distance over 2C = 32,768 channels is 1.3e21 and a Gram entry summed over K = 4,096
# assets 1.3e24, far inside float32's 3.4e38. Features and prompts of real policies are within +-1e3.
MAX_VALUE = 1e8
# Standard base64 with its padding, as pybase64.b64decode(validate=True) takes it.
B64_PATTERN = r"^(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$"


class Tensor:
    """A float32 array plus the encoding it travels in. Subclasses fix the rank."""

    ndim: ClassVar[int | None] = None
    limit: ClassVar[float] = FLOAT32_MAX  # |value| <= limit (answers: any finite float32)
    minimum: ClassVar[float | None] = None  # a lower bound above -limit (InputScale: 0)
    __slots__ = ("array", "encoding")

    def __init__(self, array: Any, encoding: Encoding = "b64") -> None:
        if hasattr(array, "detach"):  # a torch tensor, without importing torch
            array = array.detach().cpu().numpy()
        self.array = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
        self.encoding = encoding

    def __repr__(self) -> str:
        return f"{type(self).__name__}(shape={self.array.shape}, encoding={self.encoding!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Tensor) and np.array_equal(self.array, other.array)

    __hash__ = None  # type: ignore[assignment]  # mutable array inside: unhashable

    @property
    def shape(self) -> tuple[int, ...]:
        return self.array.shape

    # ---- decode / encode -------------------------------------------------------

    @classmethod
    def decode(cls, value: Any) -> Tensor:
        if isinstance(value, Tensor):
            array, encoding = value.array, value.encoding
        elif isinstance(value, dict):
            array, encoding = _decode_b64(value), "b64"
        elif isinstance(value, (list, tuple)):
            array, encoding = _decode_list(value), "list"
        elif isinstance(value, np.ndarray) or hasattr(value, "detach"):
            return cls(value, "b64")
        else:
            raise ValueError("a tensor is a JSON list of numbers or an object {dtype, shape, b64}")
        if cls.ndim is not None and array.ndim != cls.ndim:
            raise ValueError(f"expected a {cls.ndim}-D tensor, got shape {list(array.shape)}")
        if not np.all(np.isfinite(array)):
            raise ValueError("tensor holds NaN or Inf (or a value outside float32 range)")
        if cls.limit < FLOAT32_MAX and array.size and float(np.max(np.abs(array))) > cls.limit:
            raise ValueError(f"tensor holds a value of magnitude above {cls.limit:g} (the largest a request may send)")
        return cls(array, encoding)

    def encode(self, encoding: Encoding | None = None) -> Any:
        encoding = encoding or self.encoding
        if encoding == "list":
            return self.array.tolist()
        return {
            "dtype": "float32",
            "shape": list(self.array.shape),
            "b64": pybase64.b64encode_as_string(self.array.astype("<f4", copy=False).tobytes()),
        }

    # ---- pydantic hooks --------------------------------------------------------

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        # The ref makes the OpenAPI document name each tensor kind once (components/schemas/Vector,
        # Matrix) and point to it from every field, which client generators need (an inline anyOf
        # in every field makes openapi-python-client drop the operations that carry tensors).
        return core_schema.no_info_plain_validator_function(
            cls.decode,
            ref=f"assetbridge.{cls.__name__}",
            serialization=core_schema.plain_serializer_function_ser_schema(lambda t: t.encode(), when_used="always"),
        )

    @classmethod
    def __get_pydantic_json_schema__(
        cls, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        low = -cls.limit if cls.minimum is None else cls.minimum
        nested: dict[str, Any] = {"type": "number", "minimum": low, "maximum": cls.limit}
        for _ in range(cls.ndim or 1):
            nested = {"type": "array", "items": nested}
        return {
            # The generator's generate_inner (handler() would inline it), so B64Tensor is a component of
            # its own; pydantic's handler type does not declare the generator it carries.
            "anyOf": [
                nested,
                cast(Any, handler).generate_json_schema.generate_inner(B64Tensor.__pydantic_core_schema__),
            ],
            "title": cls.__name__,
            "description": f"{cls.ndim}-D float tensor: a JSON list or base64 raw little-endian bytes",
        }


class B64Tensor(BaseModel):
    """The base64 encoding of a tensor, as the OpenAPI document names it (Tensor.decode parses it)."""

    model_config = ConfigDict(extra="forbid")

    dtype: Literal["float32", "float64"]
    shape: list[Annotated[int, Field(ge=0)]]
    b64: str = Field(
        pattern=B64_PATTERN,
        description="little-endian raw bytes, base64 with padding: exactly prod(shape) x the dtype's size bytes",
    )


class Vector(Tensor):
    """A 1-D tensor, e.g. mean or std: (C,)."""

    ndim = 1


class Matrix(Tensor):
    """A 2-D tensor, e.g. a prompt: (L, C)."""

    ndim = 2


# The tensors a request sends: within +-MAX_VALUE, which the OpenAPI document states as each number's
# minimum and maximum. Answers keep Vector and Matrix, so a client reads whatever an older server stored.
class InputVector(Vector):
    """A 1-D tensor a request sends, e.g. a mean: (C,), every value within +-MAX_VALUE."""

    limit = MAX_VALUE


class InputScale(InputVector):
    """A 1-D tensor of values >= 0 a request sends, e.g. a std: (C,). The model that holds it checks the
    sign (its message names the field); this class says so in the OpenAPI document."""

    minimum = 0.0


class InputMatrix(Matrix):
    """A 2-D tensor a request sends, e.g. a prompt: (L, C), every value within +-MAX_VALUE."""

    limit = MAX_VALUE


def _decode_list(value: list[Any] | tuple[Any, ...]) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):
        raise ValueError("tensor list is ragged (rows of different lengths)") from None
    # numpy would coerce strings ("1.0") and keep booleans; only numbers pass.
    if array.dtype.kind not in "iuf":
        raise ValueError("tensor list must hold numbers only")
    with np.errstate(over="ignore"):
        return array.astype(np.float32)


def _decode_b64(value: dict[str, Any]) -> np.ndarray:
    if set(value) != {"dtype", "shape", "b64"}:
        raise ValueError(f"a base64 tensor has exactly the keys dtype, shape, b64; got {sorted(value)}")
    dtype_name, shape, payload = value["dtype"], value["shape"], value["b64"]
    if not isinstance(dtype_name, str) or dtype_name not in WIRE_DTYPES:
        raise ValueError(f"unknown dtype {dtype_name!r}; expected one of {list(WIRE_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise ValueError("shape must be a list of non-negative integers")
    count = math.prod(shape)
    if count > MAX_ELEMENTS:
        raise ValueError(f"tensor of {count} elements exceeds the limit of {MAX_ELEMENTS}")
    if not isinstance(payload, str):
        raise ValueError("b64 must be a base64 string")
    try:
        raw = pybase64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError):
        raise ValueError("b64 is not valid base64") from None
    dtype = WIRE_DTYPES[dtype_name]
    if len(raw) != count * dtype.itemsize:
        raise ValueError(f"b64 holds {len(raw)} bytes but shape {shape} of {dtype_name} needs {count * dtype.itemsize}")
    with np.errstate(over="ignore"):
        return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(np.float32)
