"""The Go2 wire types: names, extensibility, octet kinds, and agreement with the IDL files."""

import dataclasses
import re
import typing
from pathlib import Path

import cyclonedds.idl.types as idl_types
import pytest
from cyclonedds.idl import IdlStruct

import masq_deploy.drivers.go2 as go2_pkg
from masq_deploy.drivers.go2 import msgs

IDL_DIR = Path(go2_pkg.__file__).parent / "idl"
IDL_OF_PRIMITIVE = {
    "byte": "octet",
    "int16": "short",
    "uint16": "unsigned short",
    "int32": "long",
    "uint32": "unsigned long",
    "int64": "long long",
    "float32": "float",
}
ALL_TYPES = msgs.GO_TYPES + msgs.API_TYPES


def parse_idl(text: str) -> list[tuple[str, str, list[tuple[str, str, int | None]]]]:
    """Structs in declaration order as (module path, name, [(type, member, array length or None)])."""
    text = re.sub(r"//[^\n]*", "", text)
    modules = re.findall(r"module\s+(\w+)\s*\{", text)
    structs = []
    for name, body in re.findall(r"struct\s+(\w+)\s*\{(.*?)\};", text, flags=re.S):
        members = []
        for decl in (d.strip() for d in body.split(";")):
            if not decl:
                continue
            m = re.fullmatch(r"(.+?)\s+(\w+)\s*(?:\[(\d+)\])?", decl, flags=re.S)
            assert m, f"cannot parse member {decl!r} of {name}"
            members.append((" ".join(m.group(1).split()), m.group(2), int(m.group(3)) if m.group(3) else None))
        structs.append(("::".join(modules), name, members))
    return structs


def expected_idl_member(hint: typing.Any) -> tuple[str, int | None]:
    """The IDL spelling of a Python field type, and its array length."""
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        return hint.__idl_typename__, None
    if hint is bool:
        return "boolean", None
    if hint is str:
        return "string", None
    holder = typing.get_args(hint)[1]
    if isinstance(holder, idl_types.array):
        element, _ = expected_idl_member(holder.subtype)
        return element, holder.length
    if isinstance(holder, idl_types.sequence):
        element, _ = expected_idl_member(holder.subtype)
        return f"sequence<{element}>", None
    return IDL_OF_PRIMITIVE[holder], None


@pytest.mark.parametrize(
    ("idl_file", "types", "module"),
    [
        ("unitree_go.idl", msgs.GO_TYPES, "unitree_go::msg::dds_"),
        ("unitree_api.idl", msgs.API_TYPES, "unitree_api::msg::dds_"),
    ],
)
def test_idl_declares_the_same_structs_fields_and_types_in_the_same_order(idl_file, types, module):
    structs = parse_idl((IDL_DIR / idl_file).read_text())
    assert [name for _, name, _ in structs] == [t.__name__ for t in types]
    for (modules, name, members), cls in zip(structs, types, strict=True):
        assert modules == module
        assert cls.__idl_typename__ == f"{module}::{name}"
        hints = typing.get_type_hints(cls, include_extras=True)
        expected = []
        for f in dataclasses.fields(cls):
            idl_type, length = expected_idl_member(hints[f.name])
            expected.append((idl_type, f.name, length))
        assert members == expected, name


def test_every_idl_struct_is_final():
    for idl_file in ("unitree_go.idl", "unitree_api.idl"):
        text = re.sub(r"//[^\n]*", "", (IDL_DIR / idl_file).read_text())
        n_structs = len(re.findall(r"\bstruct\s+\w+\s*\{", text))
        assert len(re.findall(r"@final\s+struct\s+\w+\s*\{", text)) == n_structs > 0


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
def test_type_objects_use_byte_never_uint8_and_are_final(cls):
    # Type identifier discriminators in the XTypes objects: TK_BYTE is 0x02, TK_UINT8 is 0x0D.
    mapping = repr(cls.__idl__.get_type_mapping())
    kinds = {int(k) for k in re.findall(r"TypeIdentifier\[Union\]\((\d+),", mapping)}
    assert 0x0D not in kinds
    assert "IS_APPENDABLE=True" not in mapping
    assert "IS_MUTABLE=True" not in mapping
    assert "IS_FINAL=True" in mapping


def test_octet_fields_map_to_the_byte_kind():
    mapping = repr(msgs.LowCmd_.__idl__.get_type_mapping())
    kinds = {int(k) for k in re.findall(r"TypeIdentifier\[Union\]\((\d+),", mapping)}
    assert 0x02 in kinds


def test_nested_types_carry_the_robots_type_names():
    assert msgs.MotorCmd_.__idl_typename__ == "unitree_go::msg::dds_::MotorCmd_"
    assert msgs.SportModeState_.__idl_typename__ == "unitree_go::msg::dds_::SportModeState_"
    assert msgs.RequestHeader_.__idl_typename__ == "unitree_api::msg::dds_::RequestHeader_"
    assert msgs.ResponseHeader_.__idl_typename__ == "unitree_api::msg::dds_::ResponseHeader_"
    hints = typing.get_type_hints(msgs.Response_, include_extras=True)
    assert hints["header"] is msgs.ResponseHeader_
    assert typing.get_type_hints(msgs.ResponseHeader_)["identity"] is msgs.RequestIdentity_


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
def test_default_sample_round_trips_through_the_generic_serializer(cls):
    sample = cls()
    data = sample.serialize()
    assert data[:4] == b"\x00\x01\x00\x00"
    assert cls.deserialize(data) == sample


def test_serialized_sizes_of_the_low_level_messages():
    assert len(msgs.LowCmd_().serialize()) == 812
    assert len(msgs.LowState_().serialize()) == 1180
    assert len(msgs.LowCmd_().motor_cmd) == 20
    assert len(msgs.LowState_().motor_state) == 20
    assert len(msgs.SportModeState_().path_point) == 10


def test_request_round_trip_keeps_strings_and_binary():
    req = msgs.Request_(
        header=msgs.RequestHeader_(
            identity=msgs.RequestIdentity_(id=-(2**40), api_id=1002),
            lease=msgs.RequestLease_(id=7),
            policy=msgs.RequestPolicy_(priority=-3, noreply=True),
        ),
        parameter='{"name": "ai"}',
        binary=[0, 255, 17],
    )
    back = msgs.Request_.deserialize(req.serialize())
    assert back == req
    resp = msgs.Response_(
        header=msgs.ResponseHeader_(identity=msgs.RequestIdentity_(id=5, api_id=1001), status=msgs.ResponseStatus_(-1)),
        data='{"name": ""}',
    )
    assert msgs.Response_.deserialize(resp.serialize()) == resp
