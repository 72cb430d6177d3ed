"""Shared fixtures: an isolated ROS environment and processes cleaned up by PID.

The folder says the kind: ``tests/unit`` starts no ROS process, every test in ``tests/ros``
gets the ``ros`` marker here (its loops run on the wall clock: one at a time, except the
``sim_time`` ones, two at a time), and
``tests/support`` holds the fakes, peers and checks both use (on the path by pyproject).
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from configparser import ConfigParser
from pathlib import Path

import pytest
from netwatch import RtpsWatch, interfaces

from sftb_sim.rosutil import apply_network_defaults
from sftb_sim.supervise import ProcessGroup

ROOT = Path(__file__).resolve().parents[1]
SUPPORT = ROOT / "tests" / "support"
ROS_TESTS = ROOT / "tests" / "ros"

PACKAGES = ("sftb_sim", "sftb_controller", "sftb_optimizer")
"""The ament_python packages (under ``src``)."""


def console_scripts() -> dict[str, str]:
    """``command -> "module:function"`` of every console entry point the packages declare.

    Read from each package's ``setup.cfg`` (``[options.entry_points] console_scripts``), so a
    new tool is found as soon as it is declared.
    """
    found = {}
    for pkg in PACKAGES:
        cfg = ConfigParser()
        cfg.read(ROOT / "src" / pkg / "setup.cfg")
        for line in cfg.get("options.entry_points", "console_scripts").strip().splitlines():
            command, _, target = line.partition("=")
            found[command.strip()] = target.strip()
    return found


# The test process's own participants run with the project's defaults too (Fast DDS reads
# its profiles file once, when the process creates its first participant).
apply_network_defaults()


def session_domain_id() -> str:
    """One DDS domain per test session and per pytest-xdist worker of it, so concurrent runs
    on a machine, and the workers of one run, don't see each other."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
    return str(random.Random(run).randrange(100, 201 - workers, workers) + worker)


SESSION_DOMAIN_ID = session_domain_id()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The ``ros`` marker from the folder: every test under ``tests/ros`` has it, no other."""
    for item in items:
        if item.path.is_relative_to(ROS_TESTS):
            item.add_marker(pytest.mark.ros)
        elif item.get_closest_marker("ros") is not None:
            raise pytest.UsageError(f"{item.nodeid}: a ROS test belongs in tests/ros")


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


#: Gains of the loop fixture: GM 18.7 dB, PM 53 deg on the nominal deployed loop (1e-4 s, d = 1).
LOOP_KP, LOOP_KI = 7e-8, 7e-7


@pytest.fixture
def twin_loop(procs: Processes, ros_node):
    """Start the lockstep loop and wait until it has met: ``twin_loop(twin=..., kp=...)``.

    Starts ``sftb-twin`` (``twin``: its ``-p name:=value`` arguments), ``sftb-controller``
    with ``kp``, ``ki`` and ``controller`` arguments and, with ``optimizer_out``, an
    ``sftb-optimizer`` writing there; returns name -> process once the graph shows what
    ``sftb-up twin`` waits for (the test fails naming what is missing, or who exited).
    """
    from sftb_optimizer.cli.up import ready_checks, wait_ready

    def start(*, twin=(), controller=(), kp=LOOP_KP, ki=LOOP_KI, optimizer_out=None):
        started = {
            "twin": procs.start("sftb-twin", "--ros-args", *twin),
            "controller": procs.start(
                "sftb-controller", "--ros-args", "-p", f"kp:={kp}", "-p", f"ki:={ki}",
                *controller,
            ),
        }  # fmt: skip
        checks = ready_checks("twin", "/sftb")
        if optimizer_out is None:
            checks = [c for c in checks if not c[1].startswith("/sftb/optimizer/")]
        else:
            started["optimizer"] = procs.start(
                "sftb-optimizer", "--ros-args", "-p", f"out_dir:={optimizer_out}"
            )
        if problem := wait_ready(procs, ros_node, checks, 60.0):
            pytest.fail(f"the lockstep loop did not come up: {problem}")
        return started

    return start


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
