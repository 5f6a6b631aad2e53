"""Where a space is, told the way existing programs read it: JSON over HTTP, and gpsd's NMEA.

A free-running space (docs/spaces.md#free-running-spaces) runs an unmodified program that
speaks no space protocol, so the Map Manager serves its ground truth on two ports of its
management address, each request answered for the space that sends it (known by its
management address, which a space cannot change: it holds no capability):

* HTTP (:data:`~runespace.messages.POSITION_PORT`): ``GET /v1/position`` is the space's place
  at the last step (``t``, ``x``, ``y``, ``vx``, ``vy``, ``lat``, ``lon``); a steered space
  ``POST``\\ s ``/v1/velocity`` (``{"vx": …, "vy": …}``) or ``/v1/waypoints``
  (``{"waypoints": [[x, y] | [x, y, speed], …], "speed": …}``), which takes effect at the next
  step, never faster than its maximum velocity;
* gpsd's protocol (:data:`~runespace.messages.GPSD_PORT`): the ``VERSION`` banner, ``?WATCH``
  with ``"nmea": true`` (``$GPRMC`` and ``$GPGGA`` sentences, as ``gpspipe -r`` prints them)
  and/or ``"json": true`` (``TPV`` reports), ``?POLL;``, once a step.

The field's metres become latitude and longitude about :data:`GEO_ORIGIN` (JAIST, where the
thesis was written), on the local tangent plane: x east, y north.

Everything here runs on threads of its own, beside the Map Manager's step; what they share is
one snapshot (replaced whole after each step) and the steering not yet taken, under one lock.
A slow or hostile client holds only its own connection (timeouts, a cap on connections and on
what a request may be).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from socketserver import StreamRequestHandler, ThreadingTCPServer
from typing import Any

import numpy as np

#: The origin of the field on the Earth: latitude, longitude (degrees).
GEO_ORIGIN = (36.4440, 136.5930)
EARTH_RADIUS_M = 6_371_008.8
MAX_BODY_BYTES = 64 * 1024
MAX_WAYPOINTS = 1000
MAX_CONNECTIONS = 64
CLIENT_TIMEOUT_S = 10.0


def to_geo(x: float, y: float, origin: tuple[float, float] = GEO_ORIGIN) -> tuple[float, float]:
    """Latitude and longitude (degrees) of the field's point (x east, y north, metres)."""
    lat0, lon0 = origin
    lat = lat0 + math.degrees(y / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def from_geo(lat: float, lon: float, origin: tuple[float, float] = GEO_ORIGIN,
             ) -> tuple[float, float]:
    """The inverse of :func:`to_geo`."""
    lat0, lon0 = origin
    y = math.radians(lat - lat0) * EARTH_RADIUS_M
    x = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return x, y


@dataclass(frozen=True)
class Fix:
    """One space's place at emulated time ``t``, and the wall-clock instant it was taken."""

    space: str
    t: float
    x: float
    y: float
    vx: float
    vy: float
    wall: dt.datetime
    out: bool = False  # out of the run: it stands where it stopped

    def as_json(self) -> dict[str, Any]:
        lat, lon = to_geo(self.x, self.y)
        return {"space": self.space, "t": self.t, "x": self.x, "y": self.y, "vx": self.vx,
                "vy": self.vy, "speed": math.hypot(self.vx, self.vy),
                "heading_deg": heading(self.vx, self.vy), "lat": lat, "lon": lon,
                "time": self.wall.isoformat().replace("+00:00", "Z"), "out": self.out}


class WorldFixes(Mapping[str, Fix]):
    """Every present robot's fix after a step, made only when one is asked for: the step
    copies the world's arrays once, not a Fix per robot (hundreds, each step, mostly unread)."""

    def __init__(self, ids: list[str], t: float, position: np.ndarray, velocity: np.ndarray,
                 stopped: np.ndarray, present: np.ndarray, wall: dt.datetime) -> None:
        self._index = {rid: i for i, rid in enumerate(ids) if present[i]}
        self._t, self._wall = t, wall
        self._position, self._velocity = position.copy(), velocity.copy()
        self._stopped = stopped.copy()

    def __getitem__(self, space: str) -> Fix:
        i = self._index[space]
        (x, y), (vx, vy) = self._position[i].tolist(), self._velocity[i].tolist()
        return Fix(space, self._t, x, y, vx, vy, self._wall, bool(self._stopped[i]))

    def __iter__(self) -> Iterator[str]:
        return iter(self._index)

    def __len__(self) -> int:
        return len(self._index)


def heading(vx: float, vy: float) -> float:
    """Degrees clockwise from north, as a compass (and NMEA's track) says."""
    return math.degrees(math.atan2(vx, vy)) % 360.0


def _nmea(body: str) -> str:
    checksum = 0
    for ch in body.encode("ascii"):
        checksum ^= ch
    return f"${body}*{checksum:02X}\r\n"


def _degrees_minutes(value: float, width: int) -> str:
    a = abs(value)
    d = int(a)
    return f"{d:0{width}d}{(a - d) * 60:09.6f}"


def nmea_sentences(fix: Fix) -> str:
    """``$GPRMC`` and ``$GPGGA`` for a fix, CR LF ended, as a receiver sends them."""
    lat, lon = to_geo(fix.x, fix.y)
    hms = fix.wall.strftime("%H%M%S.") + f"{fix.wall.microsecond // 10000:02d}"
    ns, ew = ("N" if lat >= 0 else "S"), ("E" if lon >= 0 else "W")
    la, lo = _degrees_minutes(lat, 2), _degrees_minutes(lon, 3)
    knots = math.hypot(fix.vx, fix.vy) * 3600 / 1852
    track = heading(fix.vx, fix.vy)
    rmc = _nmea(f"GPRMC,{hms},A,{la},{ns},{lo},{ew},{knots:.3f},{track:.1f},"
                f"{fix.wall.strftime('%d%m%y')},,,A")
    gga = _nmea(f"GPGGA,{hms},{la},{ns},{lo},{ew},1,12,0.5,0.0,M,0.0,M,,")
    return rmc + gga


def parse_nmea_position(sentence: str) -> tuple[float, float]:
    """Latitude and longitude of a ``$GPRMC`` or ``$GPGGA`` sentence, its checksum checked
    (what a receiver's reader does; for the tests and for a person checking a capture)."""
    line = sentence.strip()
    body, _, checksum = line[1:].partition("*")
    want = 0
    for ch in body.encode("ascii"):
        want ^= ch
    if int(checksum, 16) != want:
        raise ValueError(f"bad NMEA checksum: {line!r}")
    f = body.split(",")
    at = 3 if f[0].endswith("RMC") else 2
    lat = int(f[at][:2]) + float(f[at][2:]) / 60
    lon = int(f[at + 2][:3]) + float(f[at + 2][3:]) / 60
    return (lat if f[at + 1] == "N" else -lat), (lon if f[at + 3] == "E" else -lon)


@dataclass(frozen=True)
class Steering:
    """What a steered space asked for: a velocity, or waypoints (``[x, y]`` / ``[x, y, v]``)."""

    velocity: tuple[float, float] | None = None
    waypoints: tuple[tuple[float, ...], ...] = ()
    speed: float | None = None


#: How long a connection made before the Map Manager has its configuration waits for it (the
#: master gives it once every space is up: a bring-up of hundreds of spaces takes minutes).
CONFIGURE_WAIT_S = 600.0


class PositionService:
    """The two servers, for the spaces at ``addresses`` (management IP → space); ``steered``
    are those that may post where to go. Without ``addresses`` they listen at once and answer
    once :meth:`configure` has said who is who: the Map Manager opens them before it has its
    configuration (which the master gives when every space is up), so that a program that
    connects as it starts finds them."""

    def __init__(self, host: str, addresses: dict[str, str] | None, steered: set[str],
                 http_port: int, gpsd_port: int) -> None:
        self.addresses: dict[str, str] = {}
        self.steered: set[str] = set()
        self._configured = threading.Event()
        if addresses is not None:
            self.configure(addresses, steered)
        self._lock = threading.Condition()
        self._fixes: Mapping[str, Fix] = {}
        self._steering: dict[str, Steering] = {}
        self._generation = 0
        self._closed = False
        self._slots = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self.http = _HttpServer((host, http_port), _HttpHandler, self)
        self.gpsd = _GpsdServer((host, gpsd_port), _GpsdHandler, self)
        self._threads = [threading.Thread(target=srv.serve_forever, name=name, daemon=True)
                         for srv, name in ((self.http, "position-http"),
                                           (self.gpsd, "position-gpsd"))]
        for t in self._threads:
            t.start()

    # -- the step's side --------------------------------------------------------------------
    def publish(self, fixes: Mapping[str, Fix]) -> None:
        """The world after a step: every watcher gets it."""
        with self._lock:
            self._fixes = fixes
            self._generation += 1
            self._lock.notify_all()

    def take_steering(self) -> dict[str, Steering]:
        with self._lock:
            taken, self._steering = self._steering, {}
        return taken

    def configure(self, addresses: dict[str, str], steered: set[str]) -> None:
        """Who is who (management IP → space), and who may steer; connections waiting for
        it go on."""
        self.addresses, self.steered = dict(addresses), set(steered)
        self._configured.set()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        self._configured.set()
        for srv in (self.http, self.gpsd):
            srv.shutdown()
            srv.server_close()

    # -- the servers' side ------------------------------------------------------------------
    def space_of(self, ip: str) -> str | None:
        """The space at ``ip``; until configured, waits for it (None after ``CONFIGURE_WAIT_S``)."""
        self._configured.wait(CONFIGURE_WAIT_S)
        return self.addresses.get(ip)

    def fix(self, space: str) -> Fix | None:
        with self._lock:
            return self._fixes.get(space)

    def steer(self, space: str, steering: Steering) -> None:
        with self._lock:
            self._steering[space] = steering

    def next_fix(self, space: str, seen: int, timeout_s: float) -> tuple[int, Fix | None]:
        """The fix after generation ``seen`` (waits for the next step, up to ``timeout_s``)."""
        with self._lock:
            self._lock.wait_for(lambda: self._generation > seen or self._closed, timeout_s)
            return self._generation, self._fixes.get(space)


class _Bounded:
    """A threading server that serves at most the service's ``MAX_CONNECTIONS`` at once (one
    more is closed at once: a program cannot hold the Map Manager's threads)."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], handler: type, service: PositionService):
        self.service = service
        super().__init__(address, handler)  # type: ignore[call-arg]

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.service._slots.acquire(blocking=False):  # full: this one waits for none
            self.shutdown_request(request)  # type: ignore[attr-defined]
            return
        super().process_request(request, client_address)  # type: ignore[misc]

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)  # type: ignore[misc]
        finally:
            self.service._slots.release()


class _HttpServer(_Bounded, ThreadingHTTPServer):
    pass


class _HttpHandler(BaseHTTPRequestHandler):
    server: _HttpServer
    timeout = CLIENT_TIMEOUT_S
    server_version = "rune-mapmanager"

    def log_message(self, format: str, *args: Any) -> None:
        return  # the space's log is the Map Manager's JSON lines, not stderr

    def _answer(self, status: int, body: dict[str, Any]) -> None:
        data = (json.dumps(body) + "\n").encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _space(self) -> str | None:
        space = self.server.service.space_of(self.client_address[0])
        if space is None:
            self._answer(403, {"error": f"{self.client_address[0]} is no space of this run"})
        return space

    def do_GET(self) -> None:
        space = self._space()
        if space is None:
            return
        if self.path.split("?")[0] != "/v1/position":
            self._answer(404, {"error": "GET /v1/position; POST /v1/velocity, /v1/waypoints"})
            return
        fix = self.server.service.fix(space)
        if fix is None:
            self._answer(503, {"error": "no step yet: the world is not stepping"})
            return
        self._answer(200, fix.as_json())

    def do_POST(self) -> None:
        space = self._space()
        if space is None:
            return
        service = self.server.service
        path = self.path.split("?")[0]
        if path not in ("/v1/velocity", "/v1/waypoints"):
            self._answer(404, {"error": "POST /v1/velocity or /v1/waypoints"})
            return
        if space not in service.steered:
            self._answer(409, {"error": f"{space} is not steered (free: steered: true)"})
            return
        try:
            steering = _steering(path, self._body())
        except ValueError as exc:
            self._answer(422, {"error": str(exc)})
            return
        service.steer(space, steering)
        self._answer(202, {"space": space, "accepted": path.rsplit("/", 1)[1],
                           "from_step": "next"})

    def _body(self) -> Any:
        size = int(self.headers.get("Content-Length") or 0)
        if size > MAX_BODY_BYTES:
            raise ValueError(f"body over {MAX_BODY_BYTES} bytes")
        try:
            return json.loads(self.rfile.read(size) or b"null")
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"not JSON: {exc}") from None


def _finite(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{what}: a finite number, not {v!r}")
    return float(v)


def _steering(path: str, body: Any) -> Steering:
    if not isinstance(body, dict):
        raise ValueError("expected a JSON object")
    if path == "/v1/velocity":
        if set(body) != {"vx", "vy"}:
            raise ValueError('expected {"vx": m/s, "vy": m/s}')
        return Steering(velocity=(_finite(body["vx"], "vx"), _finite(body["vy"], "vy")))
    if not set(body) <= {"waypoints", "speed"} or not isinstance(body.get("waypoints"), list):
        raise ValueError('expected {"waypoints": [[x, y] or [x, y, speed], …], "speed": m/s}')
    points = body["waypoints"]
    if not 1 <= len(points) <= MAX_WAYPOINTS:
        raise ValueError(f"1 to {MAX_WAYPOINTS} waypoints")
    speed = None if body.get("speed") is None else _finite(body["speed"], "speed")
    out = []
    for i, p in enumerate(points):
        if not isinstance(p, list) or len(p) not in (2, 3):
            raise ValueError(f"waypoints[{i}]: [x, y] or [x, y, speed]")
        q = tuple(_finite(v, f"waypoints[{i}]") for v in p)
        if (q[2] if len(q) == 3 else speed) is None or (len(q) == 3 and q[2] <= 0):
            raise ValueError(f"waypoints[{i}]: no speed > 0 (give [x, y, speed], or speed)")
        out.append(q)
    if speed is not None and speed <= 0:
        raise ValueError("speed: above 0")
    return Steering(waypoints=tuple(out), speed=speed)


class _GpsdServer(_Bounded, ThreadingTCPServer):
    pass


VERSION = {"class": "VERSION", "release": "3.22", "rev": "rune", "proto_major": 3,
           "proto_minor": 14}
DEVICE = "/dev/rune-gps"


class _GpsdHandler(StreamRequestHandler):
    """gpsd's side of one client: the banner, then what ``?WATCH`` asked for, each step."""

    server: _GpsdServer
    timeout = None

    def handle(self) -> None:
        service = self.server.service
        space = service.space_of(self.client_address[0])
        if space is None:
            return
        self.connection.settimeout(0.05)
        self._send(VERSION)
        watch = {"enable": False, "json": False, "nmea": False}
        seen, buffer = 0, b""
        while True:
            try:
                chunk = self.connection.recv(4096)
                if not chunk:
                    return
                buffer += chunk
            except TimeoutError:
                pass
            except OSError:
                return
            if len(buffer) > MAX_BODY_BYTES:
                return
            while (cut := _command_end(buffer)) is not None:
                command, buffer = buffer[:cut].decode("ascii", "replace").strip(), buffer[cut:]
                if not self._command(command, space, watch):
                    return
            if watch["enable"]:
                seen, fix = service.next_fix(space, seen, 0.2)
                if fix is not None and seen != getattr(self, "_sent", 0):
                    self._sent = seen
                    try:
                        if watch["nmea"]:
                            self.wfile.write(nmea_sentences(fix).encode("ascii"))
                        if watch["json"]:
                            self._send(_tpv(fix))
                    except OSError:
                        return

    def _command(self, command: str, space: str, watch: dict[str, bool]) -> bool:
        name, _, arg = command.lstrip("?").rstrip(";").partition("=")
        try:
            if name == "WATCH":
                asked = json.loads(arg) if arg else {"enable": True}
                if not isinstance(asked, dict):
                    raise ValueError
                watch["enable"] = bool(asked.get("enable", True))
                watch["json"] = bool(asked.get("json", watch["json"]))
                watch["nmea"] = bool(asked.get("nmea", watch["nmea"]))
                if watch["enable"] and not (watch["json"] or watch["nmea"]):
                    watch["json"] = True
                self._send({"class": "DEVICES", "devices": [
                    {"class": "DEVICE", "path": DEVICE, "driver": "NMEA0183",
                     "activated": _now()}]})
                self._send({"class": "WATCH", **watch})
            elif name == "POLL":
                fix = self.server.service.fix(space)
                self._send({"class": "POLL", "time": _now(), "active": 1,
                            "tpv": [] if fix is None else [_tpv(fix)], "sky": []})
            elif name == "VERSION":
                self._send(VERSION)
            elif name == "DEVICES":
                self._send({"class": "DEVICES", "devices": [
                    {"class": "DEVICE", "path": DEVICE, "driver": "NMEA0183"}]})
            else:
                self._send({"class": "ERROR", "message": f"Unrecognized request '{name}'"})
        except (ValueError, json.JSONDecodeError):
            self._send({"class": "ERROR", "message": f"Invalid request '{command[:80]}'"})
        except OSError:
            return False
        return True

    def _send(self, obj: dict[str, Any]) -> None:
        self.wfile.write((json.dumps(obj, separators=(",", ":")) + "\r\n").encode())


def _command_end(buffer: bytes) -> int | None:
    for i, b in enumerate(buffer):
        if b in b";\n":
            return i + 1
    return None


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _tpv(fix: Fix) -> dict[str, Any]:
    lat, lon = to_geo(fix.x, fix.y)
    return {"class": "TPV", "device": DEVICE, "mode": 2,
            "time": fix.wall.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "lat": lat, "lon": lon, "speed": math.hypot(fix.vx, fix.vy),
            "track": heading(fix.vx, fix.vy), "rune": {"t": fix.t, "x": fix.x, "y": fix.y}}
