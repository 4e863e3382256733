"""Session configuration from the command line: endpoints checked, bad values refused (no session opened)."""

from __future__ import annotations

import argparse
import pytest
from interfaces.session import add_session_args, validate_endpoint


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_session_args(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "udp/10.0.0.1:1", "tls/example.org:443",
                                "tcp/[::1]:7447", "tcp/localhost:0", "tcp/127.0.0.1:7447#iface=lo",
                                "quic/host:1", "unixsock-stream/tmp/z.sock"])
def test_valid_endpoints(ep: str) -> None:
    assert validate_endpoint(ep) == ep


@pytest.mark.parametrize("argv", [["--connect", "localhost"], ["--prefix", "lbcs/*"], ["--mode", "x"]])
def test_cli_rejects_bad_values(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse(argv)
    assert "error" in capsys.readouterr().err
