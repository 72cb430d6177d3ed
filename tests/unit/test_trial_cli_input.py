"""The trial and optimize clients refuse bad input before they look for ROS: exit 2, one line."""

from __future__ import annotations

import subprocess


def test_bad_input_exits_2_naming_the_field(ros_env):
    cases = {
        ("sftb-trial", "--f0", "5", "--f1", "5"): "--f1: f1_hz must be > f0_hz",
        ("sftb-trial", "--duration", "0"): "--duration: duration_s must be > 0",
        ("sftb-trial", "--kp", "1e-7"): "--ki: give both gains or neither",
        ("sftb-trial", "--kp", "-1", "--ki", "0"): "argument --kp: must be finite and >= 0",
        ("sftb-trial", "--kind", "custom"): "--kind: kind 'custom' needs exactly one of",
        ("sftb-optimize", "--starts", "0"): "--starts: must be 1 to 256 (got 0)",
        ("sftb-optimize", "--min-pm", "nan"): "argument --min-pm: must be finite and > 0",
        ("sftb-optimize", "--f1", "0.5"): "--f1: f1_hz must be > f0_hz",
    }
    for argv, reason in cases.items():
        out = subprocess.run(argv, capture_output=True, text=True, timeout=60, env=ros_env)
        assert out.returncode == 2, (argv, out.stderr)
        assert out.stderr.count("\n") == 1 and reason in out.stderr, (argv, out.stderr)
        assert out.stdout == ""
