"""Property tests (hypothesis): gain-table loading never crashes and never yields a table
whose lookups are not finite.

Any damage to a table file - bit flips anywhere (zip headers, npy headers, the metadata
JSON, the columns), truncation, inserted or deleted bytes, random files - either raises
`GainTableError` (a ValueError naming the problem) or loads a table identical to the
original (a flip in a byte the format does not use). Edited metadata in an otherwise
valid file is refused or gives finite lookups.
"""
from __future__ import annotations

import io
import json
import math
from importlib import resources

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gains.table import COLUMNS, GainTable, GainTableError

RAW = resources.files("gains").joinpath("data/default.bfg").read_bytes()
ORIGINAL = GainTable.loads(RAW)
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _load_or_refuse(raw: bytes):
    try:
        return GainTable.loads(raw, "fuzzed")
    except GainTableError as exc:
        assert str(exc), "a refusal must say why"
        return None


def _same_as_original(t: GainTable) -> None:
    assert np.array_equal(t.data, ORIGINAL.data)
    assert t.period_s == ORIGINAL.period_s and t.N == ORIGINAL.N


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, len(RAW) - 1), st.integers(0, 7)), min_size=1, max_size=4))
def test_bit_flips_anywhere_are_refused_or_harmless(flips):
    raw = bytearray(RAW)
    for pos, bit in flips:
        raw[pos] ^= 1 << bit
    t = _load_or_refuse(bytes(raw))
    if t is not None:
        _same_as_original(t)


@SETTINGS
@given(st.integers(0, len(RAW) - 1))
def test_truncation_is_refused(cut):
    assert _load_or_refuse(RAW[:cut]) is None


@SETTINGS
@given(st.integers(0, len(RAW)), st.binary(min_size=1, max_size=16), st.booleans())
def test_inserted_or_deleted_bytes_are_refused_or_harmless(pos, junk, delete):
    raw = RAW[:pos] + RAW[pos + len(junk):] if delete else RAW[:pos] + junk + RAW[pos:]
    t = _load_or_refuse(raw)
    if t is not None:
        _same_as_original(t)


@SETTINGS
@given(st.binary(max_size=4096))
def test_random_bytes_are_refused(raw):
    assert _load_or_refuse(raw) is None


def _with_meta(meta: dict) -> bytes:
    with np.load(io.BytesIO(RAW)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.pop("meta")
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    return buf.getvalue()


_values = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.lists(st.integers(), max_size=3))


@SETTINGS
@given(st.sampled_from(["period_s", "grid", "version", "format", "sha256", "params", "orbit",
                        "floquet"]), _values)
def test_edited_metadata_is_refused_or_gives_finite_lookups(key, value):
    meta = dict(ORIGINAL.meta)
    meta[key] = value
    try:
        raw = _with_meta(meta)
    except ValueError:                # json cannot write it (e.g. NaN is written; fine)
        return
    t = _load_or_refuse(raw)
    if t is not None:
        assert math.isfinite(t.period_s) and t.period_s > 0
        for theta in (0.0, 1.0, 3.1, 6.28, -2.0, 1e6):
            assert np.all(np.isfinite(t.lookup(theta)))


def test_edited_period_is_refused():
    meta = dict(ORIGINAL.meta)
    meta["period_s"] = ORIGINAL.period_s * 1.05
    assert _load_or_refuse(_with_meta(meta)) is None


def test_the_unedited_rezip_loads():
    """The helper itself is sound: re-zipping the unchanged metadata gives the table."""
    t = _load_or_refuse(_with_meta(dict(ORIGINAL.meta)))
    assert t is not None
    _same_as_original(t)
    assert set(COLUMNS) <= set(t.columns())
