"""The perturbation set of a trial, simulated in low-priority child processes, one per core.

Why child processes: the nominal trial must come back within half a second of a slider release,
while the perturbation set (17 more simulations of the same walk, DESIGN.md §5) takes a few seconds.
In threads of the server process the two would share one interpreter lock; in children niced to the
lowest priority the robustness runs only on CPU time nothing else wants. One child per core, each
running its share of the set serially: a run's per-tick Python (the controller, the measurements)
holds the interpreter lock about a third of the time, so two threads of one process wait on each
other (``benchmarks/bench_sim.py``, idle: 2.09–2.12 s wall for the 17 runs on two threads, 1.95–2.03 s
on two processes; on a loaded machine the threads' CPU grows more: 22 % over a serial loop at load 5).

A child is a fresh ``python -m tuner.sim.variant_runner`` (not a fork: forking a process that runs a
web server's threads can deadlock; not multiprocessing's spawn either, which re-imports the parent's
``__main__`` script). The children are kept for the session so their imports and model compile are
paid once. A set is dealt round-robin (variant ``j`` to child ``j mod n``), each share sent as one
pickled ``(gait, variants, planned torque peak)`` frame; each child answers its variants in order as
their runs end, and the parent hands the verdicts on in the set's order. When a newer trial supersedes
the set (or its reader stops early), the children still working on it are killed at once — freeing
the CPU for the new nominal trial — and fresh ones are started with the next set.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Generator, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from tuner.sim.robustness import POLL, Cancelled, check_workers, never

if TYPE_CHECKING:
    from tuner.gait import Gait
    from tuner.sim.metrics import Verdict
    from tuner.sim.model import ModelVariant

_HEADER = struct.Struct("!I")


class RobustnessChildError(RuntimeError):
    """The robustness child process failed (its message is shown in the panel)."""


def _write(stream: IO[bytes], obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    chunks = []
    while n:
        chunk = stream.read(n)
        if not chunk:
            raise EOFError("the robustness child closed its pipe")
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def _read(stream: IO[bytes]) -> Any:
    (size,) = _HEADER.unpack(_read_exact(stream, _HEADER.size))
    return pickle.loads(_read_exact(stream, size))


class ChildProcessRunner:
    """A :class:`~tuner.sim.robustness.VariantRunner` in low-priority child processes (``processes``;
    None for one per core), the ones still working killed if cancelled."""

    def __init__(self, processes: int | None = None) -> None:
        check_workers("processes", processes)
        self._processes = processes
        self._lock = threading.Lock()
        self._procs: list[subprocess.Popen[bytes]] = []
        self.restarts = 0
        """Sets whose children were killed because their work was superseded; count."""

    def start(self) -> None:
        """Start the children now (imports and model compile take about a second, at the lowest priority)."""
        with self._lock:
            self._procs = [proc for proc in self._procs if proc.poll() is None]
            root = str(Path(__file__).resolve().parents[2])
            path = os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH"))))
            env = {**os.environ, "PYTHONPATH": path}
            while len(self._procs) < (self._processes or os.cpu_count() or 1):
                self._procs.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "tuner.sim.variant_runner"],
                        stdin=subprocess.PIPE,
                        stdout=subprocess.PIPE,
                        env=env,
                        bufsize=0,
                    )
                )

    def verdicts(
        self,
        gait: Gait,
        variants: Sequence[ModelVariant],
        planned_torque_peak: float | None,
        cancelled: Cancelled,
    ) -> Generator[Verdict, None, None]:
        if not variants or cancelled():
            return
        self.start()
        with self._lock:
            procs = self._procs[: len(variants)]
        shares = [range(i, len(variants), len(procs)) for i in range(len(procs))]
        answered = [0] * len(procs)  # a child's share is done when all of it is answered, or it erred
        finished: dict[int, Verdict] = {}  # verdicts that came before an earlier variant's
        handed_on = 0
        replies: list[IO[bytes]] = []
        try:
            for proc, share in zip(procs, shares, strict=True):
                assert proc.stdin is not None and proc.stdout is not None
                _write(proc.stdin, (gait, tuple(variants[j] for j in share), planned_torque_peak))
                replies.append(proc.stdout)
            while handed_on < len(variants):
                # a dead child's pipe reads as its end (EOFError below)
                working = {replies[i]: i for i in range(len(procs)) if answered[i] < len(shares[i])}
                for stdout in select.select(list(working), [], [], POLL)[0]:
                    i = working[stdout]
                    status, value = _read(stdout)
                    if status != "ok":
                        answered[i] = len(shares[i])  # a child stops its share at its first error
                        raise RobustnessChildError(value)
                    finished[shares[i][answered[i]]] = value
                    answered[i] += 1
                while handed_on in finished:
                    yield finished.pop(handed_on)
                    handed_on += 1
                if cancelled():
                    return
        except (OSError, EOFError, pickle.UnpicklingError) as exc:
            raise RobustnessChildError(f"the robustness process died ({exc})") from exc
        finally:
            # cancelled, closed early or dead: the replies still to come are unwanted
            busy = [proc for i, proc in enumerate(procs) if answered[i] < len(shares[i])]
            if busy:
                self._kill(busy)

    def _kill(self, procs: list[subprocess.Popen[bytes]]) -> None:
        """Kill children whose work was superseded; the next set starts fresh ones (not now: the new
        nominal trial is being computed and should have the CPU)."""
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()
        self.restarts += 1

    def close(self) -> None:
        """Stop the children (a running simulation is abandoned)."""
        with self._lock:
            procs, self._procs = self._procs, []
        for proc in procs:
            if proc.poll() is None:
                assert proc.stdin is not None
                proc.stdin.close()
        for proc in procs:
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _exit_when_orphaned(fd: int) -> None:
    """Watchdog thread of the child: end the process when the parent's end of the request pipe ``fd``
    closes (the parent exited or was killed). Waiting for the next read instead would let an orphan
    finish its simulation first (seconds at the lowest priority) and die on a broken pipe."""
    poller = select.poll()
    poller.register(fd, select.POLLHUP | select.POLLERR)
    while True:
        for _fd, events in poller.poll():  # blocks, without the interpreter lock, until a hangup
            if events & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
                os._exit(0)


def _child() -> None:
    """The child: read (gait, variants, planned torque peak) frames; answer each variant, in order, with
    ("ok", verdict), or ("error", text) and no more for that set.

    The runs go one after another (:class:`~tuner.sim.robustness.ThreadRunner` with one thread: the
    parallelism is the parent's, one child per core). It ignores Ctrl-C (the terminal sends it to the
    whole process group) and exits when the parent closes the pipe — or dies, which closes it too: at
    once, even in the middle of a simulation (:func:`_exit_when_orphaned`), so a ``kill -9`` of the
    server leaves no child behind.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(19)  # before any thread starts: on Linux each thread inherits its creator's nice value
    threading.Thread(target=_exit_when_orphaned, args=(0,), name="orphan-watch", daemon=True).start()
    from tuner.sim import load_model
    from tuner.sim.model import ModelVariant
    from tuner.sim.robustness import ThreadRunner

    stdin = sys.stdin.buffer
    stdout = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything printed in here goes to stderr, never into the reply pipe
    load_model(ModelVariant())
    runner = ThreadRunner(1)
    while True:
        try:
            gait, variants, planned_torque_peak = _read(stdin)
        except EOFError:
            return
        stream = runner.verdicts(gait, variants, planned_torque_peak, never)
        done = 0
        try:
            for verdict in stream:
                _write(stdout, ("ok", verdict))
                done += 1
        except Exception as exc:  # reported to the panel by the parent
            _write(stdout, ("error", f"{variants[done].name}: {type(exc).__name__}: {exc}"))
        finally:
            stream.close()


if __name__ == "__main__":
    _child()
