"""JSON Schema validation of scenario messages: a fast conservative test generated from each
schema (:class:`_FastCheck`), and the compiled ``jsonschema`` validator that judges and
words the error for a message the fast test rejects."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from functools import cache
from typing import Any, Final

from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError

from .format import CHANNEL_SCHEMAS, load_schema

_FAST_KEYWORDS: Final = frozenset(
    {
        "type",
        "required",
        "properties",
        "additionalProperties",
        "items",
        "minItems",
        "maxItems",
        "minimum",
        "maximum",
        "exclusiveMinimum",
        "exclusiveMaximum",
        "minLength",
        "$ref",
    }
)
_ANNOTATIONS: Final = frozenset(
    {"$schema", "$id", "$comment", "$defs", "title", "description", "examples", "default"}
)
# Python tests of the JSON types as the json module decodes them. Stricter than JSON Schema for
# "integer" (3.0 is a JSON Schema integer): such a value falls back to jsonschema.
_TYPE_TESTS: Final = {
    "object": "type({x}) is dict",
    "array": "type({x}) is list",
    "string": "type({x}) is str",
    "number": "(type({x}) is float or type({x}) is int)",
    "integer": "type({x}) is int",
    "null": "{x} is None",
    "boolean": "type({x}) is bool",
}
_BOUNDS: Final = {
    "minimum": ">=",
    "maximum": "<=",
    "exclusiveMinimum": ">",
    "exclusiveMaximum": "<",
}


def _is_number(x: object) -> bool:
    t = type(x)
    return t is float or t is int


class _FastCheck:
    """Python source generated from a JSON Schema: one function, no per-keyword calls.

    The test is *conservative*: it accepts only instances the full validator accepts (the tests
    check this on mutated messages), and may reject a few valid ones, which then go to
    ``jsonschema``. Generation raises on a keyword it does not know, so a change of a schema
    file cannot silently loosen the fast path.
    """

    def __init__(self, schema: dict[str, Any]) -> None:
        self._defs: dict[str, Any] = schema.get("$defs", {})
        self._lines = ["def check(x0):"]
        self._n = 0
        self._node(schema, "x0", 1)
        self._lines.append("    return True")
        self.source = "\n".join(self._lines)
        namespace: dict[str, Any] = {"_ABSENT": _ABSENT}
        title = schema.get("title", "schema")
        exec(compile(self.source, f"<fast check of {title}>", "exec"), namespace)
        self.check: Callable[[object], bool] = namespace["check"]

    def _emit(self, indent: int, line: str) -> None:
        self._lines.append("    " * indent + line)

    def _var(self) -> str:
        self._n += 1
        return f"x{self._n}"

    def _node(self, node: dict[str, Any], x: str, ind: int) -> None:
        unknown = set(node) - _FAST_KEYWORDS - _ANNOTATIONS
        if unknown:
            raise RuntimeError(f"fast check: unsupported schema keywords {sorted(unknown)}")
        if "$ref" in node:
            ref: str = node["$ref"]
            if not ref.startswith("#/$defs/") or set(node) - _ANNOTATIONS != {"$ref"}:
                raise RuntimeError(f"fast check: unsupported $ref use {ref!r}")
            self._node(self._defs[ref.removeprefix("#/$defs/")], x, ind)
            return
        types = node.get("type")
        names = [] if types is None else [types] if isinstance(types, str) else list(types)
        if names:
            test = " or ".join(_TYPE_TESTS[t].format(x=x) for t in names)
            self._emit(ind, f"if not ({test}): return False")
        for key, op in _BOUNDS.items():
            if key in node:
                bound = float(node[key])
                self._emit(
                    ind,
                    f"if {_TYPE_TESTS['number'].format(x=x)} and not ({x} {op} {bound!r}): "
                    "return False",
                )
        if "minLength" in node:
            self._emit(
                ind, f"if type({x}) is str and len({x}) < {int(node['minLength'])}: return False"
            )
        object_keys = {"required", "properties", "additionalProperties"} & set(node)
        if object_keys:
            inner = self._guard(names, "object", x, ind)
            if "required" in node:
                missing = " or ".join(f"{k!r} not in {x}" for k in node["required"])
                self._emit(inner, f"if {missing}: return False")
            for key, sub in node.get("properties", {}).items():
                y = self._var()
                self._emit(inner, f"{y} = {x}.get({key!r}, _ABSENT)")
                self._emit(inner, f"if {y} is not _ABSENT:")
                self._emit(inner + 1, "pass")
                self._node(sub, y, inner + 1)
            extra = node.get("additionalProperties", True)
            if extra is False:
                allowed = sorted(node.get("properties", {}))
                self._emit(inner, f"if not set({x}) <= {set(allowed)!r}: return False")
            elif extra is not True:
                raise RuntimeError("fast check: additionalProperties must be a boolean")
        array_keys = {"items", "minItems", "maxItems"} & set(node)
        if array_keys:
            inner = self._guard(names, "array", x, ind)
            if "minItems" in node:
                self._emit(inner, f"if len({x}) < {int(node['minItems'])}: return False")
            if "maxItems" in node:
                self._emit(inner, f"if len({x}) > {int(node['maxItems'])}: return False")
            if "items" in node:
                y = self._var()
                self._emit(inner, f"for {y} in {x}:")
                self._emit(inner + 1, "pass")
                self._node(node["items"], y, inner + 1)

    def _guard(self, names: list[str], kind: str, x: str, ind: int) -> int:
        """Keywords of ``kind`` apply only to instances of it: open an ``if`` unless the type
        check above already guarantees it."""
        if names == [kind]:
            return ind
        self._emit(ind, f"if {_TYPE_TESTS[kind].format(x=x)}:")
        self._emit(ind + 1, "pass")
        return ind + 1


class _Absent:
    __slots__ = ()


_ABSENT: Final = _Absent()


def _compile_fast(schema: dict[str, Any]) -> Callable[[object], bool]:
    """The fast conservative test of ``schema`` (see :class:`_FastCheck`)."""
    return _FastCheck(schema).check


_JSON_TYPE_NAMES: Final = {
    dict: "an object",
    list: "an array",
    str: "a string",
    bool: "a boolean",
    type(None): "null",
    int: "an integer",
    float: "a number",
}


def _field_of(path: Iterable[str | int]) -> str:
    """``["detections", 2, "covariance"]`` -> ``"detections[2].covariance"``."""
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += f".{p}" if out else str(p)
    return out


def _describe(err: ValidationError) -> tuple[list[str | int], str]:
    """Path of the offending field and a short description of a ``jsonschema`` error."""
    path: list[str | int] = list(err.absolute_path)
    inst = err.instance
    kind = err.validator
    value = err.validator_value
    if kind == "required" and isinstance(inst, dict):
        missing = [k for k in value if k not in inst]
        path.append(missing[0] if missing else "?")
        return path, "missing (required)"
    if kind == "type":
        wanted = value if isinstance(value, str) else " or ".join(value)
        got = _JSON_TYPE_NAMES.get(type(inst), type(inst).__name__)
        return path, f"expected {wanted}, got {got}"
    if kind in ("minItems", "maxItems") and isinstance(inst, list):
        bound = "at least" if kind == "minItems" else "at most"
        return path, f"has {len(inst)} entries, expected {bound} {value}"
    text = err.message
    return path, text if len(text) <= 200 else text[:197] + "..."


class _MessageValidator:
    """One compiled ``jsonschema`` validator per schema plus, for the per-frame channel
    schemas, its fast conservative test (the metadata record is read once: no fast path)."""

    def __init__(self, schema_name: str) -> None:
        schema = load_schema(schema_name)
        self.name = schema_name
        self.validator = Draft202012Validator(schema)
        fast = schema_name in CHANNEL_SCHEMAS.values()
        self.fast: Callable[[object], bool] = _compile_fast(schema) if fast else lambda x: False

    def errors(self, instance: object) -> list[ValidationError]:
        """All schema violations of ``instance`` (empty when valid)."""
        if self.fast(instance):
            return []
        return list(self.validator.iter_errors(instance))


@cache
def _validator(schema_name: str) -> _MessageValidator:
    return _MessageValidator(schema_name)
