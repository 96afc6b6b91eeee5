"""Attacks on the connections (issue 15): an endless header, slow headers and slow
bodies (slowloris), and connection floods below and above the cap. Each starts its own
server with short timeouts (:data:`.harness.BASE_ENV`: headers and body 1 s,
keep-alive 2 s) and holds it to the figures of :mod:`.harness`."""

from __future__ import annotations

import select
import subprocess
import sys
import time

import pytest

from tests.service.attack.harness import (
    Crowd,
    Monitor,
    attack_server,
    connect,
    next_plan_succeeds,
    read_answer,
    status_of,
)

pytestmark = [pytest.mark.attack, pytest.mark.slow, pytest.mark.timeout(120)]

#: Connections of the slowloris attacks.
SLOW_CLIENTS = 200
#: Longest an attack is driven [s] (far above the 1 s timeouts).
DRIVE_S = 8.0


def error_type(answer: bytes) -> str:
    """``error.type`` of a raw JSON error answer."""
    import json

    body = answer.partition(b"\r\n\r\n")[2]
    return str(json.loads(body)["error"]["type"])


def test_endless_header() -> None:
    """One connection streaming a header without end is answered 431 and closed after
    ``max_header_bytes``; the server's memory does not grow with it."""
    with attack_server() as server:
        with Monitor(server) as mon:
            sock = connect(server)
            sock.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Endless: ")
            sent, end = 0, time.monotonic() + DRIVE_S
            try:
                while sent < 256 * 2**20 and time.monotonic() < end:
                    if select.select([sock], [], [], 0)[0]:
                        break  # the server answered
                    sock.sendall(b"a" * 65536)
                    sent += 65536
            except OSError:
                pass  # closed by the server
            answer = read_answer(sock)
            sock.close()
        assert status_of(answer) == 431, (sent, answer[:200])
        assert error_type(answer) == "HeadersTooLarge"
        mon.check()
        next_plan_succeeds(server)


def test_slow_headers() -> None:
    """200 connections sending their headers a byte at a time are all answered 408 and
    closed at the header timeout."""
    with attack_server() as server:
        with Monitor(server) as mon:
            crowd = Crowd(server, SLOW_CLIENTS, b"GET /v1/info HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                          b"X-Slow: ")
            crowd.run(DRIVE_S, trickle=b"a")
            crowd.close()
        statuses = crowd.statuses()
        assert statuses == [408] * SLOW_CLIENTS, statuses
        assert all(crowd.closed)
        assert {error_type(a) for a in crowd.answers} == {"RequestTimeout"}
        mon.check()
        next_plan_succeeds(server)


def test_slow_bodies() -> None:
    """200 connections holding half a body and sending the rest a byte at a time are
    refused at once (503, concurrency) or answered 408 at the body timeout; all closed."""
    body_length = 200_000
    head = (b"POST /v1/plan HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n" % body_length)
    with attack_server() as server:
        with Monitor(server) as mon:
            crowd = Crowd(server, SLOW_CLIENTS, head + b'{"robots": [' + b" " * 100_000)
            crowd.run(DRIVE_S, trickle=b" ")
            crowd.close()
        statuses = crowd.statuses()
        assert set(statuses) <= {408, 503}, statuses
        assert 408 in statuses, "some slow bodies were read, then timed out"
        assert all(crowd.closed)
        mon.check()
        next_plan_succeeds(server)


def test_connection_flood_below_cap() -> None:
    """250 keep-alive connections (cap 300) are all served, then closed by the server at
    the keep-alive timeout."""
    with attack_server({"KDQP_MAX_CONNECTIONS": "300"}) as server:
        with Monitor(server) as mon:
            crowd = Crowd(server, 250, b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            crowd.run(DRIVE_S)  # answered, then idle until the server closes them
            crowd.close()
        assert crowd.statuses() == [200] * 250, crowd.statuses()
        assert all(crowd.closed)
        mon.check()
        next_plan_succeeds(server)


def test_connection_flood_above_cap() -> None:
    """300 connections against a cap of 100: the first ones are served, every one beyond
    the cap is answered 503 ``Overloaded`` with ``Retry-After`` and closed; afterwards new
    connections are served again."""
    cap, count = 100, 300
    # the served connections stay open (keep-alive 10 s) while the later ones arrive
    with attack_server({"KDQP_MAX_CONNECTIONS": str(cap), "KDQP_KEEPALIVE_S": "10"}) as server:
        with Monitor(server) as mon:
            crowd = Crowd(server, count, b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            crowd.run(DRIVE_S, until="answered")
            statuses = crowd.statuses()
            refused = [a for a, s in zip(crowd.answers, statuses, strict=True) if s == 503]
            crowd.close()
        served = statuses.count(200)
        assert cap // 2 <= served < cap, statuses  # the monitor holds one connection
        assert served + len(refused) == count, statuses
        assert all(b"retry-after: " in a.lower() for a in refused)
        assert {error_type(a) for a in refused} == {"Overloaded"}
        mon.check()
        next_plan_succeeds(server)


#: (soft, hard) descriptor limits, in decreasing hard order (lowering needs no privilege),
#: and the connection cap expected of ``max_connections = 1000`` under them.
FD_CASES = [((100, 5000), 1000), ((100, 400), 400 - 64), ((200, 200), 200 - 64)]


def test_connection_cap_below_fd_limit() -> None:
    """The cap stays 64 descriptors below the file-descriptor limit, whose soft value is
    first raised towards the hard one (in a child process given those limits)."""
    code = ("import resource, sys\n"
            "from kdqp.service.connection import connection_cap\n"
            f"for soft, hard in {[limits for limits, _ in FD_CASES]}:\n"
            "    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))\n"
            "    cap = connection_cap(1000)\n"
            "    print(cap, resource.getrlimit(resource.RLIMIT_NOFILE)[0])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.splitlines()
    for line, ((_, hard), cap) in zip(out, FD_CASES, strict=True):
        got_cap, got_soft = map(int, line.split())
        assert got_cap == cap and got_soft == min(hard, 1000 + 64), (line, hard, cap)
