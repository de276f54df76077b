"""What a JobSpec may hold and what it means: its knobs, its validation and its identity.

The knobs are the JobSpec fields annotated with ``(nbvh.v1.knob)`` (``proto/nbvh/v1/options.proto``), read once
from the descriptors into :class:`Knob` objects. Everything that handles a knob goes through this module, so each
knob is declared exactly once, in ``service.proto``: the service validates a spec with :func:`validate` (every
message names its field, for google.rpc.BadRequest and problem+json); the engine maps a spec onto its
configuration with :func:`apply`; the client's builder sets fields from Python values or command-line words with
:func:`set_fields`; both command lines derive their flags (name, type, choices, help) from :data:`KNOBS`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from google.protobuf import json_format
from google.protobuf.descriptor import EnumDescriptor, FieldDescriptor

from nbvh.proto import scene_mode, subdivision_choice
from nbvh.proto.nbvh.v1 import options_pb2
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.variants import VariantSyntaxError, parse_variants

_NUMERIC = {
    FieldDescriptor.CPPTYPE_INT32: int,
    FieldDescriptor.CPPTYPE_INT64: int,
    FieldDescriptor.CPPTYPE_UINT32: int,
    FieldDescriptor.CPPTYPE_UINT64: int,
    FieldDescriptor.CPPTYPE_FLOAT: float,
    FieldDescriptor.CPPTYPE_DOUBLE: float,
}


DEFAULT_PRESET = "fast"
"""The preset of a spec that names none."""
MAX_LABELS = 64
MAX_LABEL_CHARS = 256
MAX_DISPLAY_NAME_CHARS = 1024


class SpecError(ValueError):
    """A JobSpec field holds a value the API refuses (INVALID_ARGUMENT); ``field`` names it, ``description`` says
    what is wrong without the field's name."""

    def __init__(self, field: str, description: str):
        super().__init__(f"spec.{field}: {description}")
        self.field = field
        self.description = description


def _number(value: float, kind: type) -> str:
    return str(int(value)) if kind is int else f"{value:g}"


@dataclass(frozen=True)
class Knob:
    """One JobSpec field that sets an engine option, with what its annotation declares."""

    field: str
    """The JobSpec field name (also the keyword of the client's builder)."""
    flag: str
    """The command-line flag, without the leading ``--``."""
    config: str
    """Dotted path of the engine option it sets ("cut.target_nodes"); empty for the preset."""
    doc: str
    """Help text."""
    kind: type
    """Python type of a value: int, float, str or bool (an enum knob's values are its choice words, str)."""
    minimum: float | None
    maximum: float | None
    max_exclusive: bool
    unit: str
    min_reason: str
    choices: tuple[str, ...]
    """Accepted words: an enum's choices, or a string field's declared values; empty: any value of ``kind``."""
    has_presence: bool
    """The field is ``optional``: set or not, whatever its value (zero is then a value like any other)."""
    enum: EnumDescriptor | None

    # --- values --------------------------------------------------------------------------------------------
    def is_set(self, spec: pb.JobSpec) -> bool:
        """Whether the spec sets this knob (else the preset's value holds)."""
        if self.has_presence:
            return spec.HasField(self.field)
        return bool(getattr(spec, self.field))

    def check(self, value: Any) -> None:
        """Raise :class:`SpecError` unless ``value`` (a Python value, or an enum's choice word) is accepted."""
        if self.choices:
            if value not in self.choices:
                raise self._unknown(value)
            return
        if self.kind not in (int, float):
            return
        low, high = self.minimum, self.maximum
        if (low is None or value >= low) and (
            high is None or value < high or (value == high and not self.max_exclusive)
        ):
            return
        unit = f" {self.unit}" if self.unit else ""
        if low is not None and high is not None:
            if self.kind is int and not self.max_exclusive:
                text = f"must be in {_number(low, int)}..{_number(high, int)}"
            else:
                close = ")" if self.max_exclusive else "]"
                text = f"must be in [{_number(low, self.kind)}, {_number(high, self.kind)}{close}"
        elif low is not None:
            text = f"at least {_number(low, self.kind)}{unit}" + (f" ({self.min_reason})" if self.min_reason else "")
        else:
            assert high is not None  # the accepted case above returned when both bounds are None
            text = f"at most {_number(high, self.kind)}" + (" (exclusive)" if self.max_exclusive else "")
        raise SpecError(self.field, f"{text}, got {_number(value, self.kind)}")

    def value(self, spec: pb.JobSpec) -> Any:
        """The knob's value in the spec as the client sees it (an enum's choice word)."""
        raw = getattr(spec, self.field)
        if self.enum is not None:  # an open enum may carry a number this version does not know
            return self._enum_values().get(raw, (str(raw), ""))[0]
        return raw

    def config_value(self, spec: pb.JobSpec) -> Any:
        """The value the engine option takes (an enum's ``config_value``)."""
        raw = getattr(spec, self.field)
        if self.enum is not None:
            return self._enum_values()[raw][1]
        return raw

    def set(self, spec: pb.JobSpec, value: Any) -> None:
        """Set the field from a Python value: a number, a bool, or a choice word (an enum also takes its
        ``config_value`` word, e.g. "cuda", and is case-insensitive; a word no enum value has is refused, as it
        cannot be sent). Ranges and string choices are left to :func:`validate`, the server's: it may accept
        more than this client's copy of the contract knows. Zero, False or "" on a field without presence
        clears it (the preset's value), as the wire format cannot tell them apart."""
        if not self.has_presence and not value:
            spec.ClearField(self.field)
            return
        if self.enum is not None:
            words: dict[str, int] = {}
            for number, (choice, config_value) in self._enum_values().items():
                words.setdefault(config_value, number)
                words[choice] = number
            key = str(value).lower()
            if key not in words:
                raise self._unknown(value)
            setattr(spec, self.field, words[key])
            return
        setattr(spec, self.field, self.kind(value))

    def _unknown(self, value: Any) -> SpecError:
        what = self.field.replace("_", " ")
        return SpecError(self.field, f"unknown {what} {value!r}; choose one of {', '.join(self.choices)}")

    def _enum_values(self) -> dict[int, tuple[str, str]]:
        assert self.enum is not None
        return _enum_words(self.enum)


def _enum_words(enum: EnumDescriptor) -> dict[int, tuple[str, str]]:
    """{number: (choice, config_value)}; a value without an annotation (an UNSPECIFIED that means "the
    preset's") maps to empty words."""
    out = {}
    for v in enum.values:
        note = v.GetOptions().Extensions[options_pb2.knob_value]
        out[v.number] = (note.choice, note.config_value or note.choice)
    return out


def _read(field: FieldDescriptor) -> Knob | None:
    options = field.GetOptions()
    if not options.HasExtension(options_pb2.knob):
        return None
    note = options.Extensions[options_pb2.knob]
    enum = field.enum_type
    if enum is not None:
        kind: type = str
        choices = tuple(choice for choice, _ in _enum_words(enum).values() if choice)
    elif field.cpp_type == FieldDescriptor.CPPTYPE_BOOL:
        kind, choices = bool, ()
    elif field.cpp_type == FieldDescriptor.CPPTYPE_STRING:
        kind, choices = str, tuple(note.choices)
    else:
        kind, choices = _NUMERIC[field.cpp_type], ()
    return Knob(
        field=field.name,
        flag=note.flag or field.name.replace("_", "-"),
        config=note.config,
        doc=note.doc,
        kind=kind,
        minimum=note.min if note.HasField("min") else None,
        maximum=note.max if note.HasField("max") else None,
        max_exclusive=note.max_exclusive,
        unit=note.unit,
        min_reason=note.min_reason,
        choices=choices,
        has_presence=field.has_presence,
        enum=enum,
    )


KNOBS: tuple[Knob, ...] = tuple(k for k in map(_read, pb.JobSpec.DESCRIPTOR.fields) if k is not None)
"""Every knob, in field-number order."""
BY_FIELD = {k.field: k for k in KNOBS}


def validate(spec: pb.JobSpec) -> None:
    """Raise :class:`SpecError` for the first field that holds a refused value: a knob outside its
    declaration, too many or malformed labels, an overlong display name, a malformed variant selection, an
    unknown subdivision mode, a tolerance out of range or an unknown scene mode."""
    for knob in KNOBS:
        if knob.is_set(spec):
            knob.check(knob.value(spec))
    if len(spec.labels) > MAX_LABELS:
        raise SpecError("labels", f"at most {MAX_LABELS} labels, got {len(spec.labels)}")
    for key, value in spec.labels.items():
        if not key or len(key) > MAX_LABEL_CHARS or len(value) > MAX_LABEL_CHARS or any(c in key for c in " =\t\n"):
            raise SpecError(
                "labels",
                f"label {key!r}: keys are 1..{MAX_LABEL_CHARS} characters without spaces "
                f"or '=', values at most {MAX_LABEL_CHARS}",
            )
    if len(spec.display_name) > MAX_DISPLAY_NAME_CHARS:
        raise SpecError("display_name", f"at most {MAX_DISPLAY_NAME_CHARS} characters")
    try:
        parse_variants(spec.variants)
    except VariantSyntaxError as exc:
        raise SpecError("variants", str(exc)) from None
    try:
        subdivision_choice.mode_word(spec.subdivision)
    except ValueError as exc:
        raise SpecError("subdivision", str(exc)) from None
    problem = subdivision_choice.tolerance_problem(spec.subdivision_tolerance)
    if problem:
        raise SpecError("subdivision_tolerance", problem)
    try:
        scene_mode.mode_word(spec.scene_mode)
    except ValueError as exc:
        raise SpecError("scene_mode", str(exc)) from None


def spec_key(spec: pb.JobSpec) -> str:
    """Identity of what a spec builds: equal for specs that train the same bundle (name and labels excluded)."""
    trained = pb.JobSpec()
    trained.CopyFrom(spec)
    trained.display_name = ""
    trained.labels.clear()
    if not trained.preset:
        trained.preset = DEFAULT_PRESET
    canonical = json_format.MessageToJson(trained, sort_keys=True, indent=0)
    return hashlib.sha256(canonical.encode()).hexdigest()


def apply(spec: pb.JobSpec, config: Any) -> None:
    """Set on ``config`` (the engine's CompressConfig, reached by each knob's dotted path) every option the spec
    sets; options the spec leaves unset keep the values ``config`` has (the preset's)."""
    for knob in KNOBS:
        if knob.config and knob.is_set(spec):
            *parents, name = knob.config.split(".")
            target = config
            for part in parents:
                target = getattr(target, part)
            if not hasattr(target, name):
                raise AttributeError(f"knob {knob.field}: the configuration has no option {knob.config!r}")
            setattr(target, name, knob.config_value(spec))


def set_fields(spec: pb.JobSpec, values: dict[str, Any]) -> None:
    """Set knobs on ``spec`` by field name. ``None``, and zero / "" / False on a field without presence (the
    wire's "the preset's"), leave a knob as it is: the builders' "not given"."""
    for name, value in values.items():
        if value is None:
            continue
        if name not in BY_FIELD:
            raise TypeError(f"JobSpec has no knob {name!r}; knobs: {', '.join(BY_FIELD)}")
        knob = BY_FIELD[name]
        if knob.has_presence or value:
            knob.set(spec, value)
