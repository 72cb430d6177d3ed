"""What a user sees from the clients, against real processes (issue 17, items 4 and 5).

- The routine end of a lockstep trial (the twin holds, the controller's watchdog commands the
  safe value) is logged at INFO, and a bridge that has had no command yet since its start
  says so at INFO; paths in the output are absolute, whatever the optimizer's ``out_dir``.
- A trial longer than the client's ``--timeout`` is refused before it starts, with the
  expected wall time; nothing is written.
- ``sftb-trial`` and ``sftb-optimize`` against the RFTB (a chain twin) say at once what to
  use instead.
"""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

from conftest import spin_until
from test_bridge_node import Lines, bridge_exe, free_udp_port

KP, KI = 7e-8, 7e-7  # GM 18.7 dB, PM 53 deg at 1e-4 s
WATCHDOG_LINE = "no measurement for 0.5 s: actuator commanded to its safe value"


def run(procs, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout,
                          env=procs.env)  # fmt: skip


def wait_line(lines: Lines, text: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = [s for s in lines.snapshot() if text in s]
        if found:
            return found[-1]
        time.sleep(0.1)
    raise AssertionError(f"no line with {text!r} in {timeout_s:g} s:\n{lines.text()[-3000:]}")


def test_routine_events_at_info_paths_absolute_long_trial_refused(procs, ros_node, tmp_path):
    from sftb_msgs.srv import RunTrial

    # A bridge with no controller yet (own namespace, UDP on free loopback ports, no DAQ).
    bridge = procs.start(
        bridge_exe(), "--namespace", "/quiet", "--ros-args", "-p", "adapter:=udp",
        "-p", "period:=0.01", "-p", f"udp_bind_port:={free_udp_port()}",
        "-p", f"udp_peer_port:={free_udp_port()}",
    )  # fmt: skip
    bridge_err = Lines(bridge.stderr)
    # A real-time controller for it, started before any rig: its watchdog trips before the
    # first sample and sends its safe value; nothing was driven, so neither it nor the bridge
    # (which then hears nothing more from it) reports a fault.
    realtime = procs.start(
        "sftb-controller", "--namespace", "/quiet", "--ros-args", "-p", "mode:=realtime",
        "-p", "period:=0.01", "-p", f"kp:={KP}", "-p", f"ki:={KI}",
    )  # fmt: skip
    realtime_err = Lines(realtime.stderr)
    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1")
    controller = procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}")
    controller_err = Lines(controller.stderr)
    # out_dir relative to the optimizer's working directory: printed paths are absolute.
    procs.start("sftb-optimizer", "--ros-args", "-p", "out_dir:=rel", cwd=tmp_path)
    service = ros_node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    spin_until(ros_node, service.service_is_ready, 60, what="the optimizer")

    out = run(procs, "sftb-trial", "--duration", "0.2", "--trial-id", "short")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.splitlines()[-1] == f"  recording: {tmp_path / 'rel' / 'short.mcap'}"
    # The twin holds after the trial's last sample: routine, INFO (the safe value all the
    # same: the line says so); never at ERROR.
    line = wait_line(controller_err, WATCHDOG_LINE, 10)
    assert line.startswith("[INFO]") and "holds after sample 0.2 s" in line, line
    assert not [s for s in controller_err.snapshot() if s.startswith("[ERROR]")]

    # 60 s at 1e-4 s is 600 001 lockstep samples: at the stated 2 000 samples/s (or the rate
    # of a trial that ran 2 s or more, the optimizer's lockstep_steps_per_s: below 6 000
    # samples/s on two cores) more than 100 s, so a --timeout of 100 s is refused before
    # anything runs.
    started = time.monotonic()
    long = run(procs, "sftb-trial", "--duration", "60", "--timeout", "100", "--trial-id", "long")
    assert long.returncode == 2, long.stdout + long.stderr
    said = re.search(
        r"refused: a 60-s trial is 600001 lockstep samples at Ts = 0.0001 s: about (\d+) s at "
        r"(\d+) samples/s \((?:measured on the latest trial|expected)\), longer than "
        r"--timeout \d+ s: give --timeout (\d+) or more",
        long.stderr,
    )
    assert said, long.stderr
    expected_s, rate, advised_s = (int(g) for g in said.groups())
    assert abs(expected_s - 600_001 / rate) <= 1 + expected_s / rate  # rounded rate
    assert advised_s > expected_s > 100
    assert time.monotonic() - started < 30
    assert not list((tmp_path / "rel").glob("long*"))  # nothing written

    # The bridge's command watchdog at start, before any command: INFO, not ERROR.
    line = wait_line(bridge_err, "controller_silent: no command", 30)
    assert line.startswith("[INFO]") and "no command received yet since start" in line, line
    line = wait_line(realtime_err, "no measurement for", 30)
    assert line.startswith("[INFO]") and "no measurement since start" in line, line
    time.sleep(1.0)  # the bridge's watchdog again after the controller's safe value
    for lines in (bridge_err, realtime_err):
        assert not [s for s in lines.snapshot() if s.startswith("[ERROR]")], lines.text()


def test_clients_against_the_rftb_say_what_to_use_instead(procs, ros_node, tmp_path):
    from sftb_msgs.srv import RunTrial

    procs.start("sftb-twin", "--ros-args", "-p", "model:=rftb", "-p", "period:=0.001")
    for channel in ("left", "right"):
        procs.start("sftb-controller", "--namespace", f"/sftb/{channel}", "--ros-args",
                    "-p", "kp:=5e-6", "-p", "ki:=4.8e-4", "-p", "period:=0.001")  # fmt: skip
    procs.start("sftb-optimizer", "--ros-args", "-p", "period:=0.001", "-p",
                f"out_dir:={tmp_path}")  # fmt: skip
    service = ros_node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    spin_until(ros_node, service.service_is_ready, 60, what="the optimizer")
    advice = (
        "/sftb/twin is a chain rig with channels left, right (controllers "
        "/sftb/left/controller, /sftb/right/controller): chirp trials and co-design are for "
        "the SFTB only; for this rig run sftb-disturbance"
    )
    for command in (["sftb-trial", "--duration", "0.2"], ["sftb-optimize", "--mode", "controller"]):
        out = run(procs, *command)
        assert out.returncode == 1, out.stdout + out.stderr
        assert advice in out.stdout, out.stdout
        assert "objective 0 -> 0" not in out.stdout  # no report full of zeros
    # The optimizer reads the graph at once; it used to wait 10 s for the missing
    # /sftb/controller's parameters (then print zeros). What remains after the goal's
    # acceptance is the action's round trips (1.2-2.7 s measured on the loaded machine).
    took = re.search(r"failed after (\d+\.\d) s", out.stderr)
    assert took and float(took.group(1)) < 8.0, out.stderr
    assert not list(Path(tmp_path).glob("*.mcap"))  # refused: nothing recorded
