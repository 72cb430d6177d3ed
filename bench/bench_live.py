"""Benchmarks of the live loop over ROS, each printed beside the rclpy round-trip floor.

Run from the repository root after ``ros_ws/bootstrap.sh``::

    . ros_ws/env.sh && python bench/bench_live.py [--duration 30]

1. The floor: a ping-pong between two processes (one FluidPressure out, one
   ActuatorCommand back, the lockstep pattern with nothing else), exchanges per second
   and round-trip percentiles, and the CPU time one reliable delivery costs (sender and
   receiver together, from both processes' CPU time over the run).
2. Lockstep: real ``sftb-twin`` + ``sftb-controller`` processes, 1-s chirp trials at
   Ts = 1e-4 s driven as the optimizer drives them; steps per second, the ratio to the
   floor, the CPU time per step of each process, and the machine's bound for it: a step
   is at least three deliveries (load_cell, command, controller_state), so it cannot run
   faster than ``cores / (3 * delivery CPU)``. Goal >= 3000 steps/s (a 1-s trial in
   <= 3.5 s wall).
3. Real time: ``sftb-twin`` and ``sftb-controller`` at 1 kHz for ``--duration`` seconds;
   the controller's deadline misses (command later than one period after the sample) and
   the twin's late steps seen as gaps in the sample stamps. Goal <= 0.1 % misses.

Every process runs with its own ROS domain and loopback discovery, and is ended by PID.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = os.path.abspath(__file__)


def pong() -> None:
    """Echo node: answer each FluidPressure on ``ping`` with an ActuatorCommand on ``pong``."""
    import rclpy
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand
    from sftb_sim.rosutil import spin

    rclpy.init()
    node = rclpy.create_node("bench_pong")
    out = ActuatorCommand()
    pub = node.create_publisher(ActuatorCommand, "pong", 100)

    def answer(msg) -> None:
        out.header = msg.header
        pub.publish(out)

    node.create_subscription(FluidPressure, "ping", answer, 100)
    with contextlib.suppress(KeyboardInterrupt):
        spin(node)


#: Real-time loop run before the measured one [s].
WARMUP_S = 2.0


def spin_until(executor, done, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        executor.spin_once(timeout_sec=0.05)


def cpu_s(pid: int) -> float:
    """CPU time (user + system) a process has used so far [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


#: Deliveries of one lockstep step: load_cell to the controller, command to the twin,
#: controller_state to the trial's client.
DELIVERIES_PER_STEP = 3


def floor(node, executor, exchanges: int, pong_pid: int) -> tuple[float, float, float, float]:
    """Ping-pong exchanges per second, median and p99 round trip [s], and the CPU time of one
    delivery [s] (both processes' CPU over the timed exchanges / two deliveries each)."""
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand

    got: list[int] = []
    node.create_subscription(ActuatorCommand, "pong", lambda m: got.append(1), 100)
    pub = node.create_publisher(FluidPressure, "ping", 100)
    spin_until(executor, lambda: pub.get_subscription_count() > 0, 30, "the pong node")
    msg = FluidPressure()
    rtt = np.empty(exchanges)
    # Warm up, then time each exchange.
    for i in range(-200, exchanges):
        if i == 0:
            cpu0 = time.process_time() + cpu_s(pong_pid)
        n = len(got)
        t0 = time.perf_counter()
        pub.publish(msg)
        while len(got) == n:
            executor.spin_once(timeout_sec=1.0)
        if i >= 0:
            rtt[i] = time.perf_counter() - t0
    delivery_cpu_s = (time.process_time() + cpu_s(pong_pid) - cpu0) / (2 * exchanges)
    rate = exchanges / rtt.sum()
    return rate, float(np.median(rtt)), float(np.percentile(rtt, 99)), delivery_cpu_s


def lockstep(node, trials: int, pids: list[int]) -> tuple[list[float], list[float]]:
    """Steps per second of 1-s lockstep trials through the real twin and controller, and the
    CPU time per step [s] of the processes ``pids`` and of this one (the client), summed
    over the timed trials."""
    from sftb_controller.chirp import thesis_chirp
    from sftb_optimizer.ros.live import LoopClient

    client = LoopClient(node)
    client.wait_ready()
    rates, steps = [], 0
    for i in range(trials + 1):
        if i == 1:  # the first trial warms caches up
            cpu0 = [cpu_s(pid) for pid in pids] + [time.process_time()]
        t0 = time.perf_counter()
        trial = client.run_trial(thesis_chirp(noise_seed=i), period_s=1e-4)
        if i:
            rates.append(trial.t.size / (time.perf_counter() - t0))
            steps += trial.t.size
    cpu1 = [cpu_s(pid) for pid in pids] + [time.process_time()]
    return rates, [(b - a) / steps for a, b in zip(cpu0, cpu1, strict=True)]


def realtime(node, executor, duration_s: float, period_s: float) -> tuple[int, int, int]:
    """(samples, controller deadline misses, twin gaps > 1.5 periods) over the run.

    The bench listens to ``controller_state`` only (one message per sample, stamped with
    the sample's stamp) and reads the stamp straight from the CDR bytes of a raw
    subscription, so that the observer costs the two loop processes as little CPU as
    possible on a two-core machine. The run starts after :data:`WARMUP_S` of the loop (its
    start-up: discovery, a watchdog trip before the first sample, lazy imports) and counts
    only samples stamped after the last one seen by then.
    """
    from rclpy.serialization import deserialize_message

    from sftb_msgs.msg import ControllerState
    from sftb_optimizer.recording.mcap_format import leading_stamp_ns
    from sftb_sim.rosutil import sample_qos

    raw: list[bytes] = []
    node.create_subscription(
        ControllerState, "/sftb/controller_state", raw.append, sample_qos(), raw=True
    )
    spin_until(executor, lambda: len(raw) > 100, 30, "the real-time loop")
    warm_end = time.monotonic() + WARMUP_S
    while time.monotonic() < warm_end:
        executor.spin_once(timeout_sec=0.05)
    first = deserialize_message(raw[-1], ControllerState)
    start_ns = leading_stamp_ns(raw[-1])
    raw.clear()
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    last = deserialize_message(raw[-1], ControllerState)
    ns = np.array([leading_stamp_ns(m) for m in raw], dtype=np.int64)
    ns = ns[ns > start_ns]
    late = int(np.count_nonzero(np.diff(ns) > 1.5 * period_s * 1e9))
    return ns.size, last.deadline_misses - first.deadline_misses, late


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="real-time run [s]")
    parser.add_argument("--trials", type=int, default=3, help="lockstep trials to time")
    parser.add_argument(
        "--rt-priority", type=int, default=0, metavar="N",
        help="twin and controller under SCHED_FIFO priority N (0 = normal scheduling)",
    )  # fmt: skip
    parser.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.pong:
        pong()
        return 0

    from sftb_sim.rosutil import apply_network_defaults, make_executor
    from sftb_sim.supervise import ProcessGroup

    # This process (floor, trial client, observer) loads the same Fast DDS profile as the
    # nodes: a participant left on the defaults would be sent to over shared memory.
    apply_network_defaults()
    import rclpy

    env = dict(os.environ, ROS_DOMAIN_ID=str(150 + os.getpid() % 50))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    rclpy.init()
    print("live loop benchmarks (same run, same machine; ratios against the rclpy floor)")

    quiet = Path(os.devnull)  # the nodes' logs: not read here
    with ProcessGroup(env) as group:
        echo = group.start(sys.executable, HERE, "--pong", log=quiet)
        node = rclpy.create_node("bench_floor")
        executor = make_executor(node.context)
        executor.add_node(node)
        rate_floor, rtt_median, rtt_p99, delivery_s = floor(node, executor, 10_000, echo.pid)
    print(
        f"1) rclpy ping-pong floor: {rate_floor:.0f} exchanges/s "
        f"(round trip median {rtt_median * 1e3:.3f} ms, p99 {rtt_p99 * 1e3:.3f} ms); "
        f"one reliable delivery costs {delivery_s * 1e6:.0f} us of CPU"
    )

    rt_arg = f"--rt-priority={args.rt_priority}"
    with ProcessGroup(env) as group:
        group.start("sftb-twin", rt_arg, log=quiet)
        group.start(
            "sftb-controller", rt_arg, "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7", log=quiet
        )
        lockstep_node = rclpy.create_node("bench_lockstep")
        rates, step_cpu_s = lockstep(lockstep_node, args.trials, [p.pid for p in group.started])
    # Observers of earlier stages would otherwise keep receiving (and costing CPU).
    node.destroy_node()
    lockstep_node.destroy_node()
    best = max(rates)
    verdict = "goal met" if best >= 3000 else "goal missed"
    sched = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "normal scheduling"
    cores = len(os.sched_getaffinity(0))
    bound = cores / (DELIVERIES_PER_STEP * delivery_s)
    twin_us, controller_us, client_us = (c * 1e6 for c in step_cpu_s)
    print(
        f"2) lockstep, 1-s trial at Ts = 1e-4 s ({sched}): {best:.0f} steps/s best of {len(rates)} "
        f"({', '.join(f'{r:.0f}' for r in rates)}); ratio to the floor {best / rate_floor:.2f}; "
        f"1-s trial in {10001 / best:.2f} s wall -> goal 3000 steps/s: {verdict}\n"
        f"   CPU per step: twin {twin_us:.0f} us, controller {controller_us:.0f} us, client "
        f"{client_us:.0f} us = {sum(step_cpu_s) * 1e6:.0f} us on {cores} cores "
        f"(<= {cores / sum(step_cpu_s):.0f} steps/s); {DELIVERIES_PER_STEP} deliveries per step "
        f"at the floor's cost bound it to {bound:.0f} steps/s ({best / bound:.2f} of it)"
    )

    period = 1e-3
    rt = [rt_arg, "--ros-args", "-p", "mode:=realtime"]
    rt += ["-p", f"period:={period}"]
    with ProcessGroup(env) as group:
        group.start("sftb-twin", *rt, log=quiet)
        group.start("sftb-controller", *rt, "-p", "kp:=1e-8", "-p", "ki:=5e-8", log=quiet)
        node = rclpy.create_node("bench_realtime")
        executor = make_executor(node.context)
        executor.add_node(node)
        samples, misses, late = realtime(node, executor, args.duration, period)
    share = misses / max(samples, 1)
    verdict = "goal met" if share <= 1e-3 else "goal missed"
    print(
        f"3) real time at 1 kHz for {args.duration:g} s ({sched}): {samples} samples "
        f"({samples / args.duration:.0f}/s), controller deadline misses {misses} "
        f"({share:.3%}), twin late steps {late} ({late / max(samples, 1):.3%}); period / "
        f"floor round trip = {period / rtt_median:.1f} -> goal <= 0.1 % misses: {verdict}"
    )
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
