"""Start a group of the project's processes and end every one of them by PID.

The project's stand-in for ``ros2 launch``: ``sftb-up``, the demo, the tests and the benches
start nodes through :class:`ProcessGroup`. Each process runs in its own session, so that
stopping it (SIGINT, then SIGKILL after a grace time) ends whatever it started too. No rclpy.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

#: How long a process has to exit after SIGINT before it is killed [s].
STOP_GRACE_S = 5.0
#: How long the processes get to print their stacks after SIGUSR1 [s].
STACKS_S = 0.5


class ProcessGroup:
    """Processes started together and stopped together.

    Parameters
    ----------
    env : mapping
        Environment of every process (e.g. the ROS domain), unless a start gives its own.
    """

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        self.env = dict(os.environ if env is None else env)
        self.started: list[subprocess.Popen] = []
        self.logs: dict[int, Path] = {}  # pid -> its log file

    def start(self, *args: str, log: Path | None = None, **kwargs: Any) -> subprocess.Popen:
        """Start ``args`` in a session of its own.

        Parameters
        ----------
        *args
            The command and its arguments.
        log
            File for its stdout and stderr together (created, truncated); None: both are
            pipes in text mode, for the caller to read (or what ``stdout`` / ``stderr``
            say: a pipe nobody reads fills and blocks the process).
        **kwargs
            Further :class:`subprocess.Popen` arguments (``env``, ``cwd`` ...).
        """
        env = kwargs.pop("env", self.env)
        if log is None:
            streams: dict[str, Any] = {
                name: kwargs.pop(name, subprocess.PIPE) for name in ("stdout", "stderr")
            }
            proc = subprocess.Popen(
                list(args), env=env, text=True, start_new_session=True, **streams, **kwargs
            )
        else:
            log.parent.mkdir(parents=True, exist_ok=True)
            with open(log, "w") as out:
                proc = subprocess.Popen(
                    list(args), env=env, stdout=out, stderr=subprocess.STDOUT,
                    start_new_session=True, **kwargs,
                )  # fmt: skip
            self.logs[proc.pid] = log
        self.started.append(proc)
        return proc

    def exited(self) -> list[subprocess.Popen]:
        """The processes that have ended (in start order)."""
        return [p for p in self.started if p.poll() is not None]

    def log_tail(self, proc: subprocess.Popen, chars: int = 2000) -> str:
        """The end of ``proc``'s log file ("" without one)."""
        path = self.logs.get(proc.pid)
        if path is None or not path.is_file():
            return ""
        return path.read_text(errors="replace")[-chars:]

    def exit_report(self, proc: subprocess.Popen) -> str:
        """That ``proc`` exited, with its exit code and the end of its log."""
        return f"{' '.join(proc.args)} exited with {proc.returncode}:\n{self.log_tail(proc)}"

    def stop_all(self, dump_stacks: bool = False) -> None:
        """End every process still running (:meth:`stop`).

        Parameters
        ----------
        dump_stacks
            First ask each running process for its threads' stacks (SIGUSR1, which the
            project's nodes print to stderr): what a hung node was doing.
        """
        self.stop(self.started, dump_stacks)

    def stop(self, procs: Sequence[subprocess.Popen], dump_stacks: bool = False) -> None:
        """End ``procs`` (of this group): SIGINT to each one's session, SIGKILL after
        :data:`STOP_GRACE_S`; each one is waited for (no zombies, no stale DDS peers).

        Parameters
        ----------
        procs
            The processes to end, e.g. a recorder before the loop it records.
        dump_stacks
            As for :meth:`stop_all`.
        """
        running = [p for p in procs if p.poll() is None]
        if dump_stacks and running:
            for proc in running:
                _signal(proc, signal.SIGUSR1, group=False)
            time.sleep(STACKS_S)
        for proc in running:
            _signal(proc, signal.SIGINT)
        for proc in procs:
            try:
                proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                _signal(proc, signal.SIGKILL)
                proc.wait(timeout=STOP_GRACE_S)

    def close_pipes(self) -> None:
        """Close the pipes of the processes started without a log."""
        for proc in self.started:
            streams: Sequence[IO | None] = (proc.stdout, proc.stderr)
            for stream in streams:
                if stream is not None:
                    stream.close()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def _signal(proc: subprocess.Popen, signum: int, group: bool = True) -> None:
    """Send ``signum`` to ``proc``'s session (or the process alone); gone is fine."""
    try:
        if group:
            os.killpg(proc.pid, signum)
        else:
            os.kill(proc.pid, signum)
    except ProcessLookupError:
        pass
