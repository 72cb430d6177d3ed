"""Whether this machine lets a test's processes run under SCHED_FIFO, and the flag that asks
for it (the README runs real-time work with ``--rt-priority 50``)."""

from __future__ import annotations

import os


def realtime_allowed() -> bool:
    """Whether this process may switch to SCHED_FIFO (it switches back at once)."""
    try:
        param = os.sched_getparam(0)
        policy = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, policy, param)
        return True
    except PermissionError:
        return False


def realtime() -> list[str]:
    """``--rt-priority 50`` where SCHED_FIFO is permitted, as the README's loop processes."""
    return ["--rt-priority", "50"] if realtime_allowed() else []
