"""Foxglove test support: an MCAP file read back whole, and a small client of Foxglove's
WebSocket protocol (JSON control messages, binary message data). foxglove-sdk names it
``foxglove.sdk.v1``, the same protocol as ``foxglove.websocket.v1`` under a new name (Foxglove
and Lichtblick offer both); the client offers both and the server picks its own.
Test support, not product code."""

from __future__ import annotations

import asyncio
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import websockets
from mcap.reader import make_reader
from view_support import THREE, write_run

from rune_master.results.plans import PLANS_FILE, PlanLog

SUBPROTOCOL = "foxglove.sdk.v1"
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
STEPS = 12
MESSAGE_DATA, TIME = 0x01, 0x02


@dataclass
class Recording:
    messages: list[tuple[str, str, int, dict]]  # topic, schema name, log_time, message
    schemas: dict[str, dict]  # schema name → its JSON schema, as the file holds it
    metadata: dict[str, dict[str, str]]
    attachments: list[str]

    def topic(self, topic: str) -> list[tuple[int, dict]]:
        return [(t, m) for top, _, t, m in self.messages if top == topic]


def read_mcap(path: Path) -> Recording:
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages, schemas = [], {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            schemas.setdefault(schema.name, json.loads(schema.data))
            messages.append((channel.topic, schema.name, message.log_time,
                             json.loads(message.data)))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    return Recording(messages, schemas, metadata, attachments)


@dataclass
class FoxgloveClient:
    """One connection: what the server advertised, and the messages of the subscriptions."""

    ws: websockets.ClientConnection
    channels: dict[str, dict] = field(default_factory=dict)  # topic → advertised channel
    server_info: dict = field(default_factory=dict)
    received: dict[str, list[tuple[int, dict]]] = field(default_factory=dict)
    times: list[int] = field(default_factory=list)
    _subs: dict[int, str] = field(default_factory=dict)

    @classmethod
    async def connect(cls, port: int) -> FoxgloveClient:
        ws = await websockets.connect(f"ws://127.0.0.1:{port}",
                                      subprotocols=[SUBPROTOCOL, OLD_SUBPROTOCOL], max_size=None)
        assert ws.subprotocol == SUBPROTOCOL
        return cls(ws)

    async def advertised(self, topics: set[str], timeout_s: float = 10.0) -> None:
        """Read control messages until every topic of ``topics`` is advertised."""
        async def until() -> None:
            while not topics <= set(self.channels):
                self._take(await self.ws.recv())
        await asyncio.wait_for(until(), timeout_s)

    async def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sid = len(self._subs) + 1
            self._subs[sid] = topic
            self.received.setdefault(topic, [])
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def pump(self, timeout_s: float) -> None:
        """Read whatever comes for ``timeout_s`` (or until the server closes)."""
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    self._take(await self.ws.recv())
        except (TimeoutError, websockets.ConnectionClosed):
            pass

    async def until(self, topic: str, count: int, timeout_s: float) -> None:
        async with asyncio.timeout(timeout_s):
            while len(self.received.get(topic, [])) < count:
                self._take(await self.ws.recv())

    def _take(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            doc = json.loads(frame)
            if doc.get("op") == "serverInfo":
                self.server_info = doc
            elif doc.get("op") == "advertise":
                for ch in doc["channels"]:
                    self.channels[ch["topic"]] = ch
            return
        if frame[0] == MESSAGE_DATA:
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            self.received[self._subs[sid]].append((log_time, json.loads(frame[13:])))
        elif frame[0] == TIME:
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])

    async def close(self) -> None:
        await self.ws.close()


def write_foxglove_run(tmp_path: Path) -> Path:
    """A synthetic results folder (:func:`view_support.write_run` of THREE, :data:`STEPS`
    steps) with what an export draws besides: a fault applied at step 4 and healed at 8, two
    plans, a robot's log line between steps."""
    folder = write_run(tmp_path / "run", THREE, steps=STEPS)
    master = folder / "logs" / "eview0001" / "master.jsonl"
    lines = master.read_text().splitlines(keepends=True)
    fault = {"event": "fault", "fault": "f1", "kind": "isolate", "targets": ["rb02"],
             "description": "isolate rb02", "step": 4}
    at = next(i for i, line in enumerate(lines) if '"step": 4,' in line)
    lines.insert(at, json.dumps({**fault, "outcome": "applied"}) + "\n")
    at = next(i for i, line in enumerate(lines) if '"step": 8,' in line)
    lines.insert(at, json.dumps({**fault, "outcome": "healed", "step": 8}) + "\n")
    master.write_text("".join(lines))
    plans = PlanLog(folder / PLANS_FILE)
    plans.write(0, 0.0, {"rb01": [[0.0, 0.0, 0.0], [60.0, 30.0, 0.0]]})
    plans.write(5, 1.25, {"rb03": [[1.25, 5.0, 10.0], [2.0, 6.0, 11.0], [60.0, 30.0, 10.0]]})
    plans.close()
    rb01 = folder / "logs" / "eview0001" / "rb01" / "rb01.jsonl"
    with rb01.open("a") as f:  # a log line of its own, between steps
        f.write(json.dumps({"event": "hardware", "step": 6, "t": 1.5, "type": "obstacle"}) + "\n")
    return folder
