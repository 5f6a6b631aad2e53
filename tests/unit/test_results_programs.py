"""What free-running programs printed, read back (rune_master.results.programs): iperf3's
per-second reports against the watched pair's ΔQ, the MQTT example's deliveries by distance.
The lines are as the engine keeps them (stamped), copied from real runs of the examples."""

from __future__ import annotations

import json

import pytest

from rune_master.results.programs import (
    ALIGNMENT_S,
    expected_intervals,
    iperf3_intervals,
    program_output,
    state_delivery,
)

SERVER = """\
2026-12-24T10:15:39.999644202Z Server listening on 5201 (test #1)
2026-12-24T10:15:41.005049314Z [  5] local 10.231.208.2 port 5201 connected to 10.231.208.3 port 37012
2026-12-24T10:15:41.005052229Z [ ID] Interval           Transfer     Bitrate         Jitter    Lost/Total Datagrams
2026-12-24T10:15:41.005054252Z [  5]   0.00-1.00   sec   366 KBytes  3.00 Mbits/sec  0.025 ms  0/375 (0%)
2026-12-24T10:15:42.005048168Z [  5]   1.00-2.00   sec   610 KBytes  5.00 Mbits/sec  0.158 ms  0/625 (0%)
2026-12-24T10:15:43.005048168Z [  5]   2.00-3.00   sec   244 KBytes  2.00 Mbits/sec  0.158 ms  250/500 (50%)
2026-12-24T10:16:51.344223870Z [  5]   0.00-71.34  sec  18.4 MBytes  2.16 Mbits/sec  0.375 ms  37/19295 (0.19%)  receiver
"""  # noqa: E501
CLIENT = """\
2026-12-24T10:15:41.005010771Z Connecting to host rover, port 5201
2026-12-24T10:15:41.005068808Z [  5]   0.00-1.00   sec   412 KBytes  3.38 Mbits/sec  422
2026-12-24T10:15:42.005100236Z [  5]   1.00-2.00   sec   564 KBytes  4.62 Mbits/sec  578
2026-12-24T10:15:43.005123417Z [  5]   2.00-3.00   sec   488 KBytes  4.00 Mbits/sec  500
2026-12-24T10:16:51.201853837Z [  5]   0.00-71.20  sec  29.6 MBytes  3.48 Mbits/sec  0.000 ms  0/31000 (0%)  sender
"""  # noqa: E501


def _lines(tmp_path, space, text):
    (tmp_path / space / "rune").mkdir(parents=True)
    (tmp_path / space / "rune" / "output.log").write_text(text)
    return program_output(tmp_path, space)


def test_iperf3_reports_are_read_by_side_and_stamped(tmp_path) -> None:
    server, side = iperf3_intervals(_lines(tmp_path, "rover", SERVER))
    assert side == "server" and len(server) == 3  # the test's total is not a second
    assert server[2].lost == 250 and server[2].total == 500
    assert server[2].rate_bps == 2e6
    assert server[1].end - server[1].start == pytest.approx(1.0)
    assert server[1].end == pytest.approx(server[0].end + 1.0, abs=1e-3)
    client, side = iperf3_intervals(_lines(tmp_path, "base", CLIENT))
    assert side == "client" and [c.rate_bps for c in client] == [3.38e6, 4.62e6, 4.0e6]
    assert iperf3_intervals([(0.0, "hello")]) == ([], "")


def test_each_second_is_set_beside_the_steps_delta_q(tmp_path) -> None:
    server, _ = iperf3_intervals(_lines(tmp_path, "rover", SERVER))
    client, _ = iperf3_intervals(_lines(tmp_path, "base", CLIENT))
    t0 = server[0].start
    # 0.5 s steps: full link for the first 2 s, then 1 Mbit/s with 10 % loss
    steps = [{"event": "step", "wall": t0 + 0.5 * k,
              "link": {"loss": 0.0 if k < 4 else 0.1, "bandwidth_bps": 6e6 if k < 4 else 1e6,
                       "linked": True}} for k in range(8)]
    seconds = expected_intervals(server, client, steps, 0.5)
    assert [s["offered_bps"] for s in seconds] == [4e6] * 3  # the median of the first ones
    first, _, third = seconds
    assert first["model_rate_bps"] == pytest.approx(4e6) and first["model_loss"] == 0
    # the third second: 1 Mbit/s of frames, of which the 1000-byte payloads are 1000/1042
    assert third["model_loss"] == pytest.approx(0.1, rel=1e-4)
    assert third["model_rate_bps"] == pytest.approx(1e6 * 1000 / 1042 * 0.9, rel=0.01)
    # moved by a quarter second either way, the second that straddles the change spans both
    second = seconds[1]
    assert second["model_rate_lo"] < second["model_rate_bps"] <= second["model_rate_hi"]
    assert ALIGNMENT_S == 0.25


def test_mqtt_messages_are_delivered_by_seq_and_placed_by_distance(tmp_path) -> None:
    pub = _lines(tmp_path, "pub1", "".join(
        f"2026-12-24T10:00:{i:02d}.000000000Z sent {i} {float(i)} {3.0 * i:.3f} 0.000 rc=0\n"
        for i in range(1, 9)) + "2026-12-24T10:00:10.0Z connect base: refused\n")
    base = _lines(tmp_path, "base", "".join(
        f"2026-12-24T10:00:{i:02d}.500000000Z robots/pub1 "
        f"{json.dumps({'seq': i, 't': float(i), 'x': 3.0 * i, 'y': 0.0})}\n"
        for i in (1, 2, 3, 7)) + "2026-12-24T10:00:20.0Z robots/pub1 not json\n")
    got = state_delivery({"pub1": pub, "base": base}, (0.0, 0.0))
    assert list(got) == ["pub1"]
    assert [m["delivered"] for m in got["pub1"]] == [True, True, True, False, False, False,
                                                     True, False]
    assert got["pub1"][3]["distance_m"] == pytest.approx(12.0)
    assert state_delivery({"pub1": pub}, (0.0, 0.0)) == {}  # no subscriber's lines: no base
