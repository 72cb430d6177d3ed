"""Which twin a controller takes its model from (issue 13: pinned partners)."""

from __future__ import annotations

from sftb_controller.node import twin_candidates


def test_the_default_twin_is_the_namespaces_or_for_a_channel_the_rigs():
    assert twin_candidates("/sftb", "") == ("/sftb/twin", "/twin")
    # A chain rig's channel controller pairs with the rig's twin, one namespace up.
    assert twin_candidates("/sftb/left", "") == ("/sftb/left/twin", "/sftb/twin")
    assert twin_candidates("/bench_7", "") == ("/bench_7/twin", "/twin")


def test_a_named_twin_is_the_only_one():
    assert twin_candidates("/sftb/left", "/lab/twin_a") == ("/lab/twin_a",)
    assert twin_candidates("/sftb", "sftb/twin/") == ("/sftb/twin",)
