"""The barrier's wire format: the space's hand-made Arrive and the master's dataclass messages."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from runespace.protocol import (
    Arrive,
    Release,
    Stop,
    WorldReport,
    decode_to_space,
    encode_arrive,
)

names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1,
                max_size=8)
points = st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
reports = st.none() | st.builds(
    WorldReport, positions=st.dictionaries(names, points, max_size=5),
    arrived=st.lists(names, max_size=3), collisions=st.integers(0, 10))


@given(step=st.integers(0, 2**40), report=reports)
def test_encode_arrive_is_what_the_master_validates_as_arrive(step, report) -> None:
    assert Arrive.model_validate_json(encode_arrive(step, report)) == Arrive(step=step,
                                                                             report=report)


def test_encode_arrive_refuses_a_negative_step() -> None:
    with pytest.raises(ValueError, match="≥ 0"):
        encode_arrive(-1)


@given(step=st.integers(0, 2**40), t=st.floats(0, 1e9), step_s=st.floats(1e-3, 10),
       connected=st.none() | st.lists(st.tuples(names, names), max_size=4))
def test_release_round_trips(step, t, step_s, connected) -> None:
    release = Release(step, t, step_s, connected)
    assert decode_to_space(release.to_json()) == release


def test_stop_round_trips_and_junk_is_a_value_error() -> None:
    assert decode_to_space(Stop("time limit reached").to_json()) == Stop("time limit reached")
    for junk in (b"[]", b'{"type": "release", "step": 1}', b'{"type": "hello"}', b"{",
                 b'{"type": "release", "step": -1, "t": 0, "step_s": 0.25}'):
        with pytest.raises(ValueError):
            decode_to_space(junk)


def test_a_release_must_make_sense() -> None:
    with pytest.raises(ValueError, match="invalid release"):
        Release(step=1, t=0.25, step_s=0.0)
