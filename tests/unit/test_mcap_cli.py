"""``sftb-mcap``: summary, recover and bad input (record: tests/ros/test_mcap_record.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from cdr_samples import CLOCK, FLUID, chunk_indexes, clock_cdr, fluid_cdr
from recording_checks import check_recording
from rosbags.highlevel import AnyReader

from sftb_optimizer.cli.mcap_cli import main
from sftb_optimizer.recording.mcap_io import TrialRecording
from sftb_optimizer.recording.mcap_read import read_messages, read_metadata

PERIOD_NS = 100_000  # the loop's period, 1e-4 s


@pytest.fixture
def trial_file(tmp_path) -> Path:
    path = tmp_path / "trial.mcap"
    with TrialRecording(path, {"trial_id": "cli", "kp": 1e-7}) as rec:
        for k in range(3000):  # 0.3 s of samples
            rec.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000)
            rec.write("/clock", CLOCK, clock_cdr(k * 100_000), k * 100_000)
        rec.add_metadata("sftb_trial", {"iae": 1418.5})
    return path


def run(*args: str) -> tuple[int, str, str]:
    done = subprocess.run(["sftb-mcap", *args], capture_output=True, text=True, timeout=120)
    return done.returncode, done.stdout, done.stderr


def test_summary_lists_topics_counts_time_range_and_metadata(trial_file, capsys):
    assert main(["summary", str(trial_file)]) == 0
    out = capsys.readouterr().out
    assert "profile ros2" in out and "messages: 6000 in 3 chunks" in out
    assert "log time: 0 .. 299900000 ns (span 299900000 ns = 0.299900000 s" in out
    assert (
        "/sftb/load_cell  sensor_msgs/msg/FluidPressure       3000       3000  0 .. 299900000"
        in out
    )
    assert (
        "/clock           rosgraph_msgs/msg/Clock             3000       3000  0 .. 299900000"
        in out
    )
    assert "metadata rosbag2: rosbag2 bag metadata, version 9" in out
    assert "metadata sftb_trial:" in out
    assert "  trial_id = cli" in out and "  kp = 1e-07" in out and "  iae = 1418.5" in out


def test_summary_tells_messages_from_samples(tmp_path, capsys):
    """A sample recorded twice (a file from before each-sample-once, or another writer) shows
    as one more message than samples."""
    path = tmp_path / "twice.mcap"
    with TrialRecording(path) as rec:
        for k in (0, 1, 1, 2):
            rec.write("/sftb/load_cell", FLUID, fluid_cdr(k * PERIOD_NS, k), k * PERIOD_NS)
    assert main(["summary", str(path)]) == 0
    out = capsys.readouterr().out
    assert (
        "/sftb/load_cell  sensor_msgs/msg/FluidPressure          4          3  0 .. 200000" in out
    )


def test_recover_rebuilds_a_file_cut_short(trial_file, tmp_path):
    cut = tmp_path / "cut.mcap"
    last = chunk_indexes(trial_file)[-1]
    cut.write_bytes(trial_file.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    fixed = tmp_path / "fixed.mcap"
    code, out, err = run("recover", str(cut), str(fixed))
    assert code == 0, err
    assert (
        "recovered 4000 messages, 2 schemas and 2 channels (ids kept) from 2 intact chunks" in out
    )
    assert "cut short" in out and out.rstrip().endswith("last log time 199900000 ns")
    assert len(read_messages(fixed)) == 4000
    check_recording(fixed, (0, 1999 * 100_000), {"/sftb/load_cell": 2000, "/clock": 2000})
    with AnyReader([fixed]) as reader:
        assert reader.message_count == 4000
    meta = read_metadata(fixed)
    assert meta["sftb_trial"]["trial_id"] == "cli"
    assert meta["sftb_recovery"]["complete"] == "false"
    code, out, _ = run("summary", str(fixed))
    assert code == 0 and "metadata sftb_recovery:" in out


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ([], "the following arguments are required: command"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["summary", "{tmp}/missing.mcap"], "missing.mcap: no such file"),
        (["summary", "{tmp}/junk.mcap"], "junk.mcap: not an MCAP file"),
        (["summary", "{tmp}/cut.mcap"], "cut short (no footer); use sftb-mcap recover"),
        (["recover", "{tmp}/junk.mcap", "{tmp}/o.mcap"], "junk.mcap: not an MCAP file"),
        (["recover", "{tmp}/cut.mcap", "{tmp}/cut.mcap"], "the output must not be the input"),
        (["recover", "{tmp}/cut.mcap", "{tmp}/no/such/dir/o.mcap"], "No such file or directory"),
        (["record", "--out", "{tmp}/r.mcap", "--duration", "0"], "--duration 0: must be > 0"),
        (["record", "--out", "{tmp}/r.mcap", "--namespace", "sftb"], "must start with '/'"),
        (["record", "--out", "{tmp}/no/r.mcap"], "does not exist"),
        (["record", "--duration", "1"], "the following arguments are required: --out"),
        (["record", "--out", "{tmp}/r.mcap", "--duration", "x"], "invalid float value: 'x'"),
        (["record", "--out", "{tmp}/r.mcap", "--time-base", "sim"], "invalid choice: 'sim'"),
        (["play", "{tmp}/cut.mcap"], "cut short (no footer); use sftb-mcap recover"),
        (["play", "{tmp}/junk.mcap", "--rate", "0"], "--rate 0: must be > 0"),
        (["export", "{tmp}/junk.mcap"], "junk.mcap: not an MCAP file"),
        (["export", "{tmp}/ok.mcap", "--format", "xls"], "invalid choice: 'xls'"),
        (["export", "{tmp}/ok.mcap", "--topics", "/nope"], "no topic /nope (it has /clock, /sftb"),
    ],
)
def test_bad_input_exits_2_with_one_line(trial_file, tmp_path, capsys, args, reason):
    (tmp_path / "junk.mcap").write_bytes(b"this is not mcap data")
    (tmp_path / "cut.mcap").write_bytes(trial_file.read_bytes()[:-100])
    (tmp_path / "ok.mcap").write_bytes(trial_file.read_bytes())
    args = [a.format(tmp=tmp_path) for a in args]
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sftb-mcap: error: "), captured.err
    assert reason in lines[0]
    assert captured.out == ""


def test_the_installed_entry_point_reports_bad_input(tmp_path):
    code, out, err = run("summary", str(tmp_path / "nothing.mcap"))
    assert code == 2 and out == "" and err.strip().endswith("nothing.mcap: no such file")


#: How long a stopped recorder may take to get back the samples it missed [s]. With Fast DDS's
#: default heartbeat (3 s) the rest came 6 s after the last publish, measured three times;
#: with a 20-ms heartbeat 0.55-0.59 s, most of it the recorder's own work (the profile's is
#: 100 ms since 2026-12-24).
