"""``lbcs ros2`` and ``lbcs up --ros2`` refuse bad input with one line and exit 2, before starting."""

from __future__ import annotations

import pytest

from services.cli import main


def run(capsys, *argv: str) -> tuple[int, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    return code, err


def test_bad_domain_and_endpoint(capsys):
    code, err = run(capsys, "ros2", "--ros-domain-id", "300")
    assert code == 2 and "ROS domain id 300: must be an integer in 0..232" in err
    code, err = run(capsys, "ros2", "--ros-connect", "localhost:7447")
    assert code == 2 and "invalid Zenoh endpoint 'localhost:7447'" in err
    code, err = run(capsys, "ros2", "--rate", "0")
    assert code == 2 and "--rate: must be > 0, got 0" in err


def test_bad_environment_and_namespace(capsys, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "abc")
    code, err = run(capsys, "ros2")
    assert code == 2 and "ROS_DOMAIN_ID='abc' in the environment" in err and "Traceback" not in err
    monkeypatch.delenv("ROS_DOMAIN_ID")
    code, err = run(capsys, "ros2", "--ros-namespace", "lbcs/x")
    assert code == 2 and "ROS namespace 'lbcs/x': must start with '/'" in err


@pytest.mark.parametrize("argv, text", [
    (("up", "--ros-connect", "tcp/127.0.0.1:7447"), "need --ros2"),
    (("up", "--ros-domain-id", "3"), "need --ros2"),
    (("up", "--ros2", "--secure"), "--ros2 with --secure"),
])
def test_up_refuses_what_it_cannot_do(capsys, argv, text):
    code, err = run(capsys, *argv)
    assert code == 2 and text in err
