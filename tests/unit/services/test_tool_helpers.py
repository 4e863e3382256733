"""The tools' pure helpers: keys resolved against the prefix, period statistics, every option's help line."""

from __future__ import annotations

import pytest
from services.tools.topic import period_stats, resolve_key


# ---------------------------------------------------------------------------------------------
# --help: a line and the default for every option, and examples (the subcommands owned here)
HELP_CHECKED = ["sim", "check", "report", "plot", "rerun", "impair", "info", "recover", "router", "topic", "node",
                "param"]


def _help_problems(parser, where: str) -> list[str]:
    import argparse

    out = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                out += _help_problems(sub, f"{where} {name}")
            continue
        name = "/".join(a.option_strings) or a.dest
        flag = isinstance(a, (argparse._StoreTrueAction, argparse._StoreConstAction))
        if not a.help:
            out.append(f"{where} {name}: no help")
        elif a.option_strings and not flag and not a.required and "default" not in a.help:
            out.append(f"{where} {name}: the help does not give the default")
    return out


def test_keys_resolve_against_the_prefix():
    assert resolve_key("plant/*/pose", "lbcs/x") == "lbcs/x/plant/*/pose"
    assert resolve_key("/clock", "lbcs/x") == "lbcs/x/clock"
    assert resolve_key("lbcs/x/vehicle/**", "lbcs/x") == "lbcs/x/vehicle/**"
    with pytest.raises(ValueError, match="KEY ''"):
        resolve_key("", "lbcs/x")


def test_period_statistics():
    s = period_stats([0.0, 0.1, 0.3, 0.6])
    assert s["rate_hz"] == pytest.approx(5.0)
    assert (s["min_period_s"], s["max_period_s"]) == pytest.approx((0.1, 0.3))
    assert s["std_period_s"] == pytest.approx((((0.1 - 0.2) ** 2 + 0 + (0.3 - 0.2) ** 2) / 3) ** 0.5)
    assert period_stats([1.0])["rate_hz"] is None


@pytest.mark.parametrize("command", HELP_CHECKED)
def test_every_option_has_a_help_line_with_its_default_and_the_help_has_examples(command):
    from services.cli import build_parser

    _, parser = build_parser(command)
    assert _help_problems(parser, command) == []
    assert "example" in (parser.epilog or ""), f"lbcs {command} --help shows no example"


# ---------------------------------------------------------------------------------------------
# VehicleView: one stream per vehicle key, whether its messages come on the key or in a batch


class _FakeSession:
    def __init__(self):
        self.callbacks = {}

    def declare_subscriber(self, expr, callback):
        self.callbacks[expr] = callback
        return self

    def undeclare(self):
        pass


class _FakeSample:
    def __init__(self, key, payload):
        import zenoh

        self.key_expr, self.kind, self._payload = key, zenoh.SampleKind.PUT, payload

    @property
    def payload(self):
        return self

    def to_bytes(self):
        return self._payload


def _pose(seq):
    from interfaces.messages import Pose

    return Pose(vehicle_id="v0", seq=seq, stamp_ns=1_000_000 * seq, x_m=0.0, y_m=0.0, theta_rad=0.0,
                v_m_s=0.0, w_rad_s=0.0)


def test_a_vehicle_view_neither_repeats_nor_reverses_at_the_switch_from_batch_to_own_key():
    """What CI once showed: a batch's entry of seq 356, then the key's own 355 and 356."""
    from interfaces.batches import pose_batch
    from interfaces.codec import encode
    from interfaces.keys import Keys
    from services.tools.common import Inbox, VehicleView

    keys, session, inbox = Keys("lbcs/t"), _FakeSession(), Inbox()
    view = VehicleView(session, keys, keys.plant_pose("v0"), inbox)
    own, batch = session.callbacks[keys.plant_pose("v0")], session.callbacks["lbcs/t/plant/poses"]
    batch(_FakeSample("lbcs/t/plant/poses", encode(pose_batch([_pose(355)], seq=355))))
    batch(_FakeSample("lbcs/t/plant/poses", encode(pose_batch([_pose(356)], seq=356))))
    for seq in (355, 356, 357, 358):
        own(_FakeSample(keys.plant_pose("v0"), encode(_pose(seq))))
    batch(_FakeSample("lbcs/t/plant/poses", encode(pose_batch([_pose(359)], seq=359))))  # own key now
    own(_FakeSample(keys.plant_pose("v0"), b"\x00 not a pose"))  # shown, as rejected, never dropped
    view.close()
    got = list(inbox.drain())
    assert [r.via for r in got] == ["lbcs/t/plant/poses"] * 2 + [None] * 3
    assert [r.msg.seq for r in got[:2]] == [355, 356]
    from interfaces.codec import try_decode
    from interfaces.messages import Pose

    assert [try_decode(Pose, r.payload).msg.seq for r in got[2:4]] == [357, 358]
    assert try_decode(Pose, got[4].payload).msg is None
