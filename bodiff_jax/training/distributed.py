"""Which processes train together: the settings of `jax.distributed`, resolved before JAX starts.

    settings = resolve(DistributedOptions(coordinator="10.0.0.1:1234", num_processes=2,
                                          process_id=0), os.environ)
    initialize(settings)          # jax.distributed.initialize, failures as one-line UserErrors

`resolve(options, environ)` is pure: it reads the command-line values (`DistributedOptions`)
and an environment mapping, and returns a frozen `DistributedSettings`. Each of the three
values (coordinator HOST:PORT, number of processes, this process's id) is taken from the first
of these that has it:

1. the options (`bodiff train --coordinator --num-processes --process-id`);
2. JAX's variables: JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID;
3. a SLURM job step (`srun`: SLURM_STEP_NODELIST, SLURM_STEP_NUM_TASKS or SLURM_NTASKS,
   SLURM_PROCID; the coordinator is the step's first node on a port derived from
   SLURM_JOB_ID, as JAX derives it, or JAX_COORDINATOR_PORT);
4. Open MPI (`mpirun`: OMPI_COMM_WORLD_SIZE / _RANK; the coordinator is the launcher's
   address in OMPI_MCA_orte_hnp_uri on a port derived from its job id, as JAX derives it).

One process (nothing set, or a count of 1) is not distributed: `initialize` does nothing.
Under SLURM / Open MPI with several tasks on one node each task sees one GPU (its local rank);
with one task per node it sees all of the node's GPUs. Every mistake (an id out of range, a
count without a coordinator, a malformed HOST:PORT, an unreachable coordinator) is a
`UserError` whose one line names the option or variable it came from.
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import sys
from collections.abc import Mapping
from typing import NoReturn

from bodiff_jax.errors import UserError

__all__ = [
    "DEFAULT_HEARTBEAT_TIMEOUT_S",
    "DEFAULT_INIT_TIMEOUT_S",
    "DistributedOptions",
    "DistributedSettings",
    "PeerLostError",
    "exit_lost",
    "initialize",
    "is_peer_failure",
    "resolve",
]

DEFAULT_INIT_TIMEOUT_S = 300  # JAX's own default: processes of a job may start minutes apart
DEFAULT_HEARTBEAT_TIMEOUT_S = 100  # JAX's own default: a silent process is dead after this


@dataclasses.dataclass(frozen=True)
class DistributedOptions:
    """What the command line said (None: not given)."""

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    init_timeout_s: int = DEFAULT_INIT_TIMEOUT_S
    heartbeat_timeout_s: int = DEFAULT_HEARTBEAT_TIMEOUT_S


@dataclasses.dataclass(frozen=True)
class DistributedSettings:
    """The resolved settings. `source` says where each value came from (an option such as
    "--process-id" or a variable such as "SLURM_PROCID"), for messages."""

    coordinator: str | None  # HOST:PORT of process 0's coordination service
    num_processes: int
    process_id: int
    local_device_ids: tuple[int, ...] | None = None  # None: all of this host's devices
    init_timeout_s: int = DEFAULT_INIT_TIMEOUT_S
    heartbeat_timeout_s: int = DEFAULT_HEARTBEAT_TIMEOUT_S
    launcher: str = "none"  # "options", "jax", "slurm", "openmpi" or "none"
    source: tuple[tuple[str, str], ...] = ()  # (("coordinator", "--coordinator"), ...)

    @property
    def distributed(self) -> bool:
        return self.num_processes > 1

    def origin(self, field: str) -> str:
        return dict(self.source).get(field, field)

    def describe(self) -> str:
        if not self.distributed:
            return "one process"
        return (f"process {self.process_id} of {self.num_processes} (coordinator "
                f"{self.coordinator}; from {self.launcher})")


class PeerLostError(RuntimeError):
    """A collective with the other training processes failed: one of them stopped."""


_PEER_FAILURE = re.compile(
    r"gloo|connection reset|connection closed|socket closed|broken pipe|heartbeat|"
    r"unavailable|coordination service|peer", re.IGNORECASE)


def is_peer_failure(err: BaseException) -> bool:
    """Whether an exception raised by a JAX computation of a multi-process run says that
    another process is gone (the collectives' transport or the coordination service)."""
    return bool(_PEER_FAILURE.search(f"{type(err).__name__}: {err}"))


def exit_lost(prog: str, err: PeerLostError) -> NoReturn:
    """One "prog: error: ..." line on stderr and exit status 1 at once. After a peer is lost
    the distributed runtime's shutdown (run at interpreter exit) would wait for it and then
    abort with a native stack trace; nothing is left to save (the loop closed its files)."""
    print(f"{prog}: error: {' '.join(str(err).split())}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(1)


# ---------------------------------------------------------------------------------------------
# Resolution (pure)


def _int(text: str, where: str) -> int:
    try:
        return int(str(text).strip())
    except ValueError:
        raise UserError(f"{where}: expected an integer, got {text!r}") from None


def _first_host(nodelist: str) -> str:
    """The first host of a SLURM hostlist: 'node[003-005,9],gpu1' -> 'node003'."""
    head, depth = nodelist.strip(), 0
    for i, ch in enumerate(head):
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            head = head[:i]
            break
    if "[" not in head:
        return head
    prefix, rest = head.split("[", 1)
    first = re.split(r"[,\-\]]", rest, maxsplit=1)[0]
    return prefix + first + (rest.split("]", 1)[1] if "]" in rest else "")


def _slurm(environ: Mapping[str, str]) -> dict[str, tuple[object, str]] | None:
    """{field: (value, variable)} of a SLURM job step, or None outside one."""
    if "SLURM_JOB_ID" not in environ or "SLURM_STEP_NODELIST" not in environ \
            or "SLURM_PROCID" not in environ:
        return None
    count_var = next((v for v in ("SLURM_STEP_NUM_TASKS", "SLURM_NTASKS") if v in environ), None)
    if count_var is None:
        return None
    port_var = "JAX_COORDINATOR_PORT" if "JAX_COORDINATOR_PORT" in environ else "SLURM_JOB_ID"
    job = _int(environ["SLURM_JOB_ID"], "SLURM_JOB_ID")
    port = (_int(environ[port_var], port_var) if port_var == "JAX_COORDINATOR_PORT"
            else job % 2**12 + (65535 - 2**12 + 1))  # JAX's own choice for SLURM
    out: dict[str, tuple[object, str]] = {
        "coordinator": (f"{_first_host(environ['SLURM_STEP_NODELIST'])}:{port}",
                        "SLURM_STEP_NODELIST"),
        "num_processes": (_int(environ[count_var], count_var), count_var),
        "process_id": (_int(environ["SLURM_PROCID"], "SLURM_PROCID"), "SLURM_PROCID"),
    }
    nodes = environ.get("SLURM_STEP_NUM_NODES") or environ.get("SLURM_NNODES")
    if "SLURM_LOCALID" in environ and nodes is not None:
        n_nodes = max(_int(nodes, "SLURM_STEP_NUM_NODES"), 1)
        out["local_rank"] = (_int(environ["SLURM_LOCALID"], "SLURM_LOCALID"), "SLURM_LOCALID")
        out["tasks_per_node"] = (-(-int(out["num_processes"][0]) // n_nodes), count_var)
    return out


def _openmpi(environ: Mapping[str, str]) -> dict[str, tuple[object, str]] | None:
    if "OMPI_COMM_WORLD_SIZE" not in environ or "OMPI_COMM_WORLD_RANK" not in environ:
        return None
    out: dict[str, tuple[object, str]] = {
        "num_processes": (_int(environ["OMPI_COMM_WORLD_SIZE"], "OMPI_COMM_WORLD_SIZE"),
                          "OMPI_COMM_WORLD_SIZE"),
        "process_id": (_int(environ["OMPI_COMM_WORLD_RANK"], "OMPI_COMM_WORLD_RANK"),
                       "OMPI_COMM_WORLD_RANK"),
    }
    uri = environ.get("OMPI_MCA_orte_hnp_uri")
    if uri:
        match = re.search(r"tcp://(.+?)[,:]|tcp6://\[(.+?)[,\]]", uri)
        if match is not None:
            if "JAX_COORDINATOR_PORT" in environ:
                port = _int(environ["JAX_COORDINATOR_PORT"], "JAX_COORDINATOR_PORT")
            else:  # JAX's own choice for Open MPI
                job = _int(uri.split(".", 1)[0], "OMPI_MCA_orte_hnp_uri") // 2**12
                port = job % 2**12 + (65535 - 2**12 + 1)
            host = next(g for g in match.groups() if g is not None)
            out["coordinator"] = (f"{host}:{port}", "OMPI_MCA_orte_hnp_uri")
    if "OMPI_COMM_WORLD_LOCAL_RANK" in environ and "OMPI_COMM_WORLD_LOCAL_SIZE" in environ:
        out["local_rank"] = (_int(environ["OMPI_COMM_WORLD_LOCAL_RANK"],
                                  "OMPI_COMM_WORLD_LOCAL_RANK"), "OMPI_COMM_WORLD_LOCAL_RANK")
        out["tasks_per_node"] = (_int(environ["OMPI_COMM_WORLD_LOCAL_SIZE"],
                                      "OMPI_COMM_WORLD_LOCAL_SIZE"), "OMPI_COMM_WORLD_LOCAL_SIZE")
    return out


def check_address(address: str, where: str) -> tuple[str, int]:
    """(host, port) of 'HOST:PORT' ('[::1]:PORT' for IPv6), or a UserError naming `where`."""
    host, sep, port_text = address.strip().rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise UserError(f"{where} {address!r}: expected HOST:PORT (e.g. 10.0.0.1:1234, a port "
                        "in 1..65535)")
    return host, int(port_text)


def resolve(options: DistributedOptions | None = None,
            environ: Mapping[str, str] | None = None) -> DistributedSettings:
    """The settings of this process from the command line and `environ` (see the module
    docstring for the order). Raises UserError naming the option or variable at fault."""
    options = options or DistributedOptions()
    environ = {} if environ is None else environ
    for name, value in (("--init-timeout-s", options.init_timeout_s),
                        ("--heartbeat-timeout-s", options.heartbeat_timeout_s)):
        if value < 1:
            raise UserError(f"{name} must be >= 1, got {value}")
    cluster, launcher = None, "none"
    if (found := _slurm(environ)) is not None:
        cluster, launcher = found, "slurm"
    elif (found := _openmpi(environ)) is not None:
        cluster, launcher = found, "openmpi"
    jax_env: dict[str, tuple[object, str]] = {}
    if environ.get("JAX_COORDINATOR_ADDRESS"):
        jax_env["coordinator"] = (environ["JAX_COORDINATOR_ADDRESS"], "JAX_COORDINATOR_ADDRESS")
    for field, var in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if environ.get(var, "").strip():
            jax_env[field] = (_int(environ[var], var), var)
    given = {f: (getattr(options, f), flag) for f, flag in (
        ("coordinator", "--coordinator"), ("num_processes", "--num-processes"),
        ("process_id", "--process-id")) if getattr(options, f) is not None}

    values: dict[str, object] = {}
    source: dict[str, str] = {}
    for field in ("coordinator", "num_processes", "process_id"):
        for layer in (given, jax_env, cluster or {}):
            if field in layer:
                values[field], source[field] = layer[field]
                break
    if given:
        launcher = "options"
    elif jax_env and launcher == "none":
        launcher = "jax"

    n = values.get("num_processes")
    if n is None:
        if "coordinator" in values or "process_id" in values:
            what = source.get("coordinator") or source["process_id"]
            raise UserError(f"{what} given without the number of processes: pass "
                            "--num-processes N (or set JAX_NUM_PROCESSES)")
        return DistributedSettings(None, 1, 0, init_timeout_s=options.init_timeout_s,
                                   heartbeat_timeout_s=options.heartbeat_timeout_s)
    if not isinstance(n, int) or n < 1:
        raise UserError(f"{source['num_processes']} must be >= 1, got {n}")
    pid = values.get("process_id")
    if pid is None:
        if n > 1:
            raise UserError(f"{source['num_processes']} {n} given without this process's id: "
                            f"pass --process-id I (0 <= I < {n}; or set JAX_PROCESS_ID)")
        pid = 0
    if not 0 <= int(pid) < n:
        raise UserError(f"{source['process_id']} {pid}: must be in 0..{n - 1} "
                        f"({source['num_processes']} {n}: ids 0 to {n - 1})")
    coordinator = values.get("coordinator")
    if n > 1 and coordinator is None:
        raise UserError(f"{source['num_processes']} {n} needs the coordinator: pass "
                        "--coordinator HOST:PORT (process 0's address and a free port; or set "
                        "JAX_COORDINATOR_ADDRESS)")
    if coordinator is not None:
        check_address(str(coordinator), source["coordinator"])
    local_ids = None
    if cluster is not None and "local_rank" in cluster and launcher != "options":
        rank, per_node = int(cluster["local_rank"][0]), int(cluster["tasks_per_node"][0])
        visible = environ.get("CUDA_VISIBLE_DEVICES", "")
        one_visible = bool(visible) and "," not in visible
        if per_node > 1 and not one_visible:  # several tasks per node: one GPU each
            local_ids = (rank,)
    return DistributedSettings(
        coordinator=None if n == 1 else str(coordinator), num_processes=int(n),
        process_id=int(pid), local_device_ids=local_ids,
        init_timeout_s=options.init_timeout_s, heartbeat_timeout_s=options.heartbeat_timeout_s,
        launcher=launcher, source=tuple(sorted(source.items())))


# ---------------------------------------------------------------------------------------------
# Starting JAX's distributed runtime


def _check_port_free(host: str, port: int, where: str, address: str) -> None:
    """Process 0 binds the coordinator's port: one that another program listens on is a
    UserError now rather than an abort inside JAX."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("::" if ":" in host else "", port))
        except OSError as err:
            raise UserError(f"{where} {address}: port {port} cannot be opened on this host "
                            f"(process 0 is the coordinator): {err.strerror or err}") from None


def _watchdog(seconds: float, line: str):
    """A daemon timer that prints `line` on stderr and ends the process with status 2 after
    `seconds`, unless cancelled: JAX's own connect ends a failed wait with a native abort
    (a stack trace) rather than an exception."""
    import threading

    def fire():
        print(line, file=sys.stderr, flush=True)
        os._exit(2)

    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    timer.start()
    return timer


def initialize(settings: DistributedSettings, prog: str = "bodiff") -> bool:
    """jax.distributed.initialize with `settings` (nothing for one process, or when it already
    ran); returns whether this process is part of a multi-process run. An unresolvable host
    or, on process 0, a port in use raise UserError naming the option or variable; a
    coordinator that cannot be reached, or processes that do not all connect, within
    settings.init_timeout_s end the process with one "prog: error: ..." line and status 2
    (the wait happens inside JAX, which cannot be interrupted)."""
    import jax

    if jax.distributed.is_initialized():
        return jax.process_count() > 1
    if not settings.distributed:
        return False
    where = settings.origin("coordinator")
    host, port = check_address(settings.coordinator, where)
    try:
        socket.getaddrinfo(host, port)
    except OSError as err:
        raise UserError(f"{where} {settings.coordinator}: cannot resolve host {host!r} "
                        f"({err})") from None
    if settings.process_id == 0:
        _check_port_free(host, port, where, settings.coordinator)
        why = (f"not all {settings.num_processes} processes "
               f"({settings.origin('num_processes')} {settings.num_processes}) connected to "
               f"it within {settings.init_timeout_s} s")
    else:
        why = (f"the coordinator (process 0) was not reachable within "
               f"{settings.init_timeout_s} s")
    line = (f"{prog}: error: {where} {settings.coordinator}: {why} (this is process "
            f"{settings.process_id}; --init-timeout-s sets the wait)")
    if jax.config.jax_cpu_collectives_implementation is None:  # older JAX: no CPU collectives
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    timer = _watchdog(settings.init_timeout_s, line)
    try:
        jax.distributed.initialize(
            coordinator_address=settings.coordinator, num_processes=settings.num_processes,
            process_id=settings.process_id,
            local_device_ids=(list(settings.local_device_ids)
                              if settings.local_device_ids is not None else None),
            cluster_detection_method="deactivate",
            initialization_timeout=settings.init_timeout_s + 60,  # the watchdog goes first
            heartbeat_timeout_seconds=settings.heartbeat_timeout_s)
    except Exception as err:  # noqa: BLE001 - the runtime's errors are not typed
        raise UserError(line.split(": error: ", 1)[1] + ": "
                        + " ".join(str(err).split())[:300]) from None
    finally:
        timer.cancel()
    return True
