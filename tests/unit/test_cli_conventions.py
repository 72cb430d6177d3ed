"""Every entry point's command line follows one convention (pure: the parsers, no ROS).

The entry points are read from the packages' ``setup.cfg`` (``console_scripts``), so a new
tool is checked as soon as it exists: one meaning per option name across tools (a renamed
option's old spelling is only an error naming the new one), ``--json`` always a flag, every
default shown in ``--help``, and a unit for every number.
"""

from __future__ import annotations

import argparse
import importlib
import re

import pytest
from conftest import console_scripts

#: What each option name means wherever it appears: a pattern its help text must match.
#: An option name used by two or more tools must be here.
MEANINGS = {
    "--namespace": r"namespace",
    "--name": r"node name",
    "--rt-priority": r"SCHED_FIFO priority",
    "--timeout": r"seconds to wait",
    "--json": r"(print|as) .*JSON",
    "--out": r"(folder|write|file|MCAP)",
    "--seed": r"noise seed|seed of the sensor noise",
    "--period": r"period \[s\]",
    "--delay": r"command delay \[samples\]",
    "--duration": r"trial duration \[s\]|seconds of wall time",
    "--set": r"override a parameter|plant field",
    "--params": r"params file|parameter file",
    "--plot": r"write .*(PNG|loop views)",
    "--mode": r"controller|integrated",
    "--objective": r"index to minimise",
    "--ceilings": r"sensitivity ceilings",
    "--band": r"band of the sensitivity maxima",
    "--starts": r"local searches",
    "--global": r"differential evolution",
    "--robust": r"margin floor over",
    "--min-gm": r"gain-margin floor \[dB\]",
    "--min-pm": r"phase-margin floor \[deg\]",
    "--kind": r"sweep",
    "--f0": r"start frequency \[Hz\]",
    "--f1": r"end frequency \[Hz\]",
    "--amplitude": r"amplitude \[Pa\]",
    "--offset": r"offset \[Pa\]",
    "--breakpoint": r"frequency F_HZ \[Hz\] at\s+time T_S \[s\]",
    "--kp": r"proportional gain .*\[V/Pa\]",
    "--ki": r"integral gain .*\[V/\(Pa.s\)\]",
    "--trial-id": r"name of the trial and its files",
    "--topics": r"only these topics",
    "--loop": r"loop model",
    "--optimizer": r"the sftb-optimizer node",
}
#: Retired names: each is only an error that names its successor, in every tool.
RENAMED = {"--node": ("--optimizer", "--controller", "--out-node")}
#: Words that stand for a unit in a help text (ratios, counts, factors).
UNITLESS = re.compile(
    r"\[|seconds|port\b|fraction|factor|multiples|count|speed|samples|seed|priority|local|evaluations"
)


def entry_points() -> dict[str, str]:
    """``command -> module`` of every console entry point (:func:`conftest.console_scripts`)."""
    return {command: target.split(":")[0] for command, target in console_scripts().items()}


def parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    """``(command [sub-command], parser)`` of every entry point and its sub-commands."""
    out = []
    for command, module in sorted(entry_points().items()):
        stack = [(command, importlib.import_module(module).build_parser())]
        while stack:
            name, parser = stack.pop()
            out.append((name, parser))
            for action in parser._actions:
                if isinstance(action, argparse._SubParsersAction):
                    stack += [(f"{name} {sub}", p) for sub, p in action.choices.items()]
    return out


def options(parser: argparse.ArgumentParser):
    """The parser's optional arguments as ``(name, action)`` (long names; help excluded)."""
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        for name in action.option_strings:
            if name.startswith("--"):
                yield name, action


ALL = parsers()


def test_every_entry_point_is_walked():
    commands = {name.split()[0] for name, _ in ALL}
    assert commands == set(entry_points()) and len(commands) == 14, commands


def test_one_meaning_per_option_name_across_tools():
    used: dict[str, set[str]] = {}
    for command, parser in ALL:
        for name, action in options(parser):
            if action.help != argparse.SUPPRESS:
                used.setdefault(name, set()).add(command.split()[0])
    shared = {name for name, tools in used.items() if len(tools) > 1}
    assert shared <= set(MEANINGS), f"shared option names without a stated meaning: {shared}"
    wrong = [
        (command, name, action.help)
        for command, parser in ALL
        for name, action in options(parser)
        if name in MEANINGS
        and action.help != argparse.SUPPRESS
        and not re.search(MEANINGS[name], action.help or "")
    ]
    assert not wrong, wrong


@pytest.mark.parametrize("old", sorted(RENAMED))
def test_a_retired_option_name_is_an_error_naming_the_new_one(old, capsys):
    seen = 0
    for command, parser in ALL:
        actions = dict(options(parser))
        if old not in actions:
            continue
        seen += 1
        assert actions[old].help == argparse.SUPPRESS, command  # not in --help
        with pytest.raises(SystemExit) as exit_:
            parser.parse_known_args([old, "x"])
        assert exit_.value.code == 2, command
        err = capsys.readouterr().err
        new = next(n for n in RENAMED[old] if f"{old} is now {n}" in err)
        assert new in dict(options(parser)), (command, err)
    assert seen >= 5  # sftb-trial, -optimize, -disturbance, -gains, -calibrate


def test_json_is_always_a_flag():
    found = [
        (command, action)
        for command, parser in ALL
        for name, action in options(parser)
        if name == "--json"
    ]
    assert len(found) >= 6
    for command, action in found:
        assert action.nargs == 0 and action.const is True, command  # store_true: never a path


def test_every_default_is_shown_in_help():
    missing = []
    for command, parser in ALL:
        for name, action in options(parser):
            flag = action.nargs == 0
            if action.help == argparse.SUPPRESS or action.default is None or flag:
                continue
            if action.default == [] and isinstance(action, argparse._AppendAction):
                continue  # repeatable: nothing given is nothing
            if "default" not in (action.help or ""):
                missing.append((command, name, action.default))
    assert not missing, missing


def test_every_number_has_a_unit():
    missing = []
    for command, parser in ALL:
        for name, action in options(parser):
            if action.help == argparse.SUPPRESS or action.nargs == 0:
                continue
            numeric = action.type in (int, float) or getattr(action.type, "__name__", "") in (
                "convert",  # optimizer_client.number
            )
            if numeric and not UNITLESS.search(f"{action.help} {action.metavar or ''}"):
                missing.append((command, name, action.help))
    assert not missing, missing


def test_calibrate_help_prints_percent_once():
    calibrate = dict(ALL)["sftb-calibrate"]
    text = calibrate.format_help()
    assert "%%" not in text and "95 %" in text


class _Graph:
    """A stand-in for an rclpy node's view of the graph (names and namespaces)."""

    def __init__(self, *names: str) -> None:
        self.names = [(n.rsplit("/", 1)[1], n.rsplit("/", 1)[0] or "/") for n in names]

    def get_node_names_and_namespaces(self):
        return self.names


def test_without_the_optimizer_the_client_names_what_the_graph_has():
    from sftb_optimizer.ros.optimizer_client import elsewhere, graph_hint

    rftb = _Graph("/sftb/twin", "/sftb/left/controller", "/sftb/right/controller")
    assert elsewhere(rftb, "/sftb/optimizer") == []
    assert graph_hint(rftb, "/sftb/optimizer") == (
        "the graph has controllers in /sftb/left, /sftb/right but no sftb-optimizer (one per "
        "channel of a chain rig: start sftb-optimizer in /sftb and run sftb-disturbance)"
    )
    other = _Graph("/rig/twin", "/rig/controller", "/rig/optimizer")
    assert elsewhere(other, "/sftb/optimizer") == ["/rig/optimizer"]
    assert graph_hint(other, "/sftb/optimizer") == (
        "the graph has /rig/optimizer: use --optimizer /rig/optimizer"
    )
    assert graph_hint(_Graph("/sftb/twin"), "/sftb/optimizer") == ""
