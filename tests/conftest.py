"""Shared fixtures: an isolated ROS environment and processes cleaned up by PID."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from netwatch import RtpsWatch, interfaces

from sftb_sim.rosutil import apply_network_defaults
from sftb_sim.supervise import ProcessGroup

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"

# The test process's own participants run with the project's defaults too (Fast DDS reads
# its profiles file once, when the process creates its first participant).
apply_network_defaults()

# One DDS domain per test session, so concurrent runs on a machine don't see each other.
SESSION_DOMAIN_ID = str(random.Random(os.getpid()).randrange(100, 200))


@pytest.fixture(scope="session", autouse=True)
def loopback_guard() -> Iterator[RtpsWatch | None]:
    """Fail the session if any DDS packet crosses a non-loopback interface during it.

    Needs the privilege to open packet sockets (root or CAP_NET_RAW); without it the
    guard is None and ``test_network.py`` says the capture was unavailable.
    """
    try:
        watch = RtpsWatch([name for name in interfaces() if name != "lo"])
    except PermissionError:
        yield None
        return
    yield watch
    watch.stop()
    if leaked := watch.left_loopback():
        pytest.fail(f"RTPS packets crossed a non-loopback interface during the tests: {leaked}")


@pytest.fixture(scope="session")
def ros_env() -> dict[str, str]:
    """Environment for ROS processes: own domain, discovery on the loopback only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = SESSION_DOMAIN_ID
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Processes(ProcessGroup):
    """Start processes for one test and end every one of them by PID afterwards (stdout
    and stderr captured as text unless a ``log`` file is given)."""

    def python(self, *args: str, **kwargs) -> subprocess.Popen:
        """Start a Python script of the test suite (or ``-m module``) with this interpreter."""
        return self.start(sys.executable, *args, **kwargs)

    def stop_all(self, dump_stacks: bool = False) -> None:
        super().stop_all(dump_stacks)
        for proc in self.started:
            # Shown by pytest for a failing test: what each process said last.
            err = proc.stderr.read() if proc.stderr and not proc.stderr.closed else ""
            print(f"--- {' '.join(proc.args)} (exit {proc.returncode}) ---\n{err[-4000:]}")
        self.close_pipes()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the test item (``item.rep_call``): the ``procs`` fixture
    asks it whether the test failed."""
    report = yield
    setattr(item, f"rep_{report.when}", report)
    return report


@pytest.fixture
def procs(ros_env: dict[str, str], request) -> Iterator[Processes]:
    """Processes started by a test, ended by PID when it finishes (pass or fail); after a
    failure each one still running prints its threads' stacks first."""
    group = Processes(ros_env)
    try:
        yield group
    finally:
        report = getattr(request.node, "rep_call", None)
        group.stop_all(dump_stacks=report is not None and report.failed)


@pytest.fixture
def ros_node(ros_env: dict[str, str]):
    """An rclpy node in the test process, on the session's domain (loopback discovery)."""
    import rclpy
    from rclpy.context import Context

    # rclpy.init(domain_id=...) is not honoured by these wheels: use the environment.
    os.environ["ROS_DOMAIN_ID"] = ros_env["ROS_DOMAIN_ID"]
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("sftb_test_driver", context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def spin_until(node, predicate, timeout_s: float = 30.0, what: str = "a condition") -> None:
    """Spin ``node`` until ``predicate()`` holds; fail the test after ``timeout_s``."""

    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    deadline = time.monotonic() + timeout_s
    try:
        while not predicate():
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.remove_node(node)
