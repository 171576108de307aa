from ksbcore import flags


def test_bits_are_distinct_powers_of_two():
    bits = [bit for bit, _ in flags.FLAG_BITS.values()]
    assert len(set(bits)) == len(bits)
    assert all(bit > 0 and bit & (bit - 1) == 0 for bit in bits)


def test_describe_and_explain():
    assert flags.describe(0) == [] and flags.explain(0) == "good"
    value = flags.EDGE | flags.PSF_INVALID
    assert flags.describe(value) == ["EDGE", "PSF_INVALID"]
    assert "stamp runs off" in flags.explain(value)
