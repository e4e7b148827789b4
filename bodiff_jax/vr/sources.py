"""Input sources of a pose stream: numbered text lines from a file or stdin, UDP datagrams on
a loopback socket, and the live loop from those lines to DeviceFrames.

Every source yields ``(text, where)`` pairs, where names the line for messages ("stdin:12",
"datagram 3 line 2"). `device_frames` parses them (`RecordParser`) and puts the samples on the
frame grid (`Resampler`) as they arrive; `RealtimePacer` replays recorded frames at their own
speed.
"""

from __future__ import annotations

import ipaddress
import socket
import time
from collections.abc import Callable, Iterable, Iterator

from bodiff_jax.vr.records import RecordParser, Rejected
from bodiff_jax.vr.resample import DeviceFrame, Resampler
from bodiff_jax.vr.session import feed, sniff_format


def parse_host_port(spec: str, *, allow_remote: bool = False) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); refuses non-loopback hosts unless allow_remote."""
    host, sep, port_s = spec.rpartition(":")
    if not sep or not host:
        raise ValueError(f"--udp expects HOST:PORT (e.g. 127.0.0.1:9000), got {spec!r}")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"--udp port must be a number, got {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--udp port must be in 0..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise ValueError(f"--udp host {host!r} cannot be resolved ({err})") from None
    if not allow_remote:
        for info in infos:
            addr = ipaddress.ip_address(info[4][0].split("%")[0])
            if not addr.is_loopback:
                raise ValueError(
                    f"--udp {spec}: {addr} is not a loopback address; listening on it exposes "
                    "the stream to the network: pass --allow-remote to do so")
    return host, port


class UdpSource:
    """JSON records from UDP datagrams (one record per datagram; several lines allowed).
    Binds on construction (`address` is the bound (host, port)); iteration ends after
    `idle_timeout` seconds without a datagram (None: never)."""

    def __init__(self, spec: str, *, allow_remote: bool = False, idle_timeout: float | None = None,
                 on_message: Callable[[str], None] | None = None):
        host, port = parse_host_port(spec, allow_remote=allow_remote)
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        self.sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self.sock.bind(info[4])
        self.address = self.sock.getsockname()[:2]
        self.sock.settimeout(idle_timeout)
        self.idle_timeout = idle_timeout
        self._msg = on_message or (lambda m: None)

    def __iter__(self) -> Iterator[tuple[str, str]]:
        n = 0
        try:
            while True:
                try:
                    data, _addr = self.sock.recvfrom(65536)
                except TimeoutError:
                    self._msg(f"no datagram for {self.idle_timeout:g} s: stopping")
                    return
                n += 1
                try:
                    text = data.decode("utf-8")
                except UnicodeDecodeError:  # reported by the parser: counted and capped
                    yield Rejected("not UTF-8 text"), f"datagram {n}"
                    continue
                for i, line in enumerate(text.splitlines() or [""]):
                    yield line, f"datagram {n}" + (f" line {i + 1}" if i else "")
        finally:
            self.sock.close()

    def close(self) -> None:
        self.sock.close()


def device_frames(
    lines: Iterable[tuple[str, str]],
    parser: RecordParser,
    resampler: Resampler,
    *,
    fmt: str = "auto",
) -> Iterator[DeviceFrame]:
    """The frames of (text, where) lines as they become due, then the rest at the end of input.

    fmt: "jsonl" | "csv" | "auto" (sniffed from the first non-blank line). Malformed lines are
    reported through the parser's messages and skipped; a bad CSV header raises ValueError."""
    sniffed = fmt != "auto"
    for text, where in lines:
        if isinstance(text, Rejected):
            parser.reject(text.reason, where)
            continue
        if not sniffed:
            if not text.strip():
                continue
            fmt, sniffed = sniff_format("", text), True
        samples = (parser.parse_json(text, where) if fmt == "jsonl"
                   else parser.parse_csv_line(text, where))
        yield from feed(resampler, samples)
    yield from resampler.flush()


class RealtimePacer:
    """Sleeps so that frames come out at the pace of their timestamps (replaying a recording
    in real time); the first frame passes at once."""

    def __init__(self):
        self._wall0: float | None = None
        self._t_first = 0.0

    def wait(self, t: float) -> None:
        if self._wall0 is None:
            self._wall0, self._t_first = time.perf_counter(), t
        delay = self._wall0 + (t - self._t_first) - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
