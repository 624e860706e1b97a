"""The CRC the Go2 requires on every LowCmd (and sends on every LowState), through zlib.

Algorithm (Unitree's ``crc32_core``): CRC-32 with init 0xFFFFFFFF, polynomial 0x04C11DB7, no reflection and
no final xor, fed one little-endian uint32 word at a time, most significant bit first. That is CRC-32/MPEG-2
over the message with each 4-byte group byte-reversed. It runs over the natural-alignment C struct (not the
CDR bytes), over every word except the last, which is the ``crc`` field itself.

A table loop in Python costs ~100 us per LowState; too slow for a 500 Hz loop. zlib's ``crc32`` runs the same
polynomial in C, but reflected: it takes each byte least significant bit first and keeps its register
bit-reversed. So the message goes in with every byte's bits reversed (``bytes.translate``), the register starts
at all ones (zlib's ``value=0``, which it inverts), and zlib's result is inverted back (it xors all ones on the way
out) and bit-reversed. With the words' byte reversal that is four C calls, a few microseconds for either message.

Where the compiled wire codec was built (:mod:`~masq_deploy.drivers.go2.compiled`), it computes the same CRC in one
call, a word at a time through four tables; what is here is then the reference it is tested against.
"""

from __future__ import annotations

import zlib

import numpy as np

from masq_deploy.drivers.go2 import compiled

POLY = 0x04C11DB7
"""CRC-32 generator polynomial (MSB-first form)."""
INIT = 0xFFFFFFFF
"""Initial register value."""

LOWCMD_WORDS = 202
"""Words the LowCmd CRC covers: the 812-byte C struct is 203 words, the last of which is the CRC."""
LOWSTATE_WORDS = 294
"""Words the LowState CRC covers: the 1180-byte C struct is 295 words, the last of which is the CRC."""

#: Every byte value with its bits in reverse order.
_REVERSED_BITS = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def _finish(zlib_crc: int) -> int:
    """The MSB-first register from zlib's reflected result: undo its final inversion, reverse the 32 bits."""
    return int.from_bytes((zlib_crc ^ 0xFFFFFFFF).to_bytes(4, "little").translate(_REVERSED_BITS), "big")


def _crc_of_big_endian_words(data: bytes) -> int:
    """CRC of words given most significant byte first (each word's bytes as the register takes them)."""
    return _finish(zlib.crc32(data.translate(_REVERSED_BITS), 0))


class WordCrc:
    """The CRC of fixed-length word messages, with its own scratch array (no allocation but the bytes zlib reads).

    One instance is not thread-safe; give each thread (each frame buffer) its own. It computes through the compiled
    codec where that was loaded when the instance was made, through zlib otherwise.

    Args:
        n_words: Number of uint32 words each call covers.
    """

    def __init__(self, n_words: int) -> None:
        if n_words < 1:
            raise ValueError(f"n_words must be >= 1, got {n_words}")
        self.n_words = n_words
        """Words covered per call."""
        self._big_endian = np.empty(n_words, dtype=">u4")
        self._wire = compiled.WIRE

    def of_bytes(self, data: np.ndarray) -> int:
        """CRC of ``4 * n_words`` bytes holding little-endian words.

        Args:
            data: uint8 array of exactly ``4 * n_words`` bytes (a view into the message is fine).

        Returns:
            The CRC, 0 <= crc < 2**32.
        """
        if self._wire is not None:
            if data.size != 4 * self.n_words:
                raise ValueError(f"expected {4 * self.n_words} bytes, got {data.size}")
            return self._wire.crc(data)
        # The copy into a big-endian array reverses each word's bytes on the way.
        np.copyto(self._big_endian, data.view("<u4"))
        return _crc_of_big_endian_words(self._big_endian.tobytes())


def _crc_of_bytes(data: np.ndarray) -> int:
    """CRC of a uint8 array of little-endian words (length a multiple of 4)."""
    if data.size == 0:
        return INIT
    if compiled.WIRE is not None:
        return compiled.WIRE.crc(np.ascontiguousarray(data))
    return _crc_of_big_endian_words(np.ascontiguousarray(data).view("<u4").astype(">u4").tobytes())


def crc32_words(words: np.ndarray) -> int:
    """Go2 CRC of a sequence of uint32 words, each fed most significant bit first.

    Thread-safe; allocates a few small temporaries per call.

    Args:
        words: 1-D array of uint32 words (values, not bytes), shape (n,). Pass every word the CRC covers,
            i.e. the message without its trailing crc word.

    Returns:
        The CRC, 0 <= crc < 2**32. The CRC of an empty array is the init value 0xFFFFFFFF.
    """
    w = np.ascontiguousarray(words, dtype="<u4").reshape(-1)
    return _crc_of_bytes(w.view(np.uint8))


def _struct_bytes(c_struct: bytes | bytearray | memoryview | np.ndarray, n_bytes: int, what: str) -> np.ndarray:
    """The message as uint8 without its trailing crc word, after checking its size."""
    if isinstance(c_struct, np.ndarray):
        data = np.ascontiguousarray(c_struct).reshape(-1).view(np.uint8)
    else:
        data = np.frombuffer(c_struct, dtype=np.uint8)
    if data.size != n_bytes:
        raise ValueError(f"{what} C struct: expected {n_bytes} bytes, got {data.size}")
    return data[: n_bytes - 4]


def lowcmd_crc(c_struct: bytes | bytearray | memoryview | np.ndarray) -> int:
    """CRC of a LowCmd given as its 812-byte little-endian C struct (the crc field's content is ignored).

    Args:
        c_struct: The 812 bytes of ``LOWCMD_C_DTYPE`` (bytes-like, or a numpy array over them).

    Returns:
        The value the robot expects in ``crc``.

    Raises:
        ValueError: ``c_struct`` is not 812 bytes long.
    """
    return _crc_of_bytes(_struct_bytes(c_struct, 4 * (LOWCMD_WORDS + 1), "LowCmd"))


def lowstate_crc(c_struct: bytes | bytearray | memoryview | np.ndarray) -> int:
    """CRC of a LowState given as its 1180-byte little-endian C struct (the crc field's content is ignored).

    Args:
        c_struct: The 1180 bytes of ``LOWSTATE_C_DTYPE`` (bytes-like, or a numpy array over them).

    Returns:
        The value a correct sender puts in ``crc``.

    Raises:
        ValueError: ``c_struct`` is not 1180 bytes long.
    """
    return _crc_of_bytes(_struct_bytes(c_struct, 4 * (LOWSTATE_WORDS + 1), "LowState"))
