"""Input sources of a pose stream: numbered text lines from a file or stdin, UDP datagrams on
a loopback socket, and the live loop from those lines to DeviceFrames.

Every source yields ``(text, where)`` pairs, where names the line for messages ("stdin:12",
"datagram 3 line 2"). `device_frames` parses them (`RecordParser`), checks each record's time
(`TimestampGuard`) and puts the samples on the frame grid (`Resampler`) as they arrive;
`device_frame_batches` yields the frames that became due together (after draining the input
that is waiting), so that a consumer can skip to the newest under overload. Live sources
(`UdpSource`, `ThreadedLines` for stdin or a FIFO) wait at most an `IdleClock`'s remaining
time and say whether input is waiting (`pending()`); `RealtimePacer` replays recorded frames
at their own speed.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import ipaddress
import math
import queue
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator

from bodiff_jax.vr.records import RecordParser, Rejected
from bodiff_jax.vr.resample import DeviceFrame, Resampler, TimestampGuard
from bodiff_jax.vr.session import feed_guarded, sniff_format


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


class IdleClock:
    """The idle timeout of a live input: `remaining()` seconds until `timeout` seconds have
    passed without `touch()` (a record that reached the frame grid), None without a timeout.
    Sources wait at most remaining() for input, so junk that arrives all the time does not
    keep an idle stream alive."""

    def __init__(self, timeout: float | None):
        if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"--idle-timeout must be a positive number of seconds, got {timeout}")
        self.timeout = timeout
        self._last = time.monotonic()

    def touch(self) -> None:
        self._last = time.monotonic()

    def remaining(self) -> float | None:
        if self.timeout is None:
            return None
        return max(0.0, self._last + self.timeout - time.monotonic())

    def expired(self) -> bool:
        return self.timeout is not None and self.remaining() <= 0.0


# SO_RXQ_OVFL (Linux, socket(7)): each datagram carries the count of datagrams the kernel
# dropped on this socket because its buffer was full; absent elsewhere.
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
RECEIVE_BUFFER_BYTES = 1 << 22  # asked for (the kernel caps it at net.core.rmem_max)


class UdpSource:
    """JSON records from UDP datagrams (one record per datagram; several lines allowed).
    Binds on construction (`address` is the bound (host, port)); iteration ends after
    `idle_timeout` seconds without a datagram (None: never), or, given an `idle` IdleClock
    that the consumer touches (`device_frame_batches`), after its timeout without a record
    that reached the frame grid (junk does not keep the stream alive). `pending()`: whether
    input is waiting now; `kernel_dropped`: datagrams the kernel dropped for a full buffer
    (Linux; None where unknown)."""

    def __init__(self, spec: str, *, allow_remote: bool = False, idle_timeout: float | None = None,
                 on_message: Callable[[str], None] | None = None, idle: IdleClock | None = None):
        host, port = parse_host_port(spec, allow_remote=allow_remote)
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        self.sock = socket.socket(info[0], socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.kernel_dropped: int | None = None
        if _SO_RXQ_OVFL is not None:
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
                self.kernel_dropped = 0
        self.sock.bind(info[4])
        self.address = self.sock.getsockname()[:2]
        self.remote = not ipaddress.ip_address(self.address[0].split("%")[0]).is_loopback
        # without an IdleClock of the caller's, every datagram counts as activity
        self._touch_each = idle is None
        self.idle = idle if idle is not None else IdleClock(idle_timeout)
        self.idle_timeout = self.idle.timeout
        self._msg = on_message or (lambda m: None)
        self._lines: collections.deque = collections.deque()

    def pending(self) -> bool:
        """Whether a line or a datagram is waiting (reading it would not block)."""
        if self._lines:
            return True
        try:
            return bool(select.select([self.sock], [], [], 0)[0])
        except (OSError, ValueError):  # closed
            return False

    def _receive(self, timeout: float | None) -> bytes | None:
        self.sock.settimeout(timeout)
        if self.kernel_dropped is None:
            return self.sock.recvfrom(65536)[0]
        data, anc, _flags, _addr = self.sock.recvmsg(65536, socket.CMSG_SPACE(4))
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
                self.kernel_dropped = int.from_bytes(value[:4], sys.byteorder)
        return data

    def __iter__(self) -> Iterator[tuple[str, str]]:
        n = 0
        self.idle.touch()  # the clock runs from the first read, not from the bind
        last_datagram = time.monotonic()
        try:
            while True:
                while self._lines:
                    yield self._lines.popleft()
                wait = self.idle.remaining()
                try:
                    data = self._receive(None if wait is None else max(wait, 1e-3))
                except (TimeoutError, BlockingIOError):
                    data = None
                if data is None or self.idle.expired():
                    silent = data is None and time.monotonic() - last_datagram >= self.idle_timeout
                    self._msg(f"no datagram for {self.idle_timeout:g} s: stopping" if silent else
                              f"no usable record for {self.idle_timeout:g} s (only malformed "
                              "input): stopping")
                    return
                last_datagram = time.monotonic()
                if self._touch_each:
                    self.idle.touch()
                n += 1
                try:
                    text = data.decode("utf-8")
                except UnicodeDecodeError:  # reported by the parser: counted and capped
                    yield Rejected("not UTF-8 text"), f"datagram {n}"
                    continue
                for i, line in enumerate(text.splitlines() or [""]):
                    self._lines.append((line, f"datagram {n}" + (f" line {i + 1}" if i else "")))
        finally:
            self.sock.close()

    def close(self) -> None:
        self.sock.close()


class ThreadedLines:
    """(text, where) lines of a blocking reader (stdin, a file, a FIFO) read on a daemon
    thread into a bounded queue, so that the stream can wait with a timeout (`idle`: an
    IdleClock; iteration ends after its timeout without a record on the grid) and see
    whether input is waiting (`pending()`). The queue holds at most `maxsize` lines: a
    producer faster than the stream blocks (a pipe's own back-pressure), memory stays bounded."""

    _END = object()

    def __init__(self, lines: Iterable[tuple[str, str]], *, idle: IdleClock | None = None,
                 on_message: Callable[[str], None] | None = None, maxsize: int = 1024):
        self.idle = idle if idle is not None else IdleClock(None)
        self._msg = on_message or (lambda m: None)
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._read, args=(lines,), daemon=True,
                                        name="bodiff-stream-input")
        self._thread.start()

    def _read(self, lines) -> None:
        try:
            for item in lines:
                self._queue.put(item)
        except BaseException as err:  # re-raised in the stream's thread
            self._error = err
        self._queue.put(self._END)

    def pending(self) -> bool:
        return not self._queue.empty()

    def __iter__(self) -> Iterator[tuple[str, str]]:
        self.idle.touch()
        while True:
            wait = self.idle.remaining()
            try:
                item = self._queue.get(timeout=None if wait is None else max(wait, 1e-3))
            except queue.Empty:
                self._msg(f"no usable input for {self.idle.timeout:g} s: stopping")
                return
            if item is self._END:
                if self._error is not None:
                    raise self._error
                return
            if self.idle.expired():
                self._msg(f"no usable record for {self.idle.timeout:g} s: stopping")
                return
            yield item


MAX_DRAIN = 256  # lines read at once while input is waiting (bounds a batch and its memory)


class FrameBatch(list):
    """Frames that became due together (a list), with `record_starts`: the index where the
    frames of each input record that made frames due begin. Many frames from one record (a
    gap in the input bridged at once) are not a backlog; frames of several records are."""

    def __init__(self, frames=()):
        super().__init__(frames)
        self.record_starts: list[int] = []


@dataclasses.dataclass
class InputCounts:
    """What the input loop saw: records skipped for their time, records missing from the
    input (timestamp gaps), clock restarts, and the source's kernel drops (None: unknown)."""

    skipped_times: int = 0
    missing: int = 0
    restarts: int = 0
    kernel_dropped: int | None = None


def device_frame_batches(
    lines: Iterable[tuple[str, str]],
    parser: RecordParser,
    resampler: Resampler,
    *,
    fmt: str = "auto",
    guard: TimestampGuard | None = None,
    pending: Callable[[], bool] | None = None,
    idle: IdleClock | None = None,
    counts: InputCounts | None = None,
    kernel_dropped: Callable[[], int | None] | None = None,
) -> Iterator[list[DeviceFrame]]:
    """`FrameBatch`es of the frames that became due together: after one line, or, with
    `pending` (a callable: is more input waiting?), after every line waiting now (at most
    MAX_DRAIN), so the consumer sees the backlog of records and can skip to the newest. The rest comes at the end
    of input. Each record's time goes through `guard` (a TimestampGuard; one is made when
    None) before its samples reach the resampler; `idle` is touched by every record that does.
    `counts` (an InputCounts) is kept up to date. fmt: "jsonl" | "csv" | "auto" (sniffed from
    the first non-blank line). Malformed lines are reported through the parser's messages and
    skipped; a bad CSV header raises ValueError."""
    if guard is None:
        guard = TimestampGuard(on_message=parser.messages)
    sniffed = fmt != "auto"
    it = iter(lines)
    batch = FrameBatch()
    drained = 0
    for text, where in it:
        if isinstance(text, Rejected):
            parser.reject(text.reason, where)
        else:
            if not sniffed and text.strip():
                fmt, sniffed = sniff_format("", text), True
            if sniffed:
                samples = (parser.parse_json(text, where) if fmt == "jsonl"
                           else parser.parse_csv_line(text, where))
                due, took = feed_guarded(guard, resampler, samples, where)
                if due:
                    batch.record_starts.append(len(batch))
                    batch.extend(due)
                if took and idle is not None:  # a repeated or dropped time does not count
                    idle.touch()
        if counts is not None:
            counts.skipped_times, counts.missing = guard.skipped, guard.missing
            counts.restarts = guard.restarts
            if kernel_dropped is not None:
                counts.kernel_dropped = kernel_dropped()
        drained += 1
        if pending is not None and drained < MAX_DRAIN and pending():
            continue
        drained = 0
        if batch:
            yield batch
            batch = FrameBatch()
    rest = resampler.flush()
    if rest:
        batch.record_starts.append(len(batch))
        batch.extend(rest)
    if batch:
        yield batch


def device_frames(
    lines: Iterable[tuple[str, str]],
    parser: RecordParser,
    resampler: Resampler,
    *,
    fmt: str = "auto",
    guard: TimestampGuard | None = None,
) -> Iterator[DeviceFrame]:
    """The frames of (text, where) lines as they become due, then the rest at the end of input
    (`device_frame_batches`, one frame at a time)."""
    for batch in device_frame_batches(lines, parser, resampler, fmt=fmt, guard=guard):
        yield from batch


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
