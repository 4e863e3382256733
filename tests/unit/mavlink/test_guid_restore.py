"""GUID_TIMEOUT is restored on exit wherever this bridge sent its own value, even when the bridge
is stopped while it re-sets the value at a link-up (loaded run, 2026-12-21: the restore was
skipped without a word, because the re-set had not been confirmed yet)."""

from __future__ import annotations

from interfaces import mavlink as mv
from test_measured_motion import _link


def _recording_link():
    link = _link()
    sent = []
    link._send = lambda fn, *a, **kw: sent.append((fn, a)) or True  # the transport, injected
    link.conn = object()
    link.st.sysid = 1
    return link, sent


def test_a_bridge_stopped_while_it_re_sets_guid_timeout_still_restores_it():
    link, sent = _recording_link()
    st = link.st
    st.guid_original_s, st.guid_timeout_ok, st.guid_timeout_s = 3.0, True, 0.5  # set and confirmed once
    link.svc.stop.set()                       # SIGTERM while the link-up's re-set waits for its answer
    assert link.setup.set_guid_timeout(0.5) is False
    assert st.guid_timeout_ok is True and st.guid_timeout_s == 0.5, "no answer is no news"
    sent.clear()
    assert link.setup.begin_restore() is True
    assert sent == [(mv.param_set, (1, "GUID_TIMEOUT", 3.0))]


def test_a_value_this_bridge_never_set_is_not_restored():
    link, sent = _recording_link()
    link.st.guid_original_s, link.st.guid_timeout_ok = 3.0, None  # read, never set (stopped before)
    assert link.setup.begin_restore() is False and sent == []
