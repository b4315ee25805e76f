"""Minimal Waymo Open Dataset protobuf messages, built at run time (no TensorFlow, no protoc).

Only the fields the loaders read are declared, with the field numbers published in waymo-open-dataset's
``waymo_open_dataset/dataset.proto``, ``label.proto`` and ``protos/scenario.proto``; every other field (camera
images, range images, maps...) is an unknown field to these messages, which protobuf skips when parsing. The
same messages written as a ``.proto`` file, for readers, are in ``protos/waymo_minimal.proto`` next to this
module (a test checks that the two agree).

The descriptors live in a private descriptor pool, so they never clash with the official
``waymo_open_dataset`` package if that is imported in the same process. protobuf is imported on first use only:
without it the error says how to install it (``pip install 'editfollower[waymo]'``).
"""

from __future__ import annotations

import functools
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from editfollower.core.errors import DataError, MissingDependencyError

#: The human-readable copy of the messages declared below.
PROTO_FILE = Path(__file__).with_name("protos") / "waymo_minimal.proto"
PACKAGE = "waymo.open_dataset"

#: Label.Type.TYPE_VEHICLE (perception laser labels)
LABEL_TYPE_VEHICLE = 1
#: Track.ObjectType.TYPE_VEHICLE (motion scenarios)
TRACK_TYPE_VEHICLE = 1

# (message name, [(field name, number, type, label, type name)], [(enum name, [(value name, number)])]).
# Nested messages are written "Outer.Inner", after their outer message. Types are
# FieldDescriptorProto.Type names without "TYPE_".
_O, _R = "optional", "repeated"
MESSAGES: list[tuple[str, list[tuple[str, int, str, str, str]], list[tuple[str, list[tuple[str, int]]]]]] = [
    ("Transform", [("transform", 1, "DOUBLE", _R, "")], []),
    ("Context", [("name", 1, "STRING", _O, "")], []),
    (
        "Label",
        [
            ("box", 1, "MESSAGE", _O, "Label.Box"),
            ("metadata", 2, "MESSAGE", _O, "Label.Metadata"),
            ("type", 3, "ENUM", _O, "Label.Type"),
            ("id", 4, "STRING", _O, ""),
        ],
        [
            (
                "Type",
                [
                    ("TYPE_UNKNOWN", 0),
                    ("TYPE_VEHICLE", 1),
                    ("TYPE_PEDESTRIAN", 2),
                    ("TYPE_SIGN", 3),
                    ("TYPE_CYCLIST", 4),
                ],
            )
        ],
    ),
    (
        "Label.Box",
        [
            ("center_x", 1, "DOUBLE", _O, ""),
            ("center_y", 2, "DOUBLE", _O, ""),
            ("center_z", 3, "DOUBLE", _O, ""),
            ("width", 4, "DOUBLE", _O, ""),
            ("length", 5, "DOUBLE", _O, ""),
            ("height", 6, "DOUBLE", _O, ""),
            ("heading", 7, "DOUBLE", _O, ""),
        ],
        [],
    ),
    (
        "Label.Metadata",
        [
            ("speed_x", 1, "DOUBLE", _O, ""),
            ("speed_y", 2, "DOUBLE", _O, ""),
            ("accel_x", 3, "DOUBLE", _O, ""),
            ("accel_y", 4, "DOUBLE", _O, ""),
            ("speed_z", 5, "DOUBLE", _O, ""),
            ("accel_z", 6, "DOUBLE", _O, ""),
        ],
        [],
    ),
    (
        "Frame",
        [
            ("context", 1, "MESSAGE", _O, "Context"),
            ("timestamp_micros", 2, "INT64", _O, ""),
            ("pose", 3, "MESSAGE", _O, "Transform"),
            ("laser_labels", 6, "MESSAGE", _R, "Label"),
        ],
        [],
    ),
    (
        "ObjectState",
        [
            ("center_x", 2, "DOUBLE", _O, ""),
            ("center_y", 3, "DOUBLE", _O, ""),
            ("center_z", 4, "DOUBLE", _O, ""),
            ("length", 5, "FLOAT", _O, ""),
            ("width", 6, "FLOAT", _O, ""),
            ("height", 7, "FLOAT", _O, ""),
            ("heading", 8, "FLOAT", _O, ""),
            ("velocity_x", 9, "FLOAT", _O, ""),
            ("velocity_y", 10, "FLOAT", _O, ""),
            ("valid", 11, "BOOL", _O, ""),
        ],
        [],
    ),
    (
        "Track",
        [
            ("id", 1, "INT32", _O, ""),
            ("object_type", 2, "ENUM", _O, "Track.ObjectType"),
            ("states", 3, "MESSAGE", _R, "ObjectState"),
        ],
        [
            (
                "ObjectType",
                [
                    ("TYPE_UNSET", 0),
                    ("TYPE_VEHICLE", 1),
                    ("TYPE_PEDESTRIAN", 2),
                    ("TYPE_CYCLIST", 3),
                    ("TYPE_OTHER", 4),
                ],
            )
        ],
    ),
    (
        "Scenario",
        [
            ("timestamps_seconds", 1, "DOUBLE", _R, ""),
            ("tracks", 2, "MESSAGE", _R, "Track"),
            ("scenario_id", 5, "STRING", _O, ""),
            ("sdc_track_index", 6, "INT32", _O, ""),
            ("current_time_index", 10, "INT32", _O, ""),
        ],
        [],
    ),
]


def _import_protobuf() -> tuple[Any, Any, Any]:
    try:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    except ImportError:
        raise MissingDependencyError(
            "the Waymo sources need the protobuf package, which is not installed: pip install 'editfollower[waymo]'"
        ) from None
    return descriptor_pb2, descriptor_pool, message_factory


def file_descriptor() -> Any:
    """The ``FileDescriptorProto`` of the minimal messages (proto2, package ``waymo.open_dataset``)."""
    descriptor_pb2, _, _ = _import_protobuf()
    fdp = descriptor_pb2.FileDescriptorProto(name="editfollower/waymo_minimal.proto", package=PACKAGE, syntax="proto2")
    field_type = descriptor_pb2.FieldDescriptorProto
    by_name: dict[str, Any] = {}
    for name, fields, enums in MESSAGES:
        outer, _, inner = name.rpartition(".")
        message = (by_name[outer].nested_type if outer else fdp.message_type).add(name=inner)
        by_name[name] = message
        for field_name, number, type_name, label, ref in fields:
            field = message.field.add(
                name=field_name,
                number=number,
                type=getattr(field_type, f"TYPE_{type_name}"),
                label=getattr(field_type, f"LABEL_{label.upper()}"),
            )
            if ref:
                field.type_name = f".{PACKAGE}.{ref}"
        for enum_name, values in enums:
            enum = message.enum_type.add(name=enum_name)
            for value_name, number in values:
                enum.value.add(name=value_name, number=number)
    return fdp


@functools.cache
def messages() -> SimpleNamespace:
    """The message classes: ``Frame``, ``Context``, ``Transform``, ``Label``, ``Scenario``, ``Track``, ``ObjectState``.

    Raises:
        MissingDependencyError: protobuf is not installed.
    """
    _, descriptor_pool, message_factory = _import_protobuf()
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor())

    def message_class(name: str) -> type:
        descriptor = pool.FindMessageTypeByName(f"{PACKAGE}.{name}")
        if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.22
            return message_factory.GetMessageClass(descriptor)
        return message_factory.MessageFactory(pool).GetPrototype(descriptor)  # pragma: no cover

    names = ("Frame", "Context", "Transform", "Label", "Scenario", "Track", "ObjectState")
    return SimpleNamespace(**{name: message_class(name) for name in names})


def parse(message_name: str, data: bytes, path: str | Path, index: int, hint: str = "") -> Any:
    """Parse record ``index`` of ``path`` as ``message_name``; a malformed record is a :class:`DataError`.

    Args:
        hint: appended to the error message (for example which other source the file may belong to).
    """
    message = getattr(messages(), message_name)()
    from google.protobuf.message import DecodeError

    try:
        message.ParseFromString(data)
    except DecodeError as error:
        raise DataError(
            f"record {index} is not a valid {message_name} protobuf message ({error}){hint}", path
        ) from None
    except MemoryError:  # millions of empty sub-messages: two bytes each in the file, far more once parsed
        raise DataError(
            f"record {index} ({len(data)} bytes) needs more memory to parse than is available: a {message_name} of "
            "that many messages is a crafted file",
            path,
        ) from None
    return message
