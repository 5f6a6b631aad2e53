"""The model against QOMET's own outputs, row by row and column by column.

The reference scenarios and outputs are QOMET's own, carried in ``tests/vectors/qomet`` (BSD
licence, ``LICENSE.qomet`` beside them). A few rows are also written here as literal figures and
recomputed through the model API, so a change to the model shows where it bites.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from channel.model import WlanModel
from channel.radio import Compat, Environment, Radio
from channel.scenario import load_scenario, simulate

VECTORS = Path(__file__).resolve().parents[1] / "vectors" / "qomet"
CASES = [
    ("qomet-1.3.1_scenario.xml", Compat.QOMET_1_3),
    ("qomet-2.1.0_scenario.xml", Compat.QOMET_2_1),
]
# columns of a row (after dropping coordinates) and the half-unit of their last printed digit
NUMERIC = {"distance": 9, "Pr": 10, "SNR": 11, "FER": 12, "num_retr": 13, "op_rate": 14,
           "bandwidth": 15, "loss": 16, "delay": 17, "jitter": 18}


def _data_rows(lines: list[str]) -> list[list[str]]:
    return [line.split() for line in lines if line.strip() and not line.startswith("%")]


def _tolerance(text: str) -> float:
    decimals = len(text.split(".")[1]) if "." in text else 0
    return 0.5 * 10.0**-decimals + 1e-12


@pytest.mark.parametrize(("name", "compat"), CASES)
def test_every_row_and_column_matches_reference(name: str, compat: Compat) -> None:
    expected = _data_rows((VECTORS / f"{name}.out").read_text().splitlines())
    ours = _data_rows(list(simulate(load_scenario(VECTORS / name), compat)))
    assert len(ours) == len(expected)
    for row, (mine, theirs) in enumerate(zip(ours, expected, strict=True)):
        assert mine[:9] == theirs[:9], f"row {row}: time, ids or coordinates differ"
        for column, i in NUMERIC.items():
            a, b = float(mine[i]), float(theirs[i])
            tol = max(1e-6 * abs(b), 0.01) if column == "bandwidth" else _tolerance(theirs[i])
            assert abs(a - b) <= tol, f"row {row} ({theirs[0]} s) {column}: {a} vs {b}"


@pytest.mark.parametrize(("name", "compat"), CASES)
def test_output_text_is_identical_to_reference(name: str, compat: Compat) -> None:
    expected = (VECTORS / f"{name}.out").read_text().splitlines()
    assert list(simulate(load_scenario(VECTORS / name), compat)) == expected


# --------------------------------------------------------------------- literal rows
# (time, distance, Pr, SNR, FER, num_retr, op_rate, bandwidth, loss, delay, jitter)
ROWS_1_3 = [
    (0.0, 10.0000, -76.2127, 23.7873, 0.0003, 0.00, 11e6, 6116088.15, 0.0000, 3.3394, 0.1608),
    (19.5, 13.9665, -84.3376, 15.6624, 0.8512, 3.54, 11e6, 790499.77, 0.3236, 12.3631, 8.7852),
    (20.0, 14.1421, -84.6416, 15.3584, 0.0078, 0.01, 5.5e6, 3840410.13, 0.0000, 4.1331, 0.1967),
    (28.0, 17.2047, -89.4089, 10.5911, 0.9141, 4.43, 5.5e6, 557990.12, 0.5331, 16.6813, 10.9979),
    (28.5, 17.4087, -89.6956, 10.3044, 0.0223, 0.02, 2e6, 1657052.21, 0.0000, 6.9437, 0.3866),
    (33.5, 16.6001, -88.5389, 11.4611, 0.0070, 0.01, 2e6, 1684771.52, 0.0000, 6.8624, 0.2311),
    (34.0, 16.4012, -88.2458, 11.7542, 0.2857, 0.40, 5.5e6, 2535508.59, 0.0002, 5.2309, 1.7103),
    (42.0, 13.4536, -83.4277, 16.5723, 0.3427, 0.52, 11e6, 3332828.72, 0.0006, 4.4580, 1.5772),
]
ROWS_2_1 = [
    (0.0, 10.0000, -76.2127, 23.7873, 0.0000, 0.0000, 11e6, 6192788.19, 0.0000, 1.3590, 0.1600),
    (26.0, 16.4012, -88.2458, 11.7542, 0.0138, 0.0140, 11e6, 6086653.81, 0.0000, 1.3827, 0.2045),
    (30.0, 18.0278, -90.5455, 9.4545, 0.1380, 0.1601, 11e6, 5109129.01, 0.0000, 1.6472, 0.6348),
]


def _walk(radios: list[Radio], packet_size: int, compat: Compat, times: set[float]) -> dict:
    """The reference motion: node 1 at (0.5·t, 10) out for 30 s, then back, step 0.5 s."""
    model = WlanModel(radios, Environment(alpha=5.6), packet_size, compat)
    x, seen = 0.0, {}
    for i in range(121):
        t = i * 0.5
        q = model.step(np.array([[0.0, 0.0, 0.0], [x, 10.0, 0.0]]))
        if t in times:
            seen[t] = q
        x += (0.5 if t < 30 else -0.5) * 0.5
    return seen


def _check(q, row: tuple, retr_decimals: int) -> None:
    names = ("distance", "pr", "snr", "fer", "num_retr", "op_rate", "bandwidth_bps", "loss",
             "delay_ms", "jitter_ms")
    decimals = (4, 4, 4, 4, retr_decimals, 2, 2, 4, 4, 4)
    for name, digits, value in zip(names, decimals, row[1:], strict=True):
        got = float(getattr(q, name)[0, 1])
        assert round(got, digits) == pytest.approx(value, abs=10.0**-digits / 2), name


def test_literal_rows_of_qomet_1_3() -> None:
    radios = [Radio(internal_delay_ms=1.0), Radio(adapter="orinoco", internal_delay_ms=1.0)]
    seen = _walk(radios, 1024, Compat.QOMET_1_3, {r[0] for r in ROWS_1_3})
    for row in ROWS_1_3:
        _check(seen[row[0]], row, 2)


def test_literal_rows_of_qomet_2_1() -> None:
    seen = _walk([Radio(), Radio()], 1052, Compat.QOMET_2_1, {r[0] for r in ROWS_2_1})
    for row in ROWS_2_1:
        _check(seen[row[0]], row, 4)


def test_reference_scenario_differs_in_default_mode_as_documented() -> None:
    """With the intended real exponent the 18.03 m row of the v2.1 run gets a higher FER."""
    seen = _walk([Radio(), Radio()], 1052, Compat.DEFAULT, {30.0})
    fer = float(seen[30.0].fer[0, 1])
    assert fer > 0.1380 + 0.001  # v2.1's ⌊1080/1024⌋ = 1 under-counts the packet's length
