"""The CRC the Go2 requires on every LowCmd (and sends on every LowState), in numpy.

Algorithm (Unitree's ``crc32_core``): CRC-32 with init 0xFFFFFFFF, polynomial 0x04C11DB7, no reflection and
no final xor, fed one little-endian uint32 word at a time, most significant bit first. That is CRC-32/MPEG-2
over the message with each 4-byte group byte-reversed. It runs over the natural-alignment C struct (not the
CDR bytes), over every word except the last, which is the ``crc`` field itself.

A byte-at-a-time table loop in Python costs ~100 us per LowState; too slow for a 500 Hz loop. Because the CRC
is linear over GF(2), the register after ``n`` words is::

    crc = G^n(init) ^ G^n(w_0) ^ G^(n-1)(w_1) ^ ... ^ G^1(w_(n-1))

where ``G`` advances the register by 32 zero bits. ``G^k`` of a word is the xor of ``G^k`` of its four bytes,
so one table of shape (n, 4, 256) per message length turns the whole CRC into one gather and one xor
reduction: a few microseconds regardless of length. The tables cost 4 KiB per word of message (0.8 MiB for
LowCmd, 1.2 MiB for LowState) and a few milliseconds to build, once per length.
"""

from __future__ import annotations

import functools

import numpy as np

POLY = 0x04C11DB7
"""CRC-32 generator polynomial (MSB-first form)."""
INIT = 0xFFFFFFFF
"""Initial register value."""

LOWCMD_WORDS = 202
"""Words the LowCmd CRC covers: the 812-byte C struct is 203 words, the last of which is the CRC."""
LOWSTATE_WORDS = 294
"""Words the LowState CRC covers: the 1180-byte C struct is 295 words, the last of which is the CRC."""


def _advance32(x: np.ndarray) -> np.ndarray:
    """Apply ``G`` (32 zero-bit steps of the register) elementwise.

    Args:
        x: uint32 array of register values.

    Returns:
        A new uint32 array of the same shape.
    """
    x = x.astype(np.uint32, copy=True)
    poly = np.uint32(POLY)
    for _ in range(32):
        top = x >> np.uint32(31)
        x = (x << np.uint32(1)) ^ (top * poly)
    return x


@functools.lru_cache(maxsize=1)
def _g1_table() -> np.ndarray:
    """``G`` of every byte value at every byte position of a word, shape (4, 256) uint32."""
    b = np.arange(256, dtype=np.uint32)
    return _advance32(np.stack([b << np.uint32(8 * j) for j in range(4)]))


def _apply(table: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply the linear map whose byte tables are ``table`` (4, 256) to the uint32 array ``x``."""
    m = np.uint32(0xFF)
    return (
        table[0][x & m]
        ^ table[1][(x >> np.uint32(8)) & m]
        ^ table[2][(x >> np.uint32(16)) & m]
        ^ table[3][(x >> np.uint32(24)) & m]
    )


@functools.lru_cache(maxsize=8)
def _position_tables(n_words: int) -> tuple[np.ndarray, int]:
    """Per-position byte tables for messages of ``n_words`` words.

    Args:
        n_words: Message length in uint32 words (>= 1).

    Returns:
        ``(table, seed)``: ``table`` is flat uint32 of length ``n_words * 1024`` where entry
        ``1024 * i + 256 * j + b`` is ``G^(n_words - i)`` of byte value ``b`` at byte ``j`` (LSB first) of
        word ``i``; ``seed`` is ``G^n_words(INIT)``.
    """
    g1 = _g1_table()
    powers = np.empty((n_words, 4, 256), dtype=np.uint32)
    powers[0] = g1
    for k in range(1, n_words):
        powers[k] = _apply(g1, powers[k - 1])
    # Word i is advanced n - i times, so position i takes power n - i (index n - i - 1).
    table = np.ascontiguousarray(powers[::-1]).reshape(-1)
    seed = np.array([INIT], dtype=np.uint32)
    for _ in range(n_words):
        seed = _advance32(seed)
    table.flags.writeable = False
    return table, int(seed[0])


class WordCrc:
    """The CRC of fixed-length word messages, with its own scratch arrays (no allocation per call).

    One instance is not thread-safe; give each thread (each frame buffer) its own. The tables are shared.

    Args:
        n_words: Number of uint32 words each call covers.
    """

    def __init__(self, n_words: int) -> None:
        if n_words < 1:
            raise ValueError(f"n_words must be >= 1, got {n_words}")
        self.n_words = n_words
        """Words covered per call."""
        self._table, self._seed = _position_tables(n_words)
        self._base = np.arange(4 * n_words, dtype=np.intp) * 256
        self._idx = np.empty(4 * n_words, dtype=np.intp)
        self._vals = np.empty(4 * n_words, dtype=np.uint32)

    def of_bytes(self, data: np.ndarray) -> int:
        """CRC of ``4 * n_words`` bytes holding little-endian words.

        Args:
            data: uint8 array of exactly ``4 * n_words`` bytes (a view into the message is fine).

        Returns:
            The CRC, 0 <= crc < 2**32.
        """
        np.add(self._base, data, out=self._idx)
        np.take(self._table, self._idx, out=self._vals)
        return int(np.bitwise_xor.reduce(self._vals)) ^ self._seed


def _crc_of_bytes(data: np.ndarray) -> int:
    """CRC of a uint8 array of little-endian words (length a multiple of 4), allocating its temporaries."""
    n_words = data.size // 4
    if n_words == 0:
        return INIT
    table, seed = _position_tables(n_words)
    idx = np.arange(4 * n_words, dtype=np.intp) * 256
    idx += data
    return int(np.bitwise_xor.reduce(table[idx])) ^ seed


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
