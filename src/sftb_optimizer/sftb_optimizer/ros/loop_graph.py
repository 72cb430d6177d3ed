"""Who is on the loop's topics (issue 12 item 6, issue 13 item 1): the optimizer's guards.

A trial or a co-design runs on one SFTB loop only: refused on a chain rig (one controller
per channel), and while the loop's topics have a second (or foreign) publisher. Read from
the ROS graph of the optimizer's loop node.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from sftb_optimizer.ros.live import LoopClient
from sftb_optimizer.trials.live_trial import LiveLoopError
from sftb_sim.contracts import COMMAND_TOPIC, LOAD_CELL_TOPIC, PLANT_PARAMETERS_TOPIC
from sftb_sim.rosutil import publisher_nodes, publisher_problem

#: How long a trial waits for the graph to name every publisher of the loop's topics
#: before it refuses to start on a second (or foreign) one [s]: a node that has just started
#: is listed under its name only after its discovery information arrives.
GRAPH_SETTLE_S = 2.0


class LoopGraph:
    """The loop's partners as the graph shows them.

    Parameters
    ----------
    node
        The rclpy node whose graph is read (the optimizer's loop node).
    client : LoopClient
        The loop's client (names of the twin and the controller; spins while waiting).
    namespace : str
        The loop's namespace.
    source : {"twin", "rig"}
        What the loop runs on (a rig has no twin publishing the model).
    """

    def __init__(self, node: Any, client: LoopClient, namespace: str, source: str) -> None:
        self.node = node
        self.client = client
        self.namespace = namespace
        self.source = source

    def topic(self, name: str) -> str:
        """Full name of the namespace's topic ``name``."""
        return f"{self.namespace.rstrip('/')}/{name}"

    def publishers(self, name: str) -> list[str]:
        """Full names of the nodes publishing the namespace's topic ``name``."""
        return publisher_nodes(self.node, self.topic(name))

    def chain_rig_hint(self) -> str:
        """Why a chirp trial or a co-design cannot run on this namespace's twin ("" when it
        can): it is a chain rig (an RFTB twin publishes ``<channel>/chain_parameters``, one
        controller per channel), and what to use instead. Read from the graph: at once."""
        prefix = self.namespace.rstrip("/") + "/"
        channels = sorted(
            name[len(prefix) : -len("/chain_parameters")]
            for name, _ in self.node.get_topic_names_and_types()
            if name.startswith(prefix)
            and name.endswith("/chain_parameters")
            and name.count("/") == prefix.count("/") + 1
            and self.node.count_publishers(name) > 0
        )
        if not channels:
            return ""
        controllers = ", ".join(f"{prefix}{c}/controller" for c in channels)
        return (
            f"{self.client.twin_node} is a chain rig with channels {', '.join(channels)} "
            f"(controllers {controllers}): chirp trials and co-design are for the SFTB only; "
            "for this rig run sftb-disturbance (its disturbance-rejection trial), and set one "
            f"channel's gains with sftb-gains --controller {prefix}{channels[0]}/controller"
        )

    def require_sftb_loop(self, lookup: Callable[[], Any]) -> Any:
        """``lookup()`` of the SFTB loop's partners, refused at once on a chain rig; when
        the lookup fails (a partner missing), the chain rig's advice instead if the graph
        shows one by then (a twin that has just started is discovered within seconds)."""
        twin = self.source == "twin"
        if twin and (hint := self.chain_rig_hint()):
            raise LiveLoopError(hint)
        try:
            return lookup()
        except LiveLoopError as exc:
            raise LiveLoopError((twin and self.chain_rig_hint()) or str(exc)) from None

    def require_partners(self) -> None:
        """The SFTB loop's twin (not on a rig) and controller answer, and it is one loop
        (:meth:`require_sftb_loop`, :meth:`require_one_loop`); LiveLoopError if not."""
        self.require_sftb_loop(lambda: self.client.require_partners(twin=self.source == "twin"))
        self.require_one_loop()

    def publisher_problem(self, strict: bool = True) -> str:
        """A second (or, ``strict``, foreign) publisher on load_cell, command or the model
        topic, named ("" when the loop is one loop)."""
        twin = self.client.twin_node if self.source == "twin" else None
        expected = {
            self.topic(LOAD_CELL_TOPIC): twin,
            self.topic(COMMAND_TOPIC): self.client.controller_node,
            self.topic(PLANT_PARAMETERS_TOPIC): twin,
        }
        publishers = {t: self.publishers(t.rsplit("/", 1)[1]) for t in expected}
        return publisher_problem(publishers, expected, strict=strict)

    def require_one_loop(self) -> None:
        """Refuse (LiveLoopError naming them) while the loop's topics have a second or
        foreign publisher, after :data:`GRAPH_SETTLE_S` for the graph to name them."""
        deadline = time.monotonic() + GRAPH_SETTLE_S
        while problem := self.publisher_problem():
            if time.monotonic() > deadline:
                raise LiveLoopError(problem)
            self.client.drain(0.1)
