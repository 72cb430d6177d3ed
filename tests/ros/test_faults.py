"""Faults with the real entry points in separate processes (issue 6, reliability and safety).

- the twin dies mid-trial: the controller commands its safe value within its watchdog time,
  the optimizer's trial ends ``aborted`` with the reason, its MCAP is complete and valid;
- the bridge dies: the controller goes safe within its watchdog time; the controller dies:
  the bridge's own watchdog puts the actuator (the fake DAQ) to 0 V within its time;
- the optimizer is SIGKILLed while recording: ``sftb-mcap recover`` gives back everything
  but the open chunk (under 0.1 s of samples) and what had not reached the recorder;
- 20 rounds in a row, lockstep and real time: an observer, a recorder and the optimizer
  SIGKILLed in turn, then the twin: the controller's safe command each time within W + 2
  check periods of its last answer (issue 19: no shared-memory lock to wait on);
- an observer SIGSTOPped for 10 s changes nothing in a lockstep trial (samples, figure)
  nor in the real-time loop (samples, deadline misses, no watchdog trip) (issue 13);
- each node killed and restarted rejoins the loop while the others keep running; a
  controller restarted mid-trial (without the trial's profile) aborts the trial.

A second ``Optimize`` goal while one runs is rejected (never interleaved):
``test_optimizer_node.py::test_optimize_pushes_verified_gains``; the same for a second
``run_trial`` request is checked here.

Safety timings are measured on the nodes' own clocks (the controller's log time or its
safe command's stamp, the fake DAQ's arrival time), from the moment the test sends
SIGKILL, so the delivery to the test process does not count.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import SUPPORT, spin_until
from rosbags.highlevel import AnyReader
from test_bridge_node import PERIOD_S, WATCHDOG_PERIODS, Lines, UdpLoop, namespace, wait_for
from test_optimizer_node import (
    KI,
    KP,
    SEED,
    TWIN_ARGS,
    call,
    controller_args,
    optimizer_args,
    start,
)

from sftb_controller.chirp import ChirpProfile, thesis_chirp
from sftb_controller.node import LOCKSTEP_WATCHDOG_FLOOR_S
from sftb_optimizer.design.simulate import simulate_trial
from sftb_optimizer.recording.mcap_format import CHUNK_SPAN_NS, McapFormatError
from sftb_optimizer.recording.mcap_read import read_messages, read_metadata, summarize
from sftb_optimizer.ros.live import wait_known_by
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import PlantParameters
from sftb_sim.rosutil import FASTDDS_PROFILES, UNKNOWN_NODE, sample_qos, watchdog_check_period

LOCKSTEP_PERIOD_NS = 100_000  # 1e-4 s, the default period
LOOP_TOPICS = ("/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state")
#: Time a loaded 2-core machine may take to run a timer callback once it is due [s]: two
#: other test sessions share the cores, so a timer can wait behind a few 10-ms time slices.
SCHEDULING_S = 0.05
THESIS = thesis_chirp(noise_seed=SEED)
#: The thesis chirp's first 0.3 s (1 -> 50 Hz over 0.3 s): a shorter lockstep trial.
SHORT = dataclasses.replace(THESIS, duration_s=0.3)
#: The chirp stretched over 2 s: a trial a test kills at 0.3 s, so 1.7 s of it (seconds of
#: wall time in lockstep) remain for the kill to land in; a restarted controller's trial
#: runs to its end (20 001 samples).
LONG = dataclasses.replace(THESIS, duration_s=2.0)
#: Stable gains at the real-time period 2e-3 s.
RT_KP, RT_KI = 1e-8, 1e-7  # GM 14.2 dB, PM 102 deg at 2e-3 s: pass the floors on the twin


def safe_within(watchdog_s: float) -> float:
    """Longest the bridge may take from the controller's last command to the rig's safe
    value [s], measured at the fake DAQ: its watchdog trips once ``watchdog_s`` has passed,
    its timer looks every :func:`~sftb_sim.rosutil.watchdog_check_period`, the callback may
    run :data:`SCHEDULING_S` late, and the value then crosses a UDP socket to the DAQ."""
    return watchdog_s + watchdog_check_period(watchdog_s) + SCHEDULING_S


def controller_safe_within(watchdog_s: float, cpu_wait_s: float = 0.0) -> float:
    """Longest the controller may take from the last sample to its safe command [s]:
    ``watchdog_s`` plus two of its watchdog's check periods (the timer's phase, then its
    callback waiting behind the sample callback that just ran), plus ``cpu_wait_s``, the
    time its executor thread waited for a CPU meanwhile (a machine running other test
    sessions; :func:`cpu_wait_s`). Sending never waits for a peer: user data goes over UDP
    on the loopback (``sftb_sim/fastdds_profiles.xml``), so a dead process holds no lock a
    publish could wait on (issue 19)."""
    return watchdog_s + 2 * watchdog_check_period(watchdog_s) + cpu_wait_s


def cpu_wait_s(pid: int) -> float:
    """Time the main thread of process ``pid`` (the rclpy executor of a node) has spent
    runnable but waiting for a CPU so far [s] (Linux ``/proc/PID/schedstat``)."""
    return int(Path(f"/proc/{pid}/schedstat").read_text().split()[1]) * 1e-9


def kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> tuple[float, float]:
    """Send ``sig`` to ``proc``; return the (system, monotonic) times just before [s]."""
    at = time.time(), time.monotonic()
    os.kill(proc.pid, sig)
    if sig == signal.SIGKILL:
        proc.wait(timeout=10)
    return at


def trial_request(trial_id: str, profile: ChirpProfile = THESIS):
    """A RunTrial request for ``profile`` with the controller's gains."""
    from sftb_msgs.srv import RunTrial

    req = RunTrial.Request(trial_id=trial_id)
    profile.fill_msg(req.profile)
    return req


class CommandWatch:
    """The ``command`` stream of a namespace as the test node sees it, with send times.

    A safe command is kept with the time the controller sent it and the time it sent the
    command before it (its answer to the last measurement it got), both from the DDS
    source timestamps: the controller's own clock, whatever the delivery to the test.
    """

    def __init__(self, node, ns: str) -> None:
        from sftb_msgs.msg import ActuatorCommand

        self.node = node
        self.answers = 0  # commands that are not safe
        self.last_answer_ns = 0  # system time the last of them was sent [ns]
        self.safe: list[tuple[object, int, int]] = []  # (message, sent [ns], last answer [ns])
        node.create_subscription(ActuatorCommand, f"{ns}/command", self._on_command, sample_qos())

    def _on_command(self, msg, info) -> None:
        sent_ns = info["source_timestamp"]
        if msg.safe:
            self.safe.append((msg, sent_ns, self.last_answer_ns))
        else:
            self.answers += 1
            self.last_answer_ns = sent_ns

    def wait_running(self, what: str, count: int = 100) -> None:
        """Spin until ``count`` more answers (commands that are not safe) have arrived."""
        n = self.answers
        spin_until(self.node, lambda: self.answers >= n + count, 30, what)

    def next_safe(
        self, after: int, killed_at_s: float, watchdog_s: float, what: str, pid: int | None = None
    ):
        """Wait for safe command number ``after``; check and print its timing; return it.

        Asserted: the controller sent it at most :func:`controller_safe_within` after its
        last answer (its answer to the last measurement it got), and after the kill. Called
        just after the kill; with the controller's ``pid``, the bound includes the time its
        executor waited for a CPU from then until the safe command arrived here. Printed:
        the time from the kill. Returns (message, quiet time [s]).
        """
        waited0 = cpu_wait_s(pid) if pid else 0.0

        # The first safe command sent after the kill: the test's subscriber can run seconds
        # behind the loop, so a safe command from before it (a stall) may still come in.
        def answer() -> tuple | None:
            later = (s for s in self.safe[after:] if s[1] * 1e-9 > killed_at_s)
            return next(later, None)

        spin_until(self.node, lambda: answer() is not None, 10, f"the safe command ({what})")
        msg, sent_ns, last_ns = answer()
        quiet_s, latency_s = (sent_ns - last_ns) * 1e-9, sent_ns * 1e-9 - killed_at_s
        print(f"{what}: controller safe {quiet_s * 1e3:.1f} ms after its last answer, "
              f"{latency_s * 1e3:.1f} ms after the kill (watchdog {watchdog_s:g} s)")  # fmt: skip
        waited_s = cpu_wait_s(pid) - waited0 if pid else 0.0
        if waited_s > 0.001:
            print(f"{what}: the controller waited {waited_s * 1e3:.1f} ms for a CPU")
        assert latency_s > 0, what
        assert quiet_s <= controller_safe_within(watchdog_s, waited_s), what
        assert msg.command_v == 0.0 and msg.safe
        return msg, quiet_s


class LoopWatch:
    """The test's view of the lockstep loop: the latest /clock, the commands, run_trial."""

    def __init__(self, node) -> None:
        from rosgraph_msgs.msg import Clock

        from sftb_msgs.srv import RunTrial

        self.node = node
        self.clock_ns = -1
        # (sent [ns, the twin's clock], /clock [ns]) of the latest /clock messages.
        self.clock_sent: collections.deque[tuple[int, int]] = collections.deque(maxlen=5000)
        node.create_subscription(Clock, "/clock", self._on_clock, sample_qos())
        self.commands = CommandWatch(node, "/sftb")
        self.run_trial = node.create_client(RunTrial, "/sftb/optimizer/run_trial")

    def _on_clock(self, msg, info) -> None:
        self.clock_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self.clock_sent.append((info["source_timestamp"], self.clock_ns))

    def loop_rate(self, window_s: float = 0.1) -> float:
        """The lockstep loop's speed over its last ``window_s`` of running [simulated s per
        wall s], on the twin's own clock (the send times of its /clock messages)."""
        sent_end, clock_end = self.clock_sent[-1]
        sent, clock = next(
            (p for p in self.clock_sent if sent_end - p[0] <= window_s * 1e9), self.clock_sent[0]
        )
        return (clock_end - clock) / max(sent_end - sent, 1)

    def wait_for_optimizer(self) -> None:
        """Wait until a (restarted) optimizer process can take a ``run_trial`` request.

        For about 20 s after a SIGKILL, DDS still lists the dead process, so the service
        looks ready while a request may reach only the dead server; ``run_trial`` is not
        safe to send twice, so this waits until the new server knows our clients.
        """
        wait_known_by(self.node, lambda *a: spin_until(self.node, *a), "/sftb/optimizer", 30.0)

    def start_trial(self, trial_id: str, until_s: float):
        """Request a trial of the 2-s chirp (:data:`LONG`); return its future once the loop
        has run ``until_s`` of it. The fault the caller injects then comes mid-trial however
        far this process lags the loop (a 1-s trial can end in 0.3 s of wall time)."""
        spin_until(self.node, self.run_trial.service_is_ready, 30, "the run_trial service")
        self.clock_ns = -1
        future = self.run_trial.call_async(trial_request(trial_id, LONG))
        spin_until(self.node, lambda: self.clock_ns >= until_s * 1e9, 60,
                   f"the trial at {until_s:g} s")  # fmt: skip
        return future


def check_mcap(path: str) -> dict[str, int]:
    """A complete recording: summary intact, same messages in mcap and rosbags; counts."""
    summary = summarize(path)  # raises unless the footer, summary and indexes are intact
    counts = {t.topic: t.count for t in summary.topics}
    assert sum(counts.values()) == summary.message_count == len(read_messages(path))
    with AnyReader([Path(path)]) as reader:
        assert reader.message_count == summary.message_count
    return counts


@pytest.mark.slow
def test_twin_killed_mid_trial_the_controller_goes_safe_and_the_trial_aborts(
    procs, ros_node, tmp_path
):
    twin, controller, _ = start(procs, tmp_path)
    controller_log = Lines(controller.stderr)
    watch = LoopWatch(ros_node)
    future = watch.start_trial("killed", until_s=0.3)

    # A second trial request while one runs is refused, never interleaved.
    busy = call(ros_node, watch.run_trial, trial_request("second"), timeout_s=30).result
    assert busy.status == "failed" and "busy" in busy.message

    trip = "no measurement for 0.5 s: actuator commanded to its safe value"
    trips = controller_log.text().count(trip)  # the twin holding before the trial: one
    n = len(watch.commands.safe)
    killed_at, _ = kill(twin)
    watch.commands.next_safe(
        n, killed_at, LOCKSTEP_WATCHDOG_FLOOR_S, "twin SIGKILLed", controller.pid
    )
    wait_for(lambda: controller_log.text().count(trip) > trips, 5, "the controller's log")

    spin_until(ros_node, future.done, 60, "the trial's end")
    result = future.result().result
    assert result.status == "aborted"
    assert "the loop stalled" in result.message and "controller states arrived" in result.message
    counts = check_mcap(result.mcap_path)
    assert counts["/sftb/controller_state"] > 3000  # the 0.3 s run before the kill
    meta = read_metadata(result.mcap_path)["sftb_trial"]
    assert json.loads(meta["trial_id"]) == "killed" and meta["status"] == "aborted"
    assert meta["message"] == result.message
    commands = read_messages(result.mcap_path, ["/sftb/command"])
    assert commands[-1].message.safe and commands[-1].message.command_v == 0.0
    assert controller.poll() is None


#: Fast DDS 2.14's reader heartbeat response delay and writer NACK response delay [s]
#: (defaults; the project's profile changes neither).
RESPONSE_DELAYS_S = 0.005 + 0.005


def heartbeat_period_s() -> float:
    """The reliable writers' heartbeat period in the project's Fast DDS profile [s]."""
    ns = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    period = ET.parse(FASTDDS_PROFILES).find("p:data_writer/p:times/p:heartbeatPeriod", ns)
    return (
        int(period.findtext("p:sec", "0", ns)) + int(period.findtext("p:nanosec", "0", ns)) * 1e-9
    )


def recovery_loss_bound_ns(rate: float) -> float:
    """Most loop time ``sftb-mcap recover`` may lack of a recording whose writer was
    SIGKILLed once the loop was held (the twin SIGSTOPped) [ns], at the loop's speed
    ``rate`` [simulated s per wall s] before the hold:

    - the open chunk: it spans less than :data:`CHUNK_SPAN_NS` of log time, and a topic's
      last sample in the closed chunks lies at most one period before its lowest;
    - what never reached the recorder: a sample its receive buffer dropped is sent again
      only after the writer's next heartbeat and the two response delays; the twin, stopped,
      repairs nothing, so the samples it sent in that window before the stop can be missing
      (the recorder has long written everything it received: the loop is held for the
      controller's 0.5-s watchdog and 0.3 s more before the kill).
    """
    repair_s = heartbeat_period_s() + RESPONSE_DELAYS_S
    return CHUNK_SPAN_NS + LOCKSTEP_PERIOD_NS + repair_s * rate * 1e9


@pytest.mark.slow
def test_optimizer_sigkilled_while_recording_loses_at_most_the_last_chunk(
    procs, ros_node, tmp_path
):
    twin, controller, optimizer = start(procs, tmp_path)
    watch = LoopWatch(ros_node)
    watch.start_trial("crash", until_s=0.4)
    # Hold the loop, so that what the optimizer received is what the twin published: the
    # loss measured below is then the writer's, not the recorder's lag behind the loop.
    n = len(watch.commands.safe)
    stopped_at, _ = kill(twin, signal.SIGSTOP)
    try:
        # The controller's watchdog answers after 0.5 s of silence; by then the recorder
        # has long taken every sample (and takes the safe command too).
        rate = watch.loop_rate()  # before anything else arrives
        safe, _ = watch.commands.next_safe(
            n, stopped_at, LOCKSTEP_WATCHDOG_FLOOR_S, "twin SIGSTOPped", controller.pid
        )
        kill(optimizer)
        # The held loop's last sample, from its partner: the lockstep safe answer carries the
        # stamp of the last sample the controller got, and the twin has published at most
        # LOCKSTEP_MAX_IN_FLIGHT samples past it (the test's own /clock reader can lag the
        # loop by far more, and a stopped twin repairs nothing it missed).
        last_ns = safe.header.stamp.sec * 1_000_000_000 + safe.header.stamp.nanosec
        ahead_ns = LOCKSTEP_MAX_IN_FLIGHT * LOCKSTEP_PERIOD_NS
    finally:
        os.kill(twin.pid, signal.SIGCONT)
    cut = tmp_path / "crash.mcap"
    with pytest.raises(McapFormatError, match="use sftb-mcap recover"):
        read_messages(cut)
    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run(["sftb-mcap", "recover", str(cut), str(fixed)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "cut short" in done.stdout

    counts = check_mcap(str(fixed))
    bound_ns = recovery_loss_bound_ns(rate)
    lost_s = {}
    for topic in LOOP_TOPICS:
        samples = sorted(
            {m.log_time_ns // LOCKSTEP_PERIOD_NS for m in read_messages(fixed, [topic])}
        )
        assert samples == list(range(len(samples))), topic  # the trial from sample 0, no gap
        lost_ns = last_ns - samples[-1] * LOCKSTEP_PERIOD_NS
        assert -ahead_ns <= lost_ns <= bound_ns, (topic, lost_ns, bound_ns)
        lost_s[topic] = lost_ns * 1e-9
    print(f"optimizer SIGKILL at sample {last_ns // LOCKSTEP_PERIOD_NS}: lost {lost_s} s "
          f"(bound {bound_ns * 1e-9:.4f} s at {rate:.3f} s of loop per s)")  # fmt: skip
    assert counts["/sftb/controller_state"] >= 3000
    meta = read_metadata(fixed)
    assert json.loads(meta["sftb_trial"]["trial_id"]) == "crash"
    assert meta["sftb_recovery"]["complete"] == "false"


def rt_controller(procs, ns: str) -> subprocess.Popen:
    """``sftb-controller`` in real time at the bridge tests' period and watchdog."""
    return procs.start(
        "sftb-controller", "--namespace", ns, "--ros-args", "-p", "mode:=realtime",
        "-p", f"period:={PERIOD_S}", "-p", f"kp:={RT_KP}", "-p", f"ki:={RT_KI}",
        "-p", f"watchdog_periods:={WATCHDOG_PERIODS}",
    )  # fmt: skip


def test_bridge_killed_the_controller_goes_safe_and_a_new_bridge_rejoins(procs, ros_node):
    ns = namespace()
    loop = UdpLoop(procs, ns)
    controller = rt_controller(procs, ns)
    watch = CommandWatch(ros_node, ns)
    watch.wait_running("the loop through the bridge")

    n = len(watch.safe)
    killed_at, _ = kill(loop.bridge)
    watch.next_safe(n, killed_at, WATCHDOG_PERIODS * PERIOD_S, "bridge SIGKILLed", controller.pid)

    loop.start_bridge()  # same ports, same parameters; the controller and DAQ keep running
    watch.wait_running("commands through the new bridge")
    n = len(loop.commands())
    wait_for(lambda: sum(r["flags"] == 0 for r in loop.commands()[n:]) >= 50, 30,
             "the controller's commands at the DAQ")  # fmt: skip
    assert controller.poll() is None and loop.daq.poll() is None


def test_controller_killed_the_bridge_puts_the_actuator_safe_and_a_new_one_rejoins(procs, ros_node):
    ns = namespace()
    loop = UdpLoop(procs, ns)
    controller = rt_controller(procs, ns)
    watch = CommandWatch(ros_node, ns)
    watch.wait_running("the loop through the bridge")
    wait_for(lambda: any(r["flags"] == 0 for r in loop.commands()), 10, "commands at the DAQ")

    n = len(loop.commands())
    _, killed_at = kill(controller)

    def safe_at_daq() -> int | None:
        """Index of the first safe command the DAQ got after the kill."""
        records = loop.commands()
        return next((i for i in range(n, len(records))
                     if records[i]["flags"] and records[i]["t"] > killed_at), None)  # fmt: skip

    wait_for(lambda: safe_at_daq() is not None, 10, "the bridge's safe command at the DAQ")
    records = loop.commands()
    safe = records[safe_at_daq()]
    last = next(r for r in reversed(records[: safe_at_daq()]) if not r["flags"])
    assert safe["command"] == 0.0
    # On the DAQ's clock: from the controller's last command forwarded to the safe value.
    watchdog_s = WATCHDOG_PERIODS * PERIOD_S
    quiet_s, latency_s = safe["t"] - last["t"], safe["t"] - killed_at
    print(f"controller SIGKILLed: DAQ safe {quiet_s * 1e3:.1f} ms after the last command, "
          f"{latency_s * 1e3:.1f} ms after the kill (watchdog {watchdog_s:g} s)")  # fmt: skip
    assert quiet_s <= safe_within(watchdog_s)
    wait_for(lambda: "controller_silent: no command" in loop.bridge_err.text(), 5, "the log")

    resumed = loop.bridge_err.text().count("commands resumed")
    rt_controller(procs, ns)  # a new controller: the bridge and the DAQ keep running
    watch.wait_running("commands of the new controller")
    # Discovery between the new controller and the bridge can take seconds under load.
    wait_for(lambda: loop.bridge_err.text().count("commands resumed") > resumed, 30,
             "the bridge's fault cleared")  # fmt: skip
    n = len(loop.commands())
    wait_for(lambda: sum(r["flags"] == 0 for r in loop.commands()[n:]) >= 50, 30,
             "the new controller's commands at the DAQ")  # fmt: skip
    assert loop.bridge.poll() is None and loop.daq.poll() is None


@pytest.mark.slow
def test_each_node_restarted_rejoins_the_lockstep_loop(procs, ros_node, tmp_path):
    running = dict(zip(("twin", "controller", "optimizer"), start(procs, tmp_path), strict=True))
    arguments = {
        "twin": TWIN_ARGS,
        "controller": controller_args(),
        "optimizer": optimizer_args(tmp_path),
    }
    offline = simulate_trial(PlantParameters(), KP, KI, SHORT).metrics  # the deployed loop
    watch = LoopWatch(ros_node)
    controller_log = Lines(running["controller"].stderr)
    for name in ("twin", "controller", "optimizer"):
        others = {k: p.pid for k, p in running.items() if k != name}
        began = time.monotonic()
        kill(running[name])
        running[name] = procs.start(*arguments[name])
        if name == "optimizer":
            watch.wait_for_optimizer()
        result = call(ros_node, watch.run_trial, trial_request(f"after-{name}", SHORT)).result
        assert result.status == "ok", (name, result.message)
        assert result.iae == pytest.approx(offline.iae, rel=1e-6), name
        assert result.samples == offline.samples == 3001
        print(f"{name} SIGKILLed and restarted: trial ok after {time.monotonic() - began:.1f} s")
        assert {k: p.pid for k, p in running.items() if k != name} == others
        assert all(p.poll() is None for p in running.values()), name
        if name == "twin":
            # DDS lists the killed twin for ~20 s beside the new one (same name): that is its
            # predecessor, not a second loop; the controller must not hold the loop for it.
            assert "foreign publisher" not in controller_log.text()


@pytest.mark.slow
def test_controller_restarted_mid_trial_the_trial_is_aborted_not_misreported(
    procs, ros_node, tmp_path
):
    """A controller restarted during a trial answers without the trial's profile (and with a
    fresh integral): the samples would all arrive, but the trial must not pass as ``ok``."""
    _, controller, _ = start(procs, tmp_path)
    watch = LoopWatch(ros_node)
    future = watch.start_trial("restarted", until_s=0.3)
    kill(controller)
    procs.start(*controller_args())
    spin_until(ros_node, future.done, 120, "the trial's end")
    result = future.result().result
    assert result.status == "aborted", result.message
    # Either the new controller's states differ from the profile, or its first state went
    # out before the optimizer's subscription had matched it (volatile: lost), which ends
    # as a stall at that sample, or the new controller holds its safe value until it has
    # judged the gains on the twin's model (a fault the trial names), or the trial's guard
    # sees the new controller's command publisher before the graph has its node's name,
    # beside the killed one that DDS still lists: a second publisher, as a rogue node
    # would be until named. Never "ok".
    assert (
        (
            "reference differs from the trial's profile" in result.message
            and "restarted during the trial?" in result.message
        )
        or "the loop stalled" in result.message
        or "controller fault FAULT_GAINS_UNSAFE" in result.message
        or result.message.startswith(
            f"second publisher on /sftb/command: {UNKNOWN_NODE} (besides /sftb/controller)"
        )
    ), result.message
    check_mcap(result.mcap_path)  # still a complete recording of what happened


#: Kills in a row of each process kind in the repeated-kill tests [count].
KILLS = 20
OBSERVER = SUPPORT / "observer.py"


def wait_line(lines: Lines, text: str, timeout_s: float, what: str) -> None:
    """Wait until a process's stream ``lines`` has printed ``text``."""
    wait_for(lambda: text in lines.text(), timeout_s, what)


def kill_everything_in_turn(
    procs, watch: CommandWatch, controller, twin_args, victims, watchdog_s: float
):
    """:data:`KILLS` rounds against one running controller, each on the controller's clock.

    A round starts a twin and every victim (``name -> (argv, stream, what it prints once
    up)``) at once, waits until each is up and the loop has run 200 more steps, SIGKILLs the victims
    one by one in an order that changes from round to round (the loop must keep running
    after each), then SIGKILLs the twin: the controller's safe command must then come
    within :func:`controller_safe_within` of its last answer, whatever died before. Only
    what was killed is restarted, so a round costs the victims' start-up (seconds), not the
    controller's. Returns the quiet times [s].
    """
    quiet = []
    names = list(victims)
    for i in range(KILLS):
        twin = procs.start(*twin_args)
        running = {name: procs.start(*argv) for name, (argv, _, _) in victims.items()}
        outs = {name: Lines(getattr(running[name], victims[name][1])) for name in victims}
        for name, (_, _, ready) in victims.items():
            wait_line(outs[name], ready, 60, f"round {i}: the {name} up")
        watch.wait_running(f"round {i}: the loop", count=200)
        for name in names[i % len(names) :] + names[: i % len(names)]:
            kill(running[name])
            watch.wait_running(f"round {i}: the loop after the {name}'s SIGKILL", count=20)
        n = len(watch.safe)
        killed_at, _ = kill(twin)
        what = f"round {i}: twin SIGKILLed"
        _, quiet_s = watch.next_safe(n, killed_at, watchdog_s, what, controller.pid)
        quiet.append(quiet_s)
    print(f"{KILLS} rounds of SIGKILLs ({', '.join(names)}, twin): safe command "
          f"{min(quiet) * 1e3:.1f}-{max(quiet) * 1e3:.1f} ms after the last answer "
          f"(bound {controller_safe_within(watchdog_s) * 1e3:.0f} ms)")  # fmt: skip
    return quiet


def victims_of(ns: str, tmp_path: Path) -> dict[str, tuple[tuple, str, str]]:
    """The processes a round kills before the twin: an observer (receiving), a recorder
    (subscribed to the loop's topics), the optimizer (up; idle, it reads controller_state)."""
    return {
        "observer": ((sys.executable, str(OBSERVER), "--namespace", ns), "stdout", "receiving"),
        "recorder": (
            ("sftb-mcap", "record", "--namespace", ns, "--out", str(tmp_path / "rec.mcap")),
            "stdout",
            f"subscribed to {ns}/controller_state",
        ),
        "optimizer": (
            ("sftb-optimizer", "--namespace", ns, "--ros-args", "-p", f"out_dir:={tmp_path}"),
            "stderr",
            "optimizer up",
        ),
    }


@pytest.mark.slow
def test_lockstep_safe_command_on_time_after_20_rounds_of_kills(procs, ros_node, tmp_path):
    controller = procs.start(*controller_args())
    watch = CommandWatch(ros_node, "/sftb")
    victims = victims_of("/sftb", tmp_path)
    free_twin = ("sftb-twin",)  # runs freely from its start (TWIN_ARGS holds until a trial)
    kill_everything_in_turn(procs, watch, controller, free_twin, victims, LOCKSTEP_WATCHDOG_FLOOR_S)


@pytest.mark.slow
def test_realtime_safe_command_on_time_after_20_rounds_of_kills(procs, ros_node, tmp_path):
    ns = namespace()
    controller = rt_controller(procs, ns)
    watch = CommandWatch(ros_node, ns)
    twin = ("sftb-twin", "--namespace", ns, "--ros-args", "-p", "mode:=realtime",
            "-p", f"period:={PERIOD_S}")  # fmt: skip
    victims = victims_of(ns, tmp_path)
    kill_everything_in_turn(procs, watch, controller, twin, victims, WATCHDOG_PERIODS * PERIOD_S)


#: How long the observer tests keep the observer stopped [s] (issue 13: 10 s).
OBSERVER_STOP_S = 10.0


def start_observer(procs, ns: str) -> tuple[subprocess.Popen, Lines]:
    """The test's own observer process (tests/support/observer.py), once matched to the loop's
    publishers; with its stdout (``receiving`` at its first message)."""
    observer = procs.python(str(OBSERVER), "--namespace", ns)
    out = Lines(observer.stdout)
    wait_line(out, "ready", 60, "the observer matched to the loop")
    return observer, out


@pytest.mark.slow
def test_a_stopped_observer_changes_nothing_in_lockstep_trials(procs, ros_node, tmp_path):
    """Trials of the thesis chirp back to back while an observer is stopped (from 0.3 s
    into the first, for 10 s or the first trial, whichever is longer), and one more while
    the resumed observer catches up (its writers' repairs from their histories): each with
    every sample and the offline figure (a trial stalled for 5 s would end ``aborted``),
    and no stall of the loop as long as the controller's watchdog time (it would log the
    trip at ERROR: only the routine holds between trials are INFO)."""
    _, controller, _ = start(procs, tmp_path)
    controller_log = Lines(controller.stderr)
    observer, observer_out = start_observer(procs, "/sftb")  # the loop holds: no data yet
    offline = simulate_trial(PlantParameters(), KP, KI, THESIS).metrics
    watch = LoopWatch(ros_node)
    spin_until(ros_node, watch.run_trial.service_is_ready, 30, "the run_trial service")

    def check(future, what: str) -> None:
        spin_until(ros_node, future.done, 120, f"the end of the trial {what}")
        result = future.result().result
        assert result.status == "ok", (what, result.message)
        assert result.samples == offline.samples == 10001, what
        assert result.iae == pytest.approx(offline.iae, rel=1e-6), what

    watch.clock_ns = -1
    future = watch.run_trial.call_async(trial_request("observed-0"))
    spin_until(ros_node, lambda: watch.clock_ns >= 0.3e9, 60, "the trial at 0.3 s")
    wait_line(observer_out, "receiving", 10, "the observer receiving the trial")
    stopped_at = time.monotonic()
    kill(observer, signal.SIGSTOP)
    trials = 1
    try:
        check(future, "observed-0")
        while time.monotonic() - stopped_at < OBSERVER_STOP_S:
            future = watch.run_trial.call_async(trial_request(f"observed-{trials}"))
            check(future, f"observed-{trials}")
            trials += 1
        stopped_s = time.monotonic() - stopped_at
    finally:
        os.kill(observer.pid, signal.SIGCONT)
    check(watch.run_trial.call_async(trial_request("observed-resumed")), "observed-resumed")
    print(f"observer SIGSTOPped for {stopped_s:.1f} s: {trials} trial(s) meanwhile and one "
          f"after it resumed, each ok with iae {offline.iae:.6g} and {offline.samples} "
          "samples")  # fmt: skip
    stalls = [line for line in controller_log.snapshot() if "ERROR" in line]
    assert not stalls, stalls
    assert observer.poll() is None


def controller_states(ros_node, ns: str) -> list[tuple[int, int]]:
    """(stamp [ns], deadline misses) of every controller_state the test node receives."""
    from sftb_msgs.msg import ControllerState

    states: list[tuple[int, int]] = []

    def on_state(msg) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        states.append((stamp, msg.deadline_misses))

    ros_node.create_subscription(ControllerState, f"{ns}/controller_state", on_state, sample_qos())
    return states


@pytest.mark.slow
def test_a_stopped_observer_causes_no_stall_in_real_time(procs, ros_node):
    """The real-time loop while an observer is stopped for 10 s: no gap between samples as
    long as the watchdog time, and no watchdog trip meanwhile nor just after it resumes;
    its samples and deadline misses printed beside the 10 s before it."""
    ns = namespace()
    twin = procs.start("sftb-twin", "--namespace", ns, "--ros-args", "-p", "mode:=realtime",
                       "-p", f"period:={PERIOD_S}")  # fmt: skip
    controller = rt_controller(procs, ns)
    logs = Lines(twin.stderr), Lines(controller.stderr)
    states = controller_states(ros_node, ns)
    watch = CommandWatch(ros_node, ns)
    watch.wait_running("the real-time loop")
    observer, _ = start_observer(procs, ns)

    def window(seconds: float) -> tuple[float, float, float]:
        """(share of the samples missing, share of deadline misses, longest gap between two
        samples [s]) over the loop's next ``seconds``, by the samples' stamps (this node
        may receive them late)."""
        first = states[-1][0]
        end = time.monotonic() + seconds
        spin_until(ros_node, lambda: time.monotonic() > end, seconds + 5, "the window")
        last = states[-1][0]
        got = sorted(s for s in states if first <= s[0] <= last)
        span = (last - first) / (PERIOD_S * 1e9) + 1
        gap_s = max(b[0] - a[0] for a, b in itertools.pairwise(got)) * 1e-9
        return 1.0 - len(got) / span, (got[-1][1] - got[0][1]) / len(got), gap_s

    def trips() -> int:
        """Watchdog trips the twin and the controller have logged so far."""
        return sum(log.text().count("no measurement") + log.text().count("no command")
                   for log in logs)  # fmt: skip

    tripped = [trips()]
    before = window(OBSERVER_STOP_S)
    tripped.append(trips())
    kill(observer, signal.SIGSTOP)
    try:
        during = window(OBSERVER_STOP_S)
    finally:
        os.kill(observer.pid, signal.SIGCONT)
    after = window(2.0)  # the resumed observer catching up
    tripped.append(trips())
    print(f"real time, observer SIGSTOPped {OBSERVER_STOP_S:g} s: (samples missing, deadline "
          f"misses, longest gap [s]) before {before}, during {during}, after {after}; watchdog "
          f"trips before "
          f"{tripped[1] - tripped[0]}, during and after {tripped[2] - tripped[1]}")  # fmt: skip
    # A publish that waited on the stopped reader would stall the loop's exchange: no
    # sample, or no answer, for that long. Asserted: no gap between samples as long as the
    # watchdog time W while it is stopped, and no more watchdog trips (a stall >= W) during
    # and just after than before. The shares are printed only: on a machine shared with
    # other test sessions they swing by tens of points from one 10-s window to the next.
    watchdog_s = WATCHDOG_PERIODS * PERIOD_S
    assert during[2] < watchdog_s, (before, during)
    assert tripped[2] - tripped[1] <= tripped[1] - tripped[0]
    assert observer.poll() is None and controller.poll() is None
