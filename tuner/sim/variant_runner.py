"""The perturbation set of a trial, simulated in one low-priority child process.

Why a child process: the nominal trial must come back within half a second of a slider release,
while the perturbation set (17 more simulations of the same walk, DESIGN.md §5) takes a few seconds.
In a thread of the server process the two would share one interpreter lock and one core; in a child
process niced to the lowest priority the robustness runs only on CPU time nothing else wants.

The child is a fresh ``python -m tuner.sim.variant_runner`` (not a fork: forking a process that runs
a web server's threads can deadlock; not multiprocessing's spawn either, which re-imports the
parent's ``__main__`` script). It is kept for the session so its imports and model compile are paid
once. A set is sent as one pickled ``(gait, variants, planned torque peak)`` frame; the child runs it
on every core (:class:`~tuner.sim.robustness.ThreadRunner`) and answers each variant, in order, as
its run ends. When a newer trial supersedes the set (or its reader stops early), the child is killed
at once — freeing the CPU for the new nominal trial — and a new one is started with the next set.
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

from tuner.sim.robustness import POLL, Cancelled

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
    """A :class:`~tuner.sim.robustness.VariantRunner` in a low-priority child process, killed if cancelled."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        """Children killed because their work was superseded; count."""

    def start(self) -> None:
        """Start the child now (imports and model compile take about a second, at the lowest priority)."""
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                root = str(Path(__file__).resolve().parents[2])
                path = os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH"))))
                env = {**os.environ, "PYTHONPATH": path}
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "tuner.sim.variant_runner"],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    env=env,
                    bufsize=0,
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
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        answered = 0  # the set is finished when every variant is answered or the child reported an error
        try:
            _write(proc.stdin, (gait, tuple(variants), planned_torque_peak))
            while answered < len(variants):
                while not select.select([proc.stdout], [], [], POLL)[0]:
                    if cancelled():
                        return
                    if proc.poll() is not None:
                        break
                status, value = _read(proc.stdout)
                if status != "ok":
                    answered = len(variants)  # the child stops a set at its first error
                    raise RobustnessChildError(value)
                answered += 1
                yield value
        except (OSError, EOFError, pickle.UnpicklingError) as exc:
            raise RobustnessChildError(f"the robustness process died ({exc})") from exc
        finally:
            if answered < len(variants):  # cancelled, closed early or dead: its replies are unwanted
                self._kill(proc)

    def _kill(self, proc: subprocess.Popen[bytes]) -> None:
        """Kill a child whose work was superseded; the next run starts a fresh one (not now: the new
        nominal trial is being computed and should have the CPU)."""
        proc.kill()
        proc.wait()
        self.restarts += 1

    def close(self) -> None:
        """Stop the child (a running simulation is abandoned)."""
        with self._lock:
            proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            assert proc.stdin is not None
            proc.stdin.close()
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

    The runs go to a :class:`~tuner.sim.robustness.ThreadRunner` (one thread per core: ``mj_step``
    releases the interpreter lock). It ignores Ctrl-C (the terminal sends it to the whole process
    group) and exits when the parent closes the pipe — or dies, which closes it too: at once, even in
    the middle of a simulation (:func:`_exit_when_orphaned`), so a ``kill -9`` of the server leaves no
    child behind.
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
    runner = ThreadRunner()
    while True:
        try:
            gait, variants, planned_torque_peak = _read(stdin)
        except EOFError:
            return
        stream = runner.verdicts(gait, variants, planned_torque_peak, _never)
        done = 0
        try:
            for verdict in stream:
                _write(stdout, ("ok", verdict))
                done += 1
        except Exception as exc:  # reported to the panel by the parent
            _write(stdout, ("error", f"{variants[done].name}: {type(exc).__name__}: {exc}"))
        finally:
            stream.close()


def _never() -> bool:
    return False


if __name__ == "__main__":
    _child()
