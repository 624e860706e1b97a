"""The Go2 CRC against independent bitwise implementations."""

import numpy as np
import pytest

from masq_deploy.drivers.go2.crc import (
    INIT,
    LOWCMD_WORDS,
    LOWSTATE_WORDS,
    WordCrc,
    crc32_words,
    lowcmd_crc,
    lowstate_crc,
)

pytestmark = pytest.mark.usefixtures("codec")


def bitwise_go2_crc(words: list[int]) -> int:
    """Unitree's formulation: shift the register, xor the polynomial on carry, xor it again per data bit."""
    crc = 0xFFFFFFFF
    for word in words:
        for bit in range(31, -1, -1):
            carry = crc & 0x80000000
            crc = (crc << 1) & 0xFFFFFFFF
            if carry:
                crc ^= 0x04C11DB7
            if (word >> bit) & 1:
                crc ^= 0x04C11DB7
    return crc


def bitwise_mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 one bit at a time: MSB first, init all ones, no reflection, no final xor."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
    return crc


def test_mpeg2_reference_matches_the_published_check_value():
    assert bitwise_mpeg2(b"123456789") == 0x0376E6E7


@pytest.mark.parametrize("n_words", [1, 2, 3, 7, 64])
def test_crc32_words_matches_bitwise(n_words):
    rng = np.random.default_rng(n_words)
    words = rng.integers(0, 2**32, n_words, dtype=np.uint32)
    assert crc32_words(words) == bitwise_go2_crc(words.tolist())


@pytest.mark.parametrize("n_words", [1, 5, LOWCMD_WORDS])
def test_crc32_words_is_mpeg2_over_byte_reversed_words(n_words):
    rng = np.random.default_rng(100 + n_words)
    words = rng.integers(0, 2**32, n_words, dtype=np.uint32)
    assert crc32_words(words) == bitwise_mpeg2(words.astype(">u4").tobytes())


def test_edge_words():
    assert crc32_words(np.zeros(0, dtype=np.uint32)) == INIT
    for words in ([0], [0xFFFFFFFF], [0x80000000, 1], [0xFFFFFFFF] * 9):
        assert crc32_words(np.array(words, dtype=np.uint32)) == bitwise_go2_crc(words)


def test_crc32_words_accepts_views_and_lists():
    rng = np.random.default_rng(7)
    words = rng.integers(0, 2**32, 40, dtype=np.uint32)
    expected = bitwise_go2_crc(words[::2].tolist())
    assert crc32_words(words[::2]) == expected
    assert crc32_words(words[::2].tolist()) == expected


def _c_struct(n_bytes: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, n_bytes, dtype=np.uint8)


@pytest.mark.parametrize(
    ("fn", "n_bytes", "n_words"),
    [(lowcmd_crc, 812, LOWCMD_WORDS), (lowstate_crc, 1180, LOWSTATE_WORDS)],
)
def test_message_crc_covers_every_word_but_the_last(fn, n_bytes, n_words):
    assert 4 * (n_words + 1) == n_bytes
    data = _c_struct(n_bytes, n_bytes)
    expected = bitwise_go2_crc(data.view("<u4")[:-1].tolist())
    assert fn(data) == expected
    assert fn(data.tobytes()) == expected
    assert fn(memoryview(bytearray(data.tobytes()))) == expected

    changed_crc_word = data.copy()
    changed_crc_word[-4:] ^= 0xA5
    assert fn(changed_crc_word) == expected

    changed_payload = data.copy()
    changed_payload[n_bytes // 2] ^= 0x01
    assert fn(changed_payload) != expected


@pytest.mark.parametrize(("fn", "name"), [(lowcmd_crc, "LowCmd"), (lowstate_crc, "LowState")])
def test_message_crc_rejects_a_wrong_size(fn, name):
    with pytest.raises(ValueError, match=rf"{name} C struct: expected \d+ bytes, got 808"):
        fn(bytes(808))


def test_word_crc_is_reusable_and_matches():
    rng = np.random.default_rng(3)
    engine = WordCrc(LOWSTATE_WORDS)
    for _ in range(3):
        data = rng.integers(0, 256, 4 * LOWSTATE_WORDS, dtype=np.uint8)
        assert engine.of_bytes(data) == bitwise_go2_crc(data.view("<u4").tolist())
    with pytest.raises(ValueError, match="n_words"):
        WordCrc(0)
