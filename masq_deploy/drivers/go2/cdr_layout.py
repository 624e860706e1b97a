"""The byte layouts of the Go2's fixed-size wire types, derived from :mod:`~masq_deploy.drivers.go2.msgs`.

Each type has two layouts. The C layout (``*_C_DTYPE``) is the little-endian C struct with natural alignment: the
CRC runs over its words, and every per-motor field has a uniform stride in it. The serialized sample
(``*_CDR_DTYPE``, what ``msg.serialize()`` returns and what a DataWriter puts on the wire) is the 4-byte
encapsulation header ``00 01 00 00`` (plain CDR, little-endian) followed by the CDR payload. CDR aligns each
primitive to its own size but, unlike C, does not pad a nested struct to its alignment, so the first motor's
``mode`` byte sits in what is padding in C and every later field is 4 bytes earlier than in the C struct.
:class:`FrameLayout` holds both and the plan of slice copies between them. Only plain CDR (XCDR1) is used: it is
what cyclonedds-python and the robot's CycloneDDS 0.10.x write for these final types.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any

import cyclonedds.idl.types as idl_types
import numpy as np
from cyclonedds.idl import IdlStruct

from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_, SportModeState_

ENCAPSULATION_SIZE = 4
"""Bytes of the RTPS encapsulation header in front of every serialized sample."""
CDR_LE = 0x01  # second header byte of plain little-endian CDR; the first is 0x00
XCDR2_LE = 0x07  # second header byte of little-endian XCDR2 for final types

_PRIMITIVES = {
    "byte": "u1",
    "uint8": "u1",
    "int8": "i1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "float32": "<f4",
}
# 8-byte primitives are left out on purpose: their CDR alignment depends on the stream's maximum alignment,
# and the fixed-layout types have none.



@dataclass(frozen=True)
class _Leaf:
    """One primitive field (or primitive array) at its offsets in both layouts."""

    path: str
    dtype: np.dtype
    count: int
    c_offset: int
    cdr_offset: int

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize * self.count


def _kind(hint: Any) -> tuple[str, Any, int]:
    """Classify a field's type hint as ``("prim", numpy code, n)`` or ``("struct", class, n)``.

    ``n`` is 0 for a scalar, else the array length.
    """
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        return "struct", hint, 0
    args = typing.get_args(hint)
    if len(args) == 2 and isinstance(args[1], str) and args[1] in _PRIMITIVES:
        return "prim", _PRIMITIVES[args[1]], 0
    if len(args) == 2 and isinstance(args[1], idl_types.array):
        sub = _kind(args[1].subtype)
        if sub[2] != 0:
            raise TypeError(f"nested arrays are not supported: {hint}")
        return sub[0], sub[1], args[1].length
    raise TypeError(f"type {hint} has no fixed-size layout (only octet/integer/float32 scalars, arrays, structs)")


def idl_fields(cls: type[IdlStruct]) -> list[tuple[str, tuple[str, Any, int]]]:
    """Each field of ``cls`` with its classification (see :func:`_kind`), in declaration order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    return [(f.name, _kind(hints[f.name])) for f in dataclasses.fields(cls)]


def _c_dtype(cls: type[IdlStruct]) -> np.dtype:
    """Little-endian C struct layout of ``cls`` with natural alignment and trailing padding."""
    spec = []
    for name, (kind, sub, n) in idl_fields(cls):
        base = _c_dtype(sub) if kind == "struct" else np.dtype(sub)
        spec.append((name, base, (n,)) if n else (name, base))
    return np.dtype(spec, align=True)


def _leaves(cls: type[IdlStruct], c_dtype: np.dtype, c_base: int, cdr_pos: int, prefix: str) -> tuple[list, int]:
    """Walk ``cls`` in declaration order, returning its leaves and the CDR position after it."""
    out = []
    for name, (kind, sub, n) in idl_fields(cls):
        c_off = c_base + c_dtype.fields[name][1]
        if kind == "struct":
            sub_dtype = c_dtype.fields[name][0].base
            for k in range(max(n, 1)):
                path = f"{prefix}{name}[{k}]." if n else f"{prefix}{name}."
                sub_leaves, cdr_pos = _leaves(sub, sub_dtype, c_off + k * sub_dtype.itemsize, cdr_pos, path)
                out.extend(sub_leaves)
        else:
            dt = np.dtype(sub)
            cdr_pos += -cdr_pos % dt.itemsize
            out.append(_Leaf(prefix + name, dt, max(n, 1), c_off, cdr_pos))
            cdr_pos += dt.itemsize * max(n, 1)
    return out, cdr_pos


class FrameLayout:
    """Both byte layouts of one fixed-size wire type and the copy plan between them.

    Args:
        name: Human name used in error messages, e.g. ``"LowState"``.
        idl_type: The IdlStruct class from :mod:`~masq_deploy.drivers.go2.msgs`.
    """

    def __init__(self, name: str, idl_type: type[IdlStruct]) -> None:
        self.name = name
        """Name used in error messages."""
        self.idl_type = idl_type
        """The generic wire type."""
        self.c_dtype = _c_dtype(idl_type)
        """Natural-alignment little-endian C struct; the CRC runs over its uint32 words."""
        leaves, payload_end = _leaves(idl_type, self.c_dtype, 0, 0, "")
        self.leaves: tuple[_Leaf, ...] = tuple(leaves)
        """Every primitive field with its C offset and CDR payload offset."""
        payload = payload_end + (-payload_end % 4)
        self.frame_size = ENCAPSULATION_SIZE + payload
        """Bytes of a serialized sample, encapsulation header included."""
        self.cdr_dtype = np.dtype(
            {
                "names": ["encapsulation"] + [leaf.path for leaf in leaves],
                "formats": [("u1", (4,))]
                + [(leaf.dtype, (leaf.count,)) if leaf.count > 1 else leaf.dtype for leaf in leaves],
                "offsets": [0] + [ENCAPSULATION_SIZE + leaf.cdr_offset for leaf in leaves],
                "itemsize": self.frame_size,
            }
        )
        """The serialized sample (header first) with one flat field per primitive, named by path."""
        if self.c_dtype.itemsize % 4:
            raise TypeError(f"{name}: C struct size {self.c_dtype.itemsize} is not a whole number of words")

        # Merge leaves into runs where the gap since the previous leaf is the same in both layouts: the pad
        # bytes in between are then copied too, and the mask below clears them on the C side.
        runs: list[list[int]] = []
        for leaf in leaves:
            if runs:
                c0, d0, n = runs[-1]
                if leaf.c_offset - (c0 + n) == leaf.cdr_offset - (d0 + n) >= 0:
                    runs[-1][2] = leaf.c_offset + leaf.nbytes - c0
                    continue
            runs.append([leaf.c_offset, leaf.cdr_offset, leaf.nbytes])
        self.runs: tuple[tuple[int, int, int], ...] = tuple((c0, ENCAPSULATION_SIZE + d0, n) for c0, d0, n in runs)
        """Copy plan: ``(c_offset, frame_offset, length)`` byte runs."""

        mask = np.zeros(self.c_dtype.itemsize, dtype=np.uint8)
        for leaf in leaves:
            mask[leaf.c_offset : leaf.c_offset + leaf.nbytes] = 0xFF
        self.pad_mask = mask.view("<u4")
        """uint32 words with every C padding byte zero: the robot's CRC assumes zeroed padding."""
        self.pad_mask.flags.writeable = False

        names = self.c_dtype.names
        self.has_crc = names[-1] == "crc" and self.c_dtype.fields["crc"][1] == self.c_dtype.itemsize - 4
        """Whether the last C word is a CRC over all the words before it."""


LOWCMD_LAYOUT = FrameLayout("LowCmd", LowCmd_)
LOWSTATE_LAYOUT = FrameLayout("LowState", LowState_)
SPORTMODESTATE_LAYOUT = FrameLayout("SportModeState", SportModeState_)

LOWCMD_C_DTYPE: np.dtype = LOWCMD_LAYOUT.c_dtype
"""LowCmd as the 812-byte little-endian C struct the CRC covers."""
LOWSTATE_C_DTYPE: np.dtype = LOWSTATE_LAYOUT.c_dtype
"""LowState as the 1180-byte little-endian C struct the CRC covers."""
SPORTMODESTATE_C_DTYPE: np.dtype = SPORTMODESTATE_LAYOUT.c_dtype
"""SportModeState as a little-endian C struct."""
LOWCMD_CDR_DTYPE: np.dtype = LOWCMD_LAYOUT.cdr_dtype
"""A serialized LowCmd sample (812 bytes: header, then CDR), flat fields named like ``"motor_cmd[3].q"``."""
LOWSTATE_CDR_DTYPE: np.dtype = LOWSTATE_LAYOUT.cdr_dtype
"""A serialized LowState sample (1180 bytes: header, then CDR), flat fields named like ``"motor_state[0].q"``."""
SPORTMODESTATE_CDR_DTYPE: np.dtype = SPORTMODESTATE_LAYOUT.cdr_dtype
"""A serialized SportModeState sample (header, then CDR)."""
