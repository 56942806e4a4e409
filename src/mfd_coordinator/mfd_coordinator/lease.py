"""Which of several coordinators commands: a lease renewed by heartbeats (no ROS here).

One coordinator holds the lease and publishes the commands; the others
follow the states and keep their LP warm, publishing nothing.  The rule:

* The holder renews the lease with a heartbeat every ``timeout_s / 4``.  One
  that could not renew within ``timeout_s / 2`` (frozen, or starved of CPU)
  has lost it: a standby may have taken over meanwhile, so it must win the
  lease again like a newcomer before it commands.  Half, not the whole
  timeout: the heartbeat sent just before a pause may never have left (a
  stopped process's writer sends nothing), so a follower counts its
  timeout from the heartbeat before, up to one period earlier.
* A follower that has heard no live holder (an "active" heartbeat younger
  than ``timeout_s``) takes the lease with a term one above every term it
  has seen.  A holder that is deactivated says "standby" once, so a follower
  takes over at its next heartbeat instead of after the timeout.
* Claims are ordered by term, then by rank (0, the primary, before 1, a
  standby), then by node name.  A holder that hears an active claim beating
  its own gives the lease up at once: of two holders (a frozen one that came
  back, two started together) exactly one stays.
* A newcomer listens ``timeout_s * (1 + rank)`` before it may claim, so that
  it hears a holder already there, and of two started together the primary
  wins.

Time is the caller's monotonic clock in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

ACTIVE, STANDBY = "active", "standby"
HEARTBEATS_PER_TIMEOUT = 4


@dataclass(frozen=True)
class Claim:
    """What one heartbeat says: `node` is `role` under `term`, with `rank`."""

    node: str
    role: str
    term: int
    rank: int

    def beats(self, other: "Claim") -> bool:
        if self.term != other.term:
            return self.term > other.term
        if self.rank != other.rank:
            return self.rank < other.rank
        return self.node < other.node


class Lease:
    """One coordinator's view of the lease: feed it every heartbeat heard (`heard`) and `tick` it periodically."""

    def __init__(self, node: str, rank: int, timeout_s: float, now: float):
        if not timeout_s > 0:
            raise ValueError(f"lease_timeout_s: must be > 0, got {timeout_s}")
        if rank < 0:
            raise ValueError(f"rank: must be >= 0, got {rank}")
        self.node, self.rank, self.timeout_s = node, rank, float(timeout_s)
        self.term = 0
        self.holding = False
        self.takeovers = 0  # times this node took the lease
        self.given_up = 0  # times it gave the lease up (beaten, or not renewed in time)
        self._highest_term = 0
        self._renewed_at = now
        self._listen_until = now + self.timeout_s * (1 + rank)
        self._peers: dict[str, tuple[Claim, float]] = {}

    @property
    def heartbeat_period_s(self) -> float:
        return self.timeout_s / HEARTBEATS_PER_TIMEOUT

    def claim(self) -> Claim:
        """This node's heartbeat."""
        return Claim(self.node, ACTIVE if self.holding else STANDBY, self.term, self.rank)

    def heard(self, claim: Claim, now: float) -> bool:
        """Take in a peer's heartbeat; True when it made this node give the lease up."""
        if claim.node == self.node:
            return False  # its own heartbeat, heard back
        self._peers[claim.node] = (claim, now)
        self._highest_term = max(self._highest_term, claim.term)
        if self.holding and claim.role == ACTIVE and claim.beats(self.claim()):
            self._give_up(now)
            return True
        return False

    def holder(self, now: float) -> Claim | None:
        """The live holder heard from (the best active claim younger than the timeout), if any."""
        live = [c for c, t in self._peers.values() if c.role == ACTIVE and now - t <= self.timeout_s]
        best = None
        for c in live:
            if best is None or c.beats(best):
                best = c
        return best

    def tick(self, now: float) -> str | None:
        """Renew, lose or take the lease: "took", "lost" or None (nothing changed)."""
        if self.holding:
            if now - self._renewed_at > self.timeout_s / 2:
                self._give_up(now)
                return "lost"
            self._renewed_at = now
            return None
        if now < self._listen_until or self.holder(now) is not None:
            return None
        self.term = max(self.term, self._highest_term) + 1
        self.holding = True
        self._renewed_at = now
        self.takeovers += 1
        return "took"

    def may_command(self, now: float) -> bool:
        """Whether a command may go out now: the lease is held and was renewed within half the timeout."""
        return self.holding and now - self._renewed_at <= self.timeout_s / 2

    def _give_up(self, now: float) -> None:
        self.holding = False
        self.given_up += 1
        self._listen_until = now + self.timeout_s
