"""The project's transport (UDPv4 on 127.0.0.1) beside shared memory, in one run.

Run from the repository root after ``ros_ws/bootstrap.sh``::

    . ros_ws/env.sh && python bench/bench_transport.py [--repeats 2] [--duration 20]

Runs ``bench/bench_live.py`` (rclpy round-trip floor, lockstep steps/s, 1-kHz real-time
deadline misses) once per arm and repeat, the arms alternating so that the machine's load
drifts over both alike:

- ``udp``: the project's Fast DDS profile (``sftb_sim/fastdds_profiles.xml``), user data
  on UDPv4 127.0.0.1 only;
- ``shm``: the same file without its participant profile, i.e. what rmw_fastrtps does under
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (shared memory for user data, UDPv4 for
  discovery), the transport before issue 19.

Every process of an arm (the bench's own included) loads that arm's profile. Printed per
figure: each arm's runs, their mean, the run-to-run spread (max - min over an arm's runs)
and the ratio udp / shm.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

from sftb_sim.rosutil import FASTDDS_PROFILES

BENCH_LIVE = Path(__file__).resolve().with_name("bench_live.py")
NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"

#: Figure -> (regex on bench_live's output, unit, True when higher is better).
FIGURES = {
    "floor exchanges/s": (r"floor: (\d+) exchanges/s", "1/s", True),
    "floor round trip median": (r"round trip median ([\d.]+) ms", "ms", False),
    "lockstep steps/s (best)": (r"lockstep, .*?: (\d+) steps/s best", "1/s", True),
    "real-time deadline misses": (r"controller deadline misses \d+ \(([\d.]+)%\)", "%", False),
    "real-time twin late steps": (r"twin late steps \d+ \(([\d.]+)%\)", "%", False),
}


def shm_profile(directory: str) -> Path:
    """The project's profile without its participant profile (shared memory for user data)."""
    ET.register_namespace("", NS)
    tree = ET.parse(FASTDDS_PROFILES)
    root = tree.getroot()
    for participant in root.findall(f"{{{NS}}}participant"):
        root.remove(participant)
    path = Path(directory) / "fastdds_shm.xml"
    tree.write(path, xml_declaration=True, encoding="UTF-8")
    return path


def run_arm(profile: Path, duration_s: float, trials: int) -> dict[str, float]:
    """One bench_live run with ``profile`` loaded by every process; its figures."""
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile))
    run = subprocess.run(
        [sys.executable, str(BENCH_LIVE), "--duration", str(duration_s), "--trials", str(trials)],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    if run.returncode != 0:
        raise SystemExit(f"bench_live.py failed with {profile}:\n{run.stderr[-2000:]}")
    figures = {}
    for name, (pattern, _, _) in FIGURES.items():
        found = re.search(pattern, run.stdout)
        if found is None:
            raise SystemExit(f"bench_live.py printed no {name!r}:\n{run.stdout}")
        figures[name] = float(found.group(1))
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="runs per arm (alternating)")
    parser.add_argument("--duration", type=float, default=20.0, help="real-time run [s]")
    parser.add_argument("--trials", type=int, default=3, help="lockstep trials per run")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    runs: dict[str, list[dict[str, float]]] = {"udp": [], "shm": []}
    with tempfile.TemporaryDirectory() as tmp:
        arms = {"udp": FASTDDS_PROFILES, "shm": shm_profile(tmp)}
        for i in range(args.repeats):
            for arm, profile in arms.items():
                print(f"run {i + 1}/{args.repeats}: {arm} ...", flush=True)
                runs[arm].append(run_arm(profile, args.duration, args.trials))
    print(
        "transport: udp = project profile (UDPv4 127.0.0.1), shm = shared memory (before); "
        f"{args.repeats} run(s) each, real time {args.duration:g} s"
    )
    for name, (_, unit, higher) in FIGURES.items():
        cells = []
        for arm in ("udp", "shm"):
            values = [r[name] for r in runs[arm]]
            spread = max(values) - min(values)
            cells.append(
                f"{arm} {statistics.mean(values):.4g} {unit} "
                f"({', '.join(f'{v:.4g}' for v in values)}; spread {spread:.3g})"
            )
        udp, shm = (statistics.mean(r[name] for r in runs[a]) for a in ("udp", "shm"))
        ratio = f"{udp / shm:.2f}" if shm else "n/a"
        better = "higher" if higher else "lower"
        print(f"{name}: {cells[0]} | {cells[1]} | udp/shm {ratio} ({better} is better)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
