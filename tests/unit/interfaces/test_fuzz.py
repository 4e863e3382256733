"""Property-based fuzzing (Hypothesis), 10,000 cases per input in the deep run (``LBCS_FUZZ=deep``),
a fifth of them in the suite as CI runs it, a twentieth in the quick loop (``LBCS_FUZZ=quick``;
tests/livebus.py fuzz_examples): every decoder, scenario files and data, and the command line. Zero crashes: each bad input is rejected with a reason, never with
an exception other than the documented one."""

from __future__ import annotations

import argparse
import dataclasses
import typing
import contextlib
import importlib
import io
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from interfaces.codec import encode, try_decode
from interfaces.messages import MESSAGE_TYPES
from interfaces.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from livebus import ROOT, fuzz_examples
from services.cli import COMMANDS

FUZZ = settings(max_examples=fuzz_examples(10_000), deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
    st.text(min_size=257, max_size=260), st.binary(max_size=20),
)
# Flat containers are enough to hit every check (item types, lengths, map keys) and keep 10,000
# cases per input cheap.
values = st.one_of(leaf, st.lists(leaf, max_size=4), st.dictionaries(st.text(max_size=6), leaf, max_size=3))


def _valid(cls) -> object:
    scenario = scenario_to_dict(load_scenario(ROOT / "scenarios" / "short_mission.toml"))
    base = {"seq": 1, "stamp_ns": 1, "vehicle_id": "ugv0", "mission_id": "m1", "scenario": scenario,
            "state": "running", "service": "plant", "instance": "host-1", "mode": "GUIDED",
            "reason": "", "detail": "", "rejected_by_reason": {}, "subsystem": 1, "n_subsystems": 2,
            "lyapunov": (1.0, 2.0), "pose_age_ns": (0, 0, 0, 0), "stale": (), "switch_times_s": (),
            "landmark_index": 1, "n_landmarks": 1, "min_separation_m": 3.0, "speedup": 1.0,
            "system_id": 1, "heartbeat_age_s": 0.5, "pose_seq": 1, "pose_stamp_ns": 1, "tick": 1,
            "drop_prob": 0.0, "xi": 0.0, "values": {}, "pose_time": "timesync",
            "safety_modified": ("ugv1",), "safety_braking": (), "safety_exposed": (),
            "interventions": (0, 2, 0, 0)}
    if cls.__name__ == "MissionOutcome":
        base.update(state="succeeded", vehicle_ids=("ugv0",), distance_to_target_m=(1.0,),
                    safety_filter="on", interventions=(2,))
    if cls.__name__.endswith("Batch"):
        base.update(vehicle_ids=("ugv0", "ugv1"))
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if f.metadata.get("dtype"):  # one item per vehicle of a swarm-wide message
            kwargs[f.name] = np.ones(2, dtype={"float64": float, "int64": np.int64, "bool": bool}[f.metadata["dtype"]])
            continue
        kwargs[f.name] = base[f.name] if f.name in base else {float: 0.5, int: 1, bool: False}.get(kind, "x")
    msg = cls(**kwargs)
    assert try_decode(cls, encode(msg)).msg == msg, f"the fuzz seed of {cls.__name__} is not valid"
    return msg


VALID = {cls: msgpack.unpackb(encode(_valid(cls))) for cls in MESSAGE_TYPES}


def assert_rejected_or_valid(cls, payload) -> None:
    result = try_decode(cls, payload)  # must not raise
    if result.msg is None:
        assert isinstance(result.reason, str) and result.reason
        assert result.key, "a rejection must carry a counting key"
    else:
        assert try_decode(cls, encode(result.msg)).msg == result.msg


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
@settings(FUZZ, max_examples=fuzz_examples(2_000))
@given(payload=st.binary(max_size=400))
def test_decoders_reject_random_bytes(cls, payload):
    """With the 8,000 mutated messages below: 10,000 cases per decoder."""
    assert_rejected_or_valid(cls, payload)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
@settings(FUZZ, max_examples=fuzz_examples(8_000))
@given(data=st.data())
def test_decoders_reject_mutated_messages(cls, data):
    """A valid message with one field replaced, removed or added; or truncated."""
    obj = dict(VALID[cls])
    action = data.draw(st.sampled_from(["replace", "remove", "add", "truncate"]))
    name = data.draw(st.sampled_from(sorted(obj)))
    if action == "replace":
        obj[name] = data.draw(values)
    elif action == "remove":
        del obj[name]
    elif action == "add":
        obj[data.draw(st.text(max_size=10))] = data.draw(values)
    payload = msgpack.packb(obj, use_bin_type=True)
    if action == "truncate":
        payload = payload[: data.draw(st.integers(0, len(payload)))]
    assert_rejected_or_valid(cls, payload)
    result = try_decode(cls, payload)
    if result.msg is None and action in ("replace", "remove") and name not in ("_t", "_v"):
        assert name in result.reason or "payload" in result.reason or "_t" in result.reason


SCENARIO = scenario_to_dict(load_scenario(ROOT / "scenarios" / "ex8_3_obstacles.toml"))


def paths(d, prefix=()):
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from paths(v, prefix + (k,))


SCENARIO_PATHS = list(paths(SCENARIO))


@FUZZ
@given(data=st.data())
def test_scenario_data_is_valid_or_rejected_naming_the_field(data):
    import copy

    doc = copy.deepcopy(SCENARIO)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(SCENARIO_PATHS))
        node = doc
        for k in path[:-1]:
            node = node.get(k, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            if data.draw(st.booleans()):
                node[path[-1]] = data.draw(values)
            else:
                node.pop(path[-1], None)
    try:
        scenario = scenario_from_dict(doc)
    except ScenarioError as exc:
        assert exc.field and str(exc).startswith(f"scenario field '{exc.field}'")
        return
    assert scenario.n >= 1 and all(math.isfinite(x) for x in scenario.poses.ravel())


@FUZZ
@given(text=st.text(max_size=400))
def test_scenario_files_of_random_text_are_rejected_cleanly(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError):
        load_scenario(path)


FLAGS = ["--speedup", "--xi", "--seed", "--form", "--switching", "--json", "--plot", "--out", "--rate-hz",
         "--pose-timeout", "--connect", "--listen", "--mode", "--prefix", "--drop", "--delay-ms",
         "--jitter-ms", "--pos-sigma", "--t-end", "--keys", "--rate", "--start", "--end", "--vehicle",
         "--vehicles", "--base-port", "--zenoh-config", "--lockstep", "--quiet", "--sim-time", "-h"]
TOKENS = st.one_of(st.sampled_from(FLAGS), st.text(max_size=20),
                   st.sampled_from(["nan", "inf", "-1", "1e400", "0", "tcp/127.0.0.1:0", "paper", "exact"]))
PARSERS = {}


def parser_for(name: str) -> argparse.ArgumentParser:
    if name not in PARSERS:
        module = importlib.import_module(COMMANDS[name][0])
        parser = argparse.ArgumentParser(prog=f"lbcs {name}", exit_on_error=True)
        if getattr(module, "ADD_ARGUMENTS_TAKES_NAME", False):
            module.add_arguments(parser, name)
        else:
            module.add_arguments(parser)
        PARSERS[name] = parser
    return PARSERS[name]


AVAILABLE = [n for n, (mod, _) in COMMANDS.items() if importlib.util.find_spec(mod) is not None]


@FUZZ
@given(name=st.sampled_from(AVAILABLE), argv=st.lists(TOKENS, max_size=8))
def test_command_line_arguments_parse_or_exit_2(name, argv):
    parser = parser_for(name)
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(argv)
        except SystemExit as exc:
            assert exc.code in (0, 2)  # 0 for --help


@pytest.mark.parametrize("flag", ["--xi", "--t-end", "--seed"])
@pytest.mark.parametrize("value", ["nan", "inf", "-0.5", "1e400"])
def test_sim_rejects_bad_values_with_a_message_not_a_traceback(value, flag, capsys):
    from services.cli import main

    try:
        code = main(["sim", str(ROOT / "scenarios" / "short_mission.toml"), flag, value, "--quiet"])
    except SystemExit as exc:  # argparse's own type errors
        code = exc.code
    out = capsys.readouterr()
    assert code == 2, out
    assert "Traceback" not in out.out + out.err
