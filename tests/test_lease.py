"""The lease rule of the standby coordinator (`mfd_coordinator.lease`), on hand-made timelines (T = 2 s)."""

import pytest

from mfd_coordinator.lease import ACTIVE, STANDBY, Claim, Lease

T = 2.0


def test_a_primary_alone_listens_one_timeout_then_takes_term_1():
    lease = Lease("a", rank=0, timeout_s=T, now=0.0)
    assert lease.heartbeat_period_s == 0.5
    assert lease.tick(1.99) is None and not lease.holding and not lease.may_command(1.99)
    assert lease.tick(2.0) == "took" and lease.holding and lease.term == 1
    assert lease.claim() == Claim("a", ACTIVE, 1, 0)
    assert lease.tick(2.5) is None and lease.holding  # renewed


def test_a_standby_takes_over_one_timeout_after_the_last_heartbeat_with_a_higher_term():
    sb = Lease("b", rank=1, timeout_s=T, now=0.0)
    for k in range(21):  # the primary's heartbeats, t = 0.0 .. 10.0
        sb.heard(Claim("a", ACTIVE, 1, 0), k * 0.5)
        assert sb.tick(k * 0.5) is None
    assert sb.holder(12.0) == Claim("a", ACTIVE, 1, 0)  # 2.0 s old: still live
    assert sb.tick(12.0) is None
    assert sb.holder(12.01) is None
    assert sb.tick(12.01) == "took" and sb.term == 2 and sb.takeovers == 1


def test_a_released_lease_is_taken_at_the_next_tick():
    sb = Lease("b", rank=1, timeout_s=T, now=0.0)
    sb.heard(Claim("a", ACTIVE, 1, 0), 4.5)
    assert sb.tick(4.6) is None
    sb.heard(Claim("a", STANDBY, 1, 0), 5.0)  # the holder was deactivated
    assert sb.tick(5.1) == "took" and sb.term == 2


def test_a_newcomer_standby_listens_twice_as_long_as_a_primary():
    sb = Lease("b", rank=1, timeout_s=T, now=0.0)
    assert sb.tick(3.99) is None and sb.tick(4.0) == "took" and sb.term == 1


def test_a_holder_that_could_not_renew_within_half_the_timeout_has_lost_the_lease_and_stops_commanding():
    lease = Lease("a", rank=0, timeout_s=T, now=0.0)
    assert all(lease.tick(2.0 + 0.5 * k) in ("took", None) for k in range(17))  # renewed up to t = 10
    assert lease.holding
    assert lease.may_command(11.0) and not lease.may_command(11.01)
    assert lease.tick(11.01) == "lost" and not lease.holding and lease.given_up == 1
    # it must win it again like a newcomer: listen a timeout, and yield to a live holder
    lease.heard(Claim("b", ACTIVE, 2, 1), 11.5)
    assert lease.tick(13.4) is None and not lease.holding
    assert lease.tick(13.51) == "took" and lease.term == 3  # b silent since 11.5: above every term seen


def test_a_holder_paused_for_less_than_the_timeout_renews():
    lease = Lease("a", rank=0, timeout_s=T, now=0.0)
    lease.tick(2.0)
    assert lease.tick(3.0) is None and lease.holding  # 1.0 s since the last renewal: half the timeout


def test_a_holder_whose_last_heartbeat_never_left_does_not_command_beside_the_follower_that_took_over():
    a = Lease("a", rank=0, timeout_s=T, now=0.0)
    b = Lease("b", rank=1, timeout_s=T, now=0.0)
    for k in range(16):  # a renews every 0.5 s up to t = 9.5, and b hears each heartbeat
        a.tick(2.0 + 0.5 * k)
        b.heard(a.claim(), 2.0 + 0.5 * k)
    assert a.tick(10.0) is None  # renewed at 10.0, then stopped before its heartbeat went out
    assert b.tick(11.51) == "took"  # 2 s after the heartbeat of 9.5, the last b heard
    assert a.tick(11.7) == "lost" and not a.may_command(11.7)  # continued: 1.7 s since it renewed


def test_of_two_holders_the_higher_term_stays():
    old = Lease("a", rank=0, timeout_s=T, now=0.0)
    old.tick(2.0)  # term 1
    new = Lease("b", rank=1, timeout_s=T, now=0.0)
    new.heard(Claim("a", ACTIVE, 1, 0), 1.0)
    assert new.tick(4.0) == "took" and new.term == 2  # a silent since 1.0 (frozen)
    assert not new.heard(old.claim(), 4.1) and new.holding  # a's term-1 claim does not beat term 2
    assert old.heard(new.claim(), 4.1) and not old.holding and old.given_up == 1


@pytest.mark.parametrize(("a", "b"), [
    (Claim("x", ACTIVE, 2, 1), Claim("a", ACTIVE, 1, 0)),  # term first
    (Claim("x", ACTIVE, 1, 0), Claim("a", ACTIVE, 1, 1)),  # then rank
    (Claim("a", ACTIVE, 1, 0), Claim("b", ACTIVE, 1, 0)),  # then name
])
def test_claims_order_by_term_then_rank_then_name(a, b):
    assert a.beats(b) and not b.beats(a)


def test_its_own_heartbeat_heard_back_changes_nothing():
    lease = Lease("a", rank=0, timeout_s=T, now=0.0)
    lease.tick(2.0)
    assert not lease.heard(Claim("a", ACTIVE, 1, 0), 2.1) and lease.holder(2.1) is None and lease.holding


def test_bad_settings_name_the_field():
    with pytest.raises(ValueError, match="lease_timeout_s: must be > 0"):
        Lease("a", 0, 0.0, 0.0)
    with pytest.raises(ValueError, match="rank: must be >= 0"):
        Lease("a", -1, 1.0, 0.0)
