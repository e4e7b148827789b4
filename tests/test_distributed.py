"""Training over several processes: the settings (pure: options and environment variables),
the one-line user errors of `bodiff train`, and real CPU processes on localhost (JAX's gloo
collectives, one device each) against one process with two devices: the same losses and
parameters, a one-process resume of a two-process checkpoint, and a clear exit of the
survivor when its peer is killed. One pair of worker processes serves the module (see
`Pair`): ~100 s in all on two cores loaded by other jobs (load average 11), ~80 s at 9; the
workers train a linear model under the tiny config (see distributed_worker.py).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from distributed_worker import linear_model
from test_train import MemorySplit, tiny_config

from bodiff_jax.training import distributed as D
from bodiff_jax.training import train
from bodiff_jax.commands import train as train_cmd
from bodiff_jax.errors import UserError

TESTS_DIR = Path(__file__).parent
REPO = TESTS_DIR.parent
WORKER = TESTS_DIR / "distributed_worker.py"
K = 3  # steps of the two-process run

# ---------------------------------------------------------------------------------------------
# resolve(options, environ): pure

SLURM = {"SLURM_JOB_ID": "4242", "SLURM_STEP_NODELIST": "gpu[07-08,11],cpu1",
         "SLURM_STEP_NUM_TASKS": "6", "SLURM_PROCID": "4", "SLURM_LOCALID": "1",
         "SLURM_STEP_NUM_NODES": "3", "SLURM_NTASKS": "12"}
OMPI = {"OMPI_COMM_WORLD_SIZE": "4", "OMPI_COMM_WORLD_RANK": "3",
        "OMPI_COMM_WORLD_LOCAL_RANK": "1", "OMPI_COMM_WORLD_LOCAL_SIZE": "2",
        "OMPI_MCA_orte_hnp_uri": "1234567890.0;tcp://10.1.2.3,192.168.0.1:40000"}


def test_nothing_set_is_one_process():
    s = D.resolve(D.DistributedOptions(), {})
    assert (s.distributed, s.num_processes, s.process_id, s.coordinator) == (False, 1, 0, None)
    s = D.resolve(D.DistributedOptions(num_processes=1), {})  # a count of one: not distributed
    assert not s.distributed and s.launcher == "options"


def test_options_win_over_jax_variables_and_the_cluster():
    env = {**SLURM, "JAX_COORDINATOR_ADDRESS": "jaxhost:2000", "JAX_NUM_PROCESSES": "3",
           "JAX_PROCESS_ID": "2"}
    s = D.resolve(D.DistributedOptions(coordinator="opt:1000", num_processes=2,
                                       process_id=1), env)
    assert (s.coordinator, s.num_processes, s.process_id) == ("opt:1000", 2, 1)
    assert s.launcher == "options" and s.local_device_ids is None
    s = D.resolve(D.DistributedOptions(process_id=0), env)  # the rest from JAX's variables
    assert (s.coordinator, s.num_processes, s.process_id) == ("jaxhost:2000", 3, 0)
    assert s.origin("num_processes") == "JAX_NUM_PROCESSES"
    assert s.origin("process_id") == "--process-id"


def test_slurm_step():
    s = D.resolve(None, SLURM)
    port = 4242 % 4096 + 65535 - 4096 + 1  # what JAX derives from the job id
    assert (s.coordinator, s.num_processes, s.process_id) == (f"gpu07:{port}", 6, 4)
    assert s.launcher == "slurm" and s.origin("num_processes") == "SLURM_STEP_NUM_TASKS"
    assert s.local_device_ids == (1,)  # two tasks per node: one GPU each
    one_per_node = {**SLURM, "SLURM_STEP_NUM_TASKS": "3", "SLURM_PROCID": "2",
                    "SLURM_LOCALID": "0", "JAX_COORDINATOR_PORT": "5555"}
    s = D.resolve(None, one_per_node)
    assert s.coordinator == "gpu07:5555" and s.local_device_ids is None  # all the node's GPUs
    # a batch script or salloc shell (no job step) is not a distributed launch
    no_step = {k: v for k, v in SLURM.items() if k != "SLURM_STEP_NODELIST"}
    assert not D.resolve(None, no_step).distributed


@pytest.mark.parametrize(("nodelist", "first"), [
    ("node001", "node001"), ("a,b", "a"), ("node[003-005,9],gpu1", "node003"),
    ("rack[2,4]-ib,x", "rack2-ib")])
def test_slurm_first_host(nodelist, first):
    env = {**SLURM, "SLURM_STEP_NODELIST": nodelist}
    assert D.resolve(None, env).coordinator.rsplit(":", 1)[0] == first


def test_open_mpi():
    s = D.resolve(None, OMPI)
    port = (1234567890 // 4096) % 4096 + 65535 - 4096 + 1
    assert (s.coordinator, s.num_processes, s.process_id) == (f"10.1.2.3:{port}", 4, 3)
    assert s.launcher == "openmpi" and s.local_device_ids == (1,)
    # Open MPI 5 (PMIx) has no hnp uri: the coordinator must come from the options
    pmix = {k: v for k, v in OMPI.items() if k != "OMPI_MCA_orte_hnp_uri"}
    with pytest.raises(UserError, match="OMPI_COMM_WORLD_SIZE 4 needs the coordinator: pass "
                                        "--coordinator"):
        D.resolve(None, pmix)
    s = D.resolve(D.DistributedOptions(coordinator="head:1234"), pmix)
    assert (s.coordinator, s.process_id) == ("head:1234", 3)


@pytest.mark.parametrize(("options", "env", "message"), [
    (dict(coordinator="h:1", num_processes=2, process_id=2), {},
     r"^--process-id 2: must be in 0\.\.1 \(--num-processes 2"),
    (dict(coordinator="h:1", num_processes=2, process_id=-1), {}, r"^--process-id -1: must be"),
    (dict(num_processes=2, process_id=0), {}, r"^--num-processes 2 needs the coordinator"),
    (dict(coordinator="h:1", num_processes=2), {}, r"^--num-processes 2 given without this "
                                                   r"process's id: pass --process-id"),
    (dict(coordinator="h:1"), {}, r"^--coordinator given without the number of processes"),
    (dict(coordinator="h", num_processes=2, process_id=0), {},
     r"^--coordinator 'h': expected HOST:PORT"),
    (dict(coordinator="h:99999", num_processes=2, process_id=0), {}, r"expected HOST:PORT"),
    (dict(num_processes=0), {}, r"^--num-processes must be >= 1, got 0"),
    (dict(heartbeat_timeout_s=0), {}, r"^--heartbeat-timeout-s must be >= 1"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "5"},
     r"^JAX_PROCESS_ID 5: must be in 0\.\.1 \(JAX_NUM_PROCESSES 2"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two"},
     r"^JAX_NUM_PROCESSES: expected an integer, got 'two'"),
])
def test_mistakes_name_the_option_or_variable(options, env, message):
    with pytest.raises(UserError, match=message):
        D.resolve(D.DistributedOptions(**options), env)


def test_peer_failures_are_told_from_other_errors():
    assert D.is_peer_failure(ValueError("UNKNOWN: Gloo all-reduce failed: [pair.cc:538] Read "
                                        "error [127.0.0.1]:8096: Connection reset by peer"))
    assert D.is_peer_failure(RuntimeError("UNAVAILABLE: Task 1 heartbeat timeout"))
    assert not D.is_peer_failure(ValueError("operands could not be broadcast together"))


# ---------------------------------------------------------------------------------------------
# bodiff train: user errors are one line, before any work


def test_cli_wrong_process_id_is_one_line(tmp_path, capsys):
    code = train_cmd.main(["--config", "tiny", "--workdir", str(tmp_path / "wd"),
                           "--coordinator", "127.0.0.1:1234", "--num-processes", "2",
                           "--process-id", "2"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("bodiff train: error: --process-id 2: must be in 0..1") and \
        "\n" not in err
    assert not (tmp_path / "wd").exists()  # refused before anything was written


def test_cli_unresolvable_coordinator_is_one_line(tmp_path, capsys):
    code = train_cmd.main(["--config", "tiny", "--workdir", str(tmp_path / "wd"),
                           "--coordinator", "no-such-host.invalid:1234", "--num-processes",
                           "2", "--process-id", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1].startswith("bodiff train: error: --coordinator no-such-host.invalid:1234: "
                              "cannot resolve host")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env_with(devices: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_", "SLURM_", "OMPI_")) and "proxy" not in k.lower()}
    return dict(env, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
                JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))


def test_cli_unreachable_coordinator_is_one_line_within_the_timeout(tmp_path):
    port = free_port()  # nobody listens there
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "bodiff_jax", "train", "--config", "tiny", "--workdir",
         str(tmp_path / "wd"), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
         "--process-id", "1", "--init-timeout-s", "2"],
        cwd=REPO, env=env_with(1), capture_output=True, text=True, timeout=120, check=False)
    elapsed = time.monotonic() - t0
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("bodiff train:")]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert lines and lines[-1].startswith(
        f"bodiff train: error: --coordinator 127.0.0.1:{port}: the coordinator (process 0) "
        "was not reachable within 2 s"), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "stack trace" not in proc.stderr
    assert elapsed < 60


def test_coordinator_port_in_use_is_a_user_error():
    with socket.socket() as busy:
        busy.bind(("", 0))
        busy.listen()
        port = busy.getsockname()[1]
        settings = D.resolve(D.DistributedOptions(coordinator=f"127.0.0.1:{port}",
                                                  num_processes=2, process_id=0), {})
        with pytest.raises(UserError, match=rf"^--coordinator 127.0.0.1:{port}: port {port} "
                                            "cannot be opened on this host"):
            D.initialize(settings)


# ---------------------------------------------------------------------------------------------
# Real processes


def start_workers(runs: list[list[str]], *, heartbeat_s: int = 100, log_dir: Path):
    """Two worker processes (one CPU device each) on a fresh localhost port."""
    port = free_port()
    procs = []
    for pid in range(2):
        cmd = [sys.executable, str(WORKER), "--coordinator", f"127.0.0.1:{port}",
               "--num-processes", "2", "--process-id", str(pid),
               "--heartbeat-timeout-s", str(heartbeat_s)]
        for run in runs:
            cmd += ["--run", *run]
        out = open(log_dir / f"worker{pid}.out", "w")  # noqa: SIM115 - closed by finish()
        err = open(log_dir / f"worker{pid}.err", "w")  # noqa: SIM115
        procs.append((subprocess.Popen(cmd, cwd=REPO, env=env_with(1), stdout=out,
                                       stderr=err), out, err))
    return procs


def finish(procs, timeout: float) -> list[tuple[int, str, str]]:
    """(returncode, stdout, stderr) of each; a process still running at the deadline is
    killed and the test fails."""
    results = []
    deadline = time.monotonic() + timeout
    for proc, out, err in procs:
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 1))
        except subprocess.TimeoutExpired:
            for p, _, _ in procs:
                p.kill()
            pytest.fail(f"a worker still ran after {timeout} s")
        out.close()
        err.close()
        results.append((proc.returncode, Path(out.name).read_text(), Path(err.name).read_text()))
    return results


def losses(workdir: Path, partial: bool = False) -> dict[int, float]:
    """step -> loss of metrics.jsonl; partial: of a file being written (a last line cut)."""
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    if partial:
        lines = lines[:-1]
    records = [json.loads(ln) for ln in lines]
    return {r["step"]: r["loss"] for r in records if "loss" in r}


def leaves(path: Path) -> list[np.ndarray]:
    with np.load(path) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files))]


def assert_params_close(a: Path, b: Path, atol: float = 1e-5):
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb) and len(la) > 0
    worst = max(float(np.max(np.abs(x - y))) for x, y in zip(la, lb, strict=True))
    assert worst <= atol, f"{a.name} vs {b.name}: max |diff| {worst}"


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


class Pair:
    """The two worker processes of the module, run once: K steps in `two`, then a budgeted
    run in `budget`, then an endless run in `endless` (its process 1 is killed by a test)."""

    def __init__(self, root: Path):
        self.root = root
        self.two, self.budget, self.endless = root / "two", root / "budget", root / "endless"
        self.procs = start_workers([[str(self.two), str(K), str(root / "two.npz")],
                                    [str(self.budget), "100000:4", str(root / "budget.npz")],
                                    [str(self.endless), "100000", str(root / "never.npz")]],
                                   heartbeat_s=5, log_dir=root)
        self.results = None

    def wait_until_endless_trains(self, timeout: float = 150) -> None:
        """Bounded poll of the file the trainer writes (no event to wait on across
        processes): the endless run has logged 3 steps."""
        deadline = time.monotonic() + timeout
        metrics = self.endless / "metrics.jsonl"
        while not (metrics.is_file() and len(losses(self.endless, partial=True)) >= 3):
            assert all(p.poll() is None for p, _, _ in self.procs), (
                "a worker stopped early:\n" + (self.root / "worker0.err").read_text()[-3000:]
                + (self.root / "worker1.err").read_text()[-3000:])
            assert time.monotonic() < deadline, "the two processes never reached the 3rd run"
            time.sleep(0.2)

    def kill_one_and_finish(self) -> float:
        """SIGKILL process 1, wait for both; the seconds process 0 took to exit."""
        if self.results is None:
            self.wait_until_endless_trains()
            self.procs[1][0].send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            self.results = finish(self.procs, timeout=60)
            self.exit_s = time.monotonic() - killed_at
        return self.exit_s

    def close(self) -> None:
        for p, out, err in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            out.close()
            err.close()


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    pair = Pair(tmp_path_factory.mktemp("pair"))
    yield pair
    pair.close()


def test_two_processes_budget_ends_both_at_one_step_and_a_killed_peer_ends_the_other(pair):
    exit_s = pair.kill_one_and_finish()
    (rc0, out0, err0), (rc1, out1, err1) = pair.results
    assert rc1 == -signal.SIGKILL
    assert rc0 == 1, err0[-4000:]
    last = err0.strip().splitlines()[-1]
    assert last.startswith("distributed_worker: error: process 0 of 2: lost the other "
                           "training processes near step"), err0[-4000:]
    assert exit_s < 45
    # the budgeted run: the processes' clocks differ, process 0's decides (the lr schedule
    # laid over the steps the budget fits, the last step): both stop at the same step
    done = [[ln for ln in out.splitlines() if ln.startswith("DONE")] for out in (out0, out1)]
    assert len(done[0]) == 2 and done[0] == done[1], done
    assert int(done[0][1].split()[1]) > 4  # past the estimate's first steps
    # logs from process 0 only
    assert f"DONE {K}" in out0 and "over 2 processes; global batch 16" in out0
    assert "[train]" not in out1 and "[checkpoint]" not in err1


def test_two_processes_train_as_one_and_resume_on_one(pair, tmp_path, capsys):
    pair.kill_one_and_finish()  # the pair's CPU time is not shared with the runs below
    two, ref = pair.two, tmp_path / "ref"
    # one process, two devices: the same global batch of 16 windows at every step; then the
    # two-process workdir resumed by one process
    proc = subprocess.run(
        [sys.executable, str(WORKER), "--run", str(ref), str(K), str(tmp_path / "refK.npz"),
         "--run", str(ref), str(K + 2), str(tmp_path / "ref.npz"),
         "--run", str(two), str(K + 2), str(tmp_path / "resumed.npz")],
        cwd=REPO, env=env_with(2), capture_output=True, text=True, timeout=150, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert f"resumed from step {K} ({two / 'checkpoints' / str(K)})" in proc.stdout

    l_two, l_ref = losses(two), losses(ref)
    assert sorted(l_two) == list(range(1, K + 3))  # every step once, across the two runs
    np.testing.assert_allclose([l_two[s] for s in range(1, K + 1)],
                               [l_ref[s] for s in range(1, K + 1)], rtol=1e-5, atol=0)
    assert_params_close(pair.root / "two.npz", tmp_path / "refK.npz")
    assert_params_close(tmp_path / "resumed.npz", tmp_path / "ref.npz")
    np.testing.assert_allclose(l_two[K + 2], l_ref[K + 2], rtol=1e-5, atol=0)
    # the replicated state is written once, not once per process
    step_two, step_ref = two / "checkpoints" / str(K), ref / "checkpoints" / str(K)
    assert (step_two / "bodiff_manifest.json").is_file()
    assert dir_bytes(step_two / "params") < 1.3 * dir_bytes(step_ref / "params")

    # and on this process's devices (one, unless XLA_FLAGS says otherwise): another global batch
    init_fn, loss_fn = linear_model()
    cfg = tiny_config(warmup_steps=0, num_steps=K + 3, log_every=1, ckpt_every=1000)
    capsys.readouterr()
    state = train.train_and_evaluate(cfg, two, splits=(MemorySplit(), None), loss_fn=loss_fn,
                                     init_fn=init_fn)
    out = capsys.readouterr().out
    assert int(state.step) == K + 3 and f"resumed from step {K + 2}" in out
    if jax.device_count() != 2:
        assert (f"the checkpoint was trained with a global batch of 16, this run's is "
                f"{8 * jax.device_count()}") in out
    assert sorted(losses(two)) == list(range(1, K + 4))
