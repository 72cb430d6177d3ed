"""Each node's parameters as a user meets them (issue 14, item 5): every parameter the
running node declares is in its ``--help`` with its default, and the node describes it
(meaning with a unit or the choices) and says whether it is fixed at start."""

from __future__ import annotations

import re
import subprocess

import pytest
from conftest import spin_until

pytestmark = pytest.mark.sim_time

#: The ROS client library's own parameters, not the node's.
RCL_OWN = {"use_sim_time", "start_type_description_service"}
#: A unit in brackets, the choices (a|b), or what a name or path parameter names.
UNIT_OR_KIND = re.compile(r"\[[^\]]+\]|\w\|\w|node|file|path|director|who|model")


def described(node, server: str) -> dict[str, object]:
    """name -> ParameterDescriptor of every parameter the running node ``server`` has."""
    from rcl_interfaces.srv import DescribeParameters, ListParameters

    lister = node.create_client(ListParameters, f"{server}/list_parameters")
    spin_until(node, lister.service_is_ready, 60, what=f"{server}'s parameters")
    future = lister.call_async(ListParameters.Request())
    spin_until(node, future.done, what=f"{server}'s parameter list")
    names = [n for n in future.result().result.names if n not in RCL_OWN]
    describer = node.create_client(DescribeParameters, f"{server}/describe_parameters")
    future = describer.call_async(DescribeParameters.Request(names=names))
    spin_until(node, future.done, what=f"{server}'s parameter descriptions")
    return dict(zip(names, future.result().descriptors, strict=True))


@pytest.mark.parametrize(
    ("program", "server", "args"),
    [
        ("sftb-twin", "/sftb/twin", ["-p", "run_steps:=1"]),
        ("sftb-controller", "/sftb/controller", []),
        ("sftb-optimizer", "/sftb/optimizer", []),
    ],
)
def test_help_lists_every_declared_parameter_with_default_unit_and_mode(
    procs, ros_node, tmp_path, program, server, args
):
    procs.start(program, "--ros-args", *args, cwd=str(tmp_path))
    help_text = subprocess.run(
        [program, "--help"], capture_output=True, text=True, timeout=60, env=procs.env
    ).stdout
    section = help_text.split("parameters (--ros-args", 1)[1].split("\n\noptions:")[0]
    lines: dict[str, str] = {}  # parameter -> its help entry (continuation lines joined)
    name = ""
    for line in section.splitlines()[1:]:
        if line.startswith("      "):
            lines[name] += " " + line.strip()
        elif line.strip():
            name = line.split()[0]
            lines[name] = line.strip()
    descriptors = described(ros_node, server)
    hidden = {"start_time_ns"}  # the twin's start, set by itself (it breaks a tie of twins)
    assert set(descriptors) - hidden == set(lines), help_text
    for name, descriptor in descriptors.items():
        if name in hidden:
            continue
        entry = lines[name]
        assert "(default " in entry, entry
        assert ("; read-only)" in entry) == descriptor.read_only, (entry, descriptor)
        assert descriptor.description and descriptor.description in " ".join(entry.split())
        assert UNIT_OR_KIND.search(descriptor.description), (name, descriptor.description)
