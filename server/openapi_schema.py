"""JSON Schema for the nbvh.v1 messages, derived from their descriptors: the REST bodies are these messages in the
proto3 JSON mapping (``json_format.MessageToDict(..., preserving_proto_field_name=True)``), so the OpenAPI
document takes their shape from the same declaration instead of a second, hand-typed copy.

What the mapping writes, and so what the schemas say: 64-bit integers as decimal strings, enums by value name,
``google.protobuf.Timestamp`` as an RFC 3339 date-time, maps as objects, repeated fields as arrays, fields at
their default value left out (so no property is required). Descriptions come from the knob annotations
(``options.proto``) and from the comments in the ``.proto`` file that ships beside the generated module (the
compiled descriptors carry no source info).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from google.protobuf.descriptor import Descriptor, EnumDescriptor, FieldDescriptor

from nbvh.proto.job_spec import BY_FIELD

Schema = dict[str, Any]
REF = "#/components/schemas/"

_INT32 = {FieldDescriptor.TYPE_INT32, FieldDescriptor.TYPE_SINT32, FieldDescriptor.TYPE_SFIXED32}
_UINT32 = {FieldDescriptor.TYPE_UINT32, FieldDescriptor.TYPE_FIXED32}
_INT64 = {FieldDescriptor.TYPE_INT64, FieldDescriptor.TYPE_SINT64, FieldDescriptor.TYPE_SFIXED64}
_UINT64 = {FieldDescriptor.TYPE_UINT64, FieldDescriptor.TYPE_FIXED64}
_FLOAT = {FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT}
_WELL_KNOWN: dict[str, Schema] = {
    "google.protobuf.Timestamp": {"type": "string", "format": "date-time"},
}
_FIELD = re.compile(r"^\s*(?:optional\s+|repeated\s+)?[\w.<>, ]+?\s+(\w+)\s*=\s*\d+")
_ENUM_VALUE = re.compile(r"^\s*([A-Z][A-Z0-9_]*)\s*=\s*-?\d+")
_BLOCK = re.compile(r"^\s*(message|enum)\s+(\w+)\s*\{")


def proto_comments(proto: Path) -> dict[str, str]:
    """``{"Message": ..., "Message.field": ..., "Enum.VALUE": ...}``: each declaration's leading ``//`` comment
    block, else its trailing comment on the same line. Nested declarations are named by their innermost block."""
    found: dict[str, str] = {}
    stack: list[str] = []
    leading: list[str] = []
    for line in proto.read_text().splitlines():
        code, _, trailing = line.partition("//")
        if not code.strip():
            if trailing:
                leading.append(trailing.strip())
            else:
                leading = []
            continue
        block = _BLOCK.match(code)
        match = _FIELD.match(code) or _ENUM_VALUE.match(code)
        key = ""
        if block:
            key = block.group(2)
        elif match and stack and stack[-1]:  # not a line inside an option block
            key = f"{stack[-1]}.{match.group(1)}"
        text = " ".join(leading) or trailing.strip()
        if key and text:
            found[key] = text
        leading = []
        name = block.group(2) if block else ""
        for char in code:  # option blocks ([(knob) = {...}]) open braces too: they get an empty name
            if char == "{":
                stack.append(name)
                name = ""
            elif char == "}" and stack:
                stack.pop()
    return found


def _scalar(field: FieldDescriptor) -> Schema:
    t = field.type
    if t == FieldDescriptor.TYPE_BOOL:
        return {"type": "boolean"}
    if t == FieldDescriptor.TYPE_STRING:
        return {"type": "string"}
    if t == FieldDescriptor.TYPE_BYTES:
        return {"type": "string", "format": "byte"}
    if t in _FLOAT:
        return {"type": "number"}
    if t in _INT32:
        return {"type": "integer", "format": "int32"}
    if t in _UINT32:
        return {"type": "integer", "minimum": 0, "maximum": 2**32 - 1}
    # The proto3 JSON mapping writes 64-bit integers as strings: JavaScript numbers lose precision past 2**53.
    if t in _INT64:
        return {"type": "string", "format": "int64", "pattern": "^-?[0-9]+$"}
    if t in _UINT64:
        return {"type": "string", "format": "uint64", "pattern": "^[0-9]+$"}
    raise TypeError(f"no JSON Schema for proto field type {t} ({field.full_name})")


class SchemaSet:
    """Component schemas for messages and enums, each added once with everything it references."""

    def __init__(self, comments: dict[str, str]):
        self.comments = comments
        self.schemas: dict[str, Schema] = {}

    def add(self, descriptor: Descriptor | EnumDescriptor) -> Schema:
        """Add ``descriptor`` (and what it references); a ``$ref`` to it."""
        if descriptor.full_name in _WELL_KNOWN:
            return dict(_WELL_KNOWN[descriptor.full_name])
        name = descriptor.name
        if name not in self.schemas:
            self.schemas[name] = {}  # a placeholder first: messages may refer to themselves
            if isinstance(descriptor, EnumDescriptor):
                self.schemas[name] = self._enum(descriptor)
            else:
                self.schemas[name] = self._message(descriptor)
        return {"$ref": REF + name}

    def _described(self, schema: Schema, key: str) -> Schema:
        if key in self.comments:
            schema["description"] = self.comments[key]
        return schema

    def _enum(self, enum: EnumDescriptor) -> Schema:
        values = [v.name for v in enum.values]
        notes = [f"{v}: {self.comments[f'{enum.name}.{v}']}" for v in values if f"{enum.name}.{v}" in self.comments]
        schema = self._described({"type": "string", "enum": values, "title": enum.name}, enum.name)
        if notes:
            schema["description"] = "; ".join([schema.get("description", f"{enum.name} values"), *notes])
        return schema

    def _message(self, message: Descriptor) -> Schema:
        properties = {f.name: self._field(message, f) for f in message.fields}
        schema: Schema = {"type": "object", "title": message.name, "properties": properties}
        # The server's parser refuses unknown fields, and its writer emits only declared ones.
        schema["additionalProperties"] = False
        return self._described(schema, message.name)

    def _value(self, field: FieldDescriptor) -> Schema:
        if field.type == FieldDescriptor.TYPE_MESSAGE:
            return self.add(field.message_type)
        if field.type == FieldDescriptor.TYPE_ENUM:
            return self.add(field.enum_type)
        return _scalar(field)

    def _field(self, message: Descriptor, field: FieldDescriptor) -> Schema:
        entry = field.message_type
        if entry is not None and entry.GetOptions().map_entry:
            value = self._value(entry.fields_by_name["value"])
            schema: Schema = {"type": "object", "additionalProperties": value}
        elif field.is_repeated:
            schema = {"type": "array", "items": self._value(field)}
        else:
            schema = self._value(field)
        if "$ref" in schema:  # siblings of $ref are ignored by OpenAPI 3.0 tools: wrap it
            schema = {"allOf": [schema]}
        knob = BY_FIELD.get(field.name) if message.full_name == "nbvh.v1.JobSpec" else None
        if knob is not None:
            schema["description"] = knob.doc
            number = int if schema.get("type") == "integer" else float
            if knob.minimum is not None and schema.get("type") in ("integer", "number"):
                # Present values are in range: zero ("the preset's value") is never written, and never checked.
                schema["minimum"] = number(knob.minimum)
            if knob.maximum is not None and schema.get("type") in ("integer", "number"):
                schema["exclusiveMaximum" if knob.max_exclusive else "maximum"] = number(knob.maximum)
            if knob.choices and schema.get("type") == "string":
                schema["enum"] = list(knob.choices)
            return schema
        return self._described(schema, f"{message.name}.{field.name}")


def message_schemas(*messages: Descriptor, proto: Path | None = None) -> dict[str, Schema]:
    """Component schemas of ``messages`` and every message and enum they reference, by short name."""
    source = proto if proto is not None else Path(messages[0].file.name).name
    path = Path(source)
    if not path.is_absolute():
        from nbvh.proto.nbvh.v1 import service_pb2

        path = Path(service_pb2.__file__).with_name(path.name)
    schemas = SchemaSet(proto_comments(path) if path.exists() else {})
    for message in messages:
        schemas.add(message)
    return schemas.schemas
