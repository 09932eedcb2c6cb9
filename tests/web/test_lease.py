"""A browser's claim on the rig (web.lease.OperatorSession) on the service's Security, with a fake clock:
the token is checked, the one lease is shared with REST, renewal keeps it, expiry and release lock again."""

from __future__ import annotations

import pytest

from server.errors import ServiceError
from server.security import Security
from web.lease import LEASE_TTL_S, Locked, OperatorSession


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def sec() -> tuple[Security, Clock]:
    clock = Clock()
    return Security("right-token", clock=clock), clock


def test_wrong_token_unlocks_nothing(sec) -> None:
    security, clock = sec
    s = OperatorSession(security, clock=clock)
    with pytest.raises(ServiceError) as err:
        s.take("wrong", "mallory")
    assert err.value.status == 401
    assert security.current() is None and not s.holding
    with pytest.raises(Locked):
        s.authorize()


def test_take_renew_release(sec) -> None:
    security, clock = sec
    s = OperatorSession(security, clock=clock)
    lease = s.take(" right-token ", "alice")
    assert security.current().holder == "alice" and s.holding
    s.authorize()
    security.check("right-token", lease.lease_id)  # the same lease REST would demand in X-UMM-Lease
    clock.now += LEASE_TTL_S - 5  # near its end: keep_alive renews it
    assert s.keep_alive()
    clock.now += LEASE_TTL_S - 5
    assert s.keep_alive() and s.holding
    s.release()
    assert security.current() is None and not s.holding
    with pytest.raises(Locked):
        s.authorize()


def test_expiry_locks_again(sec) -> None:
    security, clock = sec
    s = OperatorSession(security, clock=clock)
    s.take("right-token", "alice")
    clock.now += LEASE_TTL_S + 1  # no renewal (a stalled console): the lease lapses
    assert not s.holding
    with pytest.raises(Locked):
        s.authorize()
    assert not s.keep_alive() and s.lease is None


def test_one_lease_for_console_and_rest(sec) -> None:
    security, clock = sec
    rest = security.acquire("bob (REST)", 60.0)
    s = OperatorSession(security, clock=clock)
    with pytest.raises(ServiceError) as err:
        s.take("right-token", "alice")
    assert err.value.status == 409 and "bob (REST)" in err.value.message
    security.release(rest.lease_id)
    s.take("right-token", "alice")
    with pytest.raises(ServiceError) as err:  # REST with the token alone is now refused, naming alice
        security.check("right-token", None)
    assert err.value.status == 409 and err.value.extra["holder"] == "alice"
    with pytest.raises(ServiceError) as err:
        security.check("not-the-token", s.lease.lease_id)
    assert err.value.status == 401


def test_the_holder_name_has_rests_bounds(sec) -> None:
    security, clock = sec
    s = OperatorSession(security, clock=clock)
    with pytest.raises(ServiceError) as err:
        s.take("right-token", "x" * 101)
    assert err.value.status == 422 and security.current() is None
    assert s.take("right-token", "   ").holder == "console"
