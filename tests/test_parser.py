"""Property tests of the TIERS line parser and the .uwblog reader (hypothesis).

No input raises; every valid line parses to the right sample; the counters always add up.
"""

from __future__ import annotations

import io
from pathlib import Path

from hypothesis import example, given, settings
from hypothesis import strategies as st

from uwbposed.sources.tiers import TiersFormat
from uwbposed.types import RangeSample
from uwbposed.uwblog import MAGIC, Uwblog, UwblogError, _read_header

node = st.integers(min_value=0, max_value=999_999_999)
distance = st.integers(min_value=-99_999, max_value=99_999).map(lambda c: c / 100)  # the firmware's %.2f


@given(st.text(max_size=200))
@example("3;2;1.55;1.55;0.00;0.00")
@example("3;3;1.55;1.55;0.00;0.00")
@example("3;2;nan;nan;0.00;0.00")
@example("3;2;1e5;1.0;;")
@example(";;;;;")
@example("-" * 50)
@example("\x00\udcff\n")
def test_no_input_raises_and_counters_add_up(text: str) -> None:
    fmt = TiersFormat()
    result = fmt.parse(0.0, text)
    assert result is None or isinstance(result, RangeSample)
    assert fmt.lines == 1
    assert fmt.samples + sum(fmt.skipped.values()) == 1
    if result is not None:
        assert result.a < result.b
        assert fmt.config.min_m <= result.metres <= fmt.config.max_m


@given(st.binary(max_size=200))
def test_no_bytes_raise_once_decoded_like_the_port(raw: bytes) -> None:
    from uwbposed.uwblog import decode_line

    fmt = TiersFormat()
    fmt.parse(0.0, decode_line(raw))
    assert fmt.samples + sum(fmt.skipped.values()) == 1


@given(node, node, distance, distance, st.sampled_from(["0.00", "-1.23", "12.5", ""]), st.sampled_from(["\r", "", " "]))
def test_every_valid_line_parses(a: int, b: int, d1: float, d2: float, tdoa: str, tail: str) -> None:
    fmt = TiersFormat()
    text = f"{a};{b};{d1:.2f};{d2:.2f};{tdoa};{tdoa}{tail}"
    s = fmt.parse(1.0, text)
    lo, hi = fmt.config.min_m, fmt.config.max_m
    ok1, ok2 = lo <= d1 <= hi, lo <= d2 <= hi
    if a == b:
        assert s is None and fmt.skipped["self_pair"] == 1
    elif not (ok1 or ok2):
        assert s is None and fmt.skipped["out_of_range"] == 1
    elif abs(d1 - d2) > fmt.config.max_one_way_diff_m:
        assert s is None and fmt.skipped["one_way_mismatch"] == 1
    else:
        assert s is not None, text
        assert (s.a, s.b) == (min(a, b), max(a, b))
        want = (d1 + d2) / 2 if ok1 and ok2 else (d1 if ok1 else d2)
        assert abs(s.metres - want) < 1e-9


record = st.text(st.characters(blacklist_characters="\n"), max_size=60).filter(lambda r: not r.startswith("#"))


@given(st.lists(record, max_size=30))
@example(["1.5\t3;2;1.55;1.55;0.00;0.00", "no tab", "\tno time", "1.2.3\tx", "-1\tneg", ""])
def test_uwblog_reader_reads_or_counts_every_record(records: list[str]) -> None:
    f = io.StringIO(MAGIC + "\n" + "".join(r + "\n" for r in records), newline="\n")
    _read_header(f, Path("<memory>"))
    log = Uwblog(Path("<memory>"))
    good = list(log._records(f))
    if records and records[0].startswith("# "):
        return  # read as a header line
    assert len(good) + log.bad_records == len(records)


@settings(max_examples=50)
@given(st.binary(max_size=300))
def test_uwblog_from_any_bytes_is_an_error_or_lines(tmp: bytes) -> None:
    import tempfile

    from uwbposed.uwblog import open_uwblog

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.uwblog"
        p.write_bytes(tmp)
        try:
            log = open_uwblog(p)
        except UwblogError:
            return
        for line in log.lines():
            assert isinstance(line.t, float)
        p.write_bytes(MAGIC.encode() + b"\n" + tmp)
        log = open_uwblog(p)
        for _ in log.lines():  # a damaged body never raises: bad records are counted
            pass


@given(st.integers(1, 255), st.integers(1, 60))
@example(20, 10)  # -0.20 m wraps to 2.36 m; the other direction measured 0.10 m
def test_a_wrapped_negative_distance_is_not_averaged(negative_cm: int, other_cm: int) -> None:
    """The firmware sends centimetres as (int)(d*100) % 256 and (int)(d*100 / 256) in two bytes:
    a small negative SS-TWR result arrives as 2.56 m + d. Beside the other direction's small
    distance, it is skipped by a reason of its own, not averaged into a bogus ~1.2 m."""
    cm = -negative_cm
    wrapped = (int(cm / 256) % 256) * 256 + (cm - 256 * int(cm / 256)) % 256  # C's truncating / and %
    assert wrapped == 256 - negative_cm
    fmt = TiersFormat()
    text = f"3;2;{wrapped / 100:.2f};{other_cm / 100:.2f};0.00;0.00"
    if abs(wrapped - other_cm) / 100 > fmt.config.max_one_way_diff_m:
        assert fmt.parse(0.0, text) is None and dict(fmt.skipped) == {"one_way_mismatch": 1}, text
    # Close values (both far from the wrap) still average.
    assert fmt.parse(0.0, "3;2;1.20;1.30;0.00;0.00") == RangeSample(0.0, 2, 3, 1.25)


def test_node_1_s_own_output_is_waiting_not_garbage() -> None:
    """Node 1's port (or a port it shares): '-' every 100 ms while it waits for its start byte,
    with no newline (so they run together), 'S' when released, its cycle counter, its banner."""
    fmt = TiersFormat()
    for text in ("-", "-----", "----S", "S", "S\r", "17", "4096"):
        assert fmt.parse(0.0, text) is None
    assert fmt.parse(0.0, "NODE_ID 1") is None
    assert dict(fmt.skipped) == {"waiting": 7, "banner": 1}
