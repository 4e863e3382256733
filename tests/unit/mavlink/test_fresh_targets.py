"""The bridge sends a driving target only while its command is fresh (within the safety layer's
lag of its stamp): every target restarts the rover's GUID_TIMEOUT, so a stale one re-sent would
keep the rover driving past what the layer certified. Zero targets always go out."""

from __future__ import annotations

import time

from interfaces import mavlink as mv
from test_measured_motion import _link


def _ready_link():
    link = _link()
    st = link.st
    st.connected, st.mode, st.armed, st.guid_timeout_ok, st.sysid = True, mv.GUIDED, True, True, 1
    return link


def test_a_driving_command_is_sent_only_while_fresh_and_zero_targets_always():
    link = _ready_link()
    link.set_command(0.5, 0.1, "", fresh=True)
    assert link._wake.is_set(), "a new command wakes the sender: it goes out at once"
    assert link.target(time.monotonic()) == (1, 0.5, 0.1)
    link._wake.clear()
    link.set_command(0.5, 0.1, "", fresh=True)  # the same again (the plant loop every few ms)
    assert not link._wake.is_set()
    link.set_command(0.5, 0.1, "", fresh=False)  # past safety.lag_s: the rover's timeout runs
    assert link.target(time.monotonic())[0] is None and link.st.not_resent == 1
    link.set_command(0.0, 0.0, "command timeout", fresh=False)  # lapsed: stop it
    assert link.target(time.monotonic()) == (1, 0.0, 0.0)
    link.set_command(0.0, 0.0, "hold", fresh=True)
    assert link.target(time.monotonic()) == (1, 0.0, 0.0) and link.st.not_resent == 1


def test_a_fresh_command_the_plant_loop_stopped_applying_is_not_re_sent():
    """A stalled plant loop no longer says whether the command is fresh: it is not re-sent."""
    link = _ready_link()
    link.set_command(0.5, 0.0, "", fresh=True)
    assert link.target(link.st.cmd_applied + 0.01)[0] == 1
    assert link.target(link.st.cmd_applied + 0.2)[0] is None
