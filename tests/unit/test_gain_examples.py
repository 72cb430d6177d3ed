"""Every gain example a user may copy (the README's command lines, every ``--help``) passes the
controller's real checks on the loop it names (issue 12 item 7).

An example is a command-line form: ``-p kp:=X -p ki:=Y``, ``--kp X --ki Y`` or
``--set kp=X --set ki=Y``; its period comes from ``period:=``/``--period`` on the same line
(default 1e-4 s), the RFTB's model when the line names a channel or the RFTB. The expected
verdict is also checked against python-control's margins (the oracle).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import re
from pathlib import Path

import pytest
from control_oracle import control_margins

from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_controller.supervisor import GainEnvelope, check_gains
from sftb_sim.chain import load_description
from sftb_sim.plant import PlantParameters

ROOT = Path(__file__).resolve().parents[2]
_NUMBER = r"([0-9.]+(?:e-?[0-9]+)?)"
_FORMS = [
    re.compile(rf"kp:={_NUMBER}\b.*?ki:={_NUMBER}"),
    re.compile(rf"--kp[ =]{_NUMBER}\b.*?--ki[ =]{_NUMBER}"),
    re.compile(rf"--set kp={_NUMBER}\b.*?--set ki={_NUMBER}"),
]
_PERIOD = re.compile(rf"(?:period:=|--period[ =]){_NUMBER}")


def gain_examples(text: str) -> list[tuple[str, float, float, float]]:
    """(line, kp, ki, period) of every command-line gain example in ``text``."""
    found = []
    for line in text.splitlines():
        for form in _FORMS:
            for kp, ki in form.findall(line):
                period = _PERIOD.search(line)
                found.append(
                    (line.strip(), float(kp), float(ki), float(period[1]) if period else 1e-4)
                )
    return found


def _model(line: str):
    if re.search(r"rftb|/left|/right", line):
        return load_description("rftb").model()
    return PlantParameters()


def _readme_examples():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    code = "\n".join(line for line in text.splitlines() if line.startswith("    "))
    return gain_examples(code)


ENTRY_POINTS = [
    "sftb_controller.node", "sftb_controller.gains_cli", "sftb_optimizer.cli.codesign_cli",
    "sftb_optimizer.cli.trial_cli", "sftb_optimizer.cli.optimize_cli",
    "sftb_optimizer.cli.calibrate_cli",
    "sftb_optimizer.cli.disturbance_cli", "sftb_optimizer.cli.mcap_cli", "sftb_optimizer.cli.demo",
    "sftb_optimizer.ros.node", "sftb_sim.twin_node", "sftb_sim.bridge.node",
]  # fmt: skip


def _help_texts() -> list[str]:
    texts = []
    for name in ENTRY_POINTS:
        module = importlib.import_module(name)
        if not hasattr(module, "build_parser"):  # sftb-demo builds its parser in main
            out = io.StringIO()
            with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
                module.main(["--help"])
            texts.append(out.getvalue())
            continue
        parser = module.build_parser()
        texts.append(parser.format_help())
        actions = getattr(parser, "_subparsers", None)
        for action in actions._group_actions if actions else ():
            texts.extend(sub.format_help() for sub in getattr(action, "choices", {}).values())
    return texts


def test_the_readme_has_gain_examples_and_each_passes_the_checks():
    examples = _readme_examples()
    assert len(examples) >= 6, examples  # the quick start, the trial, the bridge, the RFTB
    for line, kp, ki, period in examples:
        model = _model(line)
        verdict = check_gains(kp, ki, GainEnvelope(), model, period, 1)
        gm, pm = control_margins(model, kp, ki, period)
        assert gm >= MIN_GAIN_MARGIN_DB and pm >= MIN_PHASE_MARGIN_DEG, (line, gm, pm)
        assert "stable at period" in verdict, (line, verdict)


def test_every_help_gain_example_passes_the_checks():
    texts = _help_texts()
    controller_help = texts[0]
    examples = [e for text in texts for e in gain_examples(text)]
    assert gain_examples(controller_help), controller_help  # it shows an example
    for line, kp, ki, period in examples:
        check_gains(kp, ki, GainEnvelope(), PlantParameters(), period, 1)
        gm, pm = control_margins(PlantParameters(), kp, ki, period)
        assert gm >= MIN_GAIN_MARGIN_DB and pm >= MIN_PHASE_MARGIN_DEG, (line, gm, pm)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("sftb-controller --ros-args -p kp:=1e-6 -p ki:=1e-5", [(1e-6, 1e-5, 1e-4)]),
        ("-p period:=0.002 -p kp:=3e-8 -p ki:=3e-7", [(3e-8, 3e-7, 0.002)]),
        ("sftb-gains set --kp 2e-7 --ki 2e-6", [(2e-7, 2e-6, 1e-4)]),
        ("evaluate --period 1e-3 --set kp=1e-7 --set ki=1e-6", [(1e-7, 1e-6, 1e-3)]),
    ],
)
def test_the_parser_finds_the_forms_the_issue_named(text, expected):
    assert [e[1:] for e in gain_examples(text)] == expected
