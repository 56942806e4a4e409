"""Which command the plant applies at a step: the latest valid one, held until it expires.

The simulator receives commands asynchronously; each covers the inclusive
window valid_from_step..valid_until_step.  At step k the plant applies the
command with the latest valid_from_step <= k whose window still covers k,
else the plant's default command (docs/model.md §6).  A command is checked
against the network (`validate_command`) when it arrives, so a bad one is
refused with a reason and never reaches `Plant.step`.  So is a command whose
window ended before the plant's current step (it could never apply), and,
when `KEEP` commands are held, one that starts later than all of them: a
flood of commands for far-future steps never evicts the one in force.
"""

from __future__ import annotations

from dataclasses import dataclass

from mfd_model.command import PlantCommand, validate_command
from mfd_model.messages import command_from_msg
from mfd_model.network import Network
from mfd_msgs_py import CommandMsg, Dims, MessageError, decode_command

KEEP = 16  # commands kept; more than any sensible look-ahead of a coordinator


@dataclass
class HeldCommand:
    msg: CommandMsg
    command: PlantCommand


class CommandHolder:
    def __init__(self, net: Network, dims: Dims):
        self.net = net
        self.dims = dims
        self._held: list[HeldCommand] = []
        self._now = 0  # the earliest step a command can still apply to (see forget_before)

    def offer(self, text: str) -> CommandMsg:
        """Decode and check a command; keep it.  Raises ValueError (MessageError) with the reason."""
        msg = decode_command(text, self.dims)
        if msg.valid_until_step < self._now:
            raise MessageError(
                "valid_until_step",
                f"command expired: valid for steps {msg.valid_from_step}..{msg.valid_until_step}, "
                f"the plant is at step {self._now}",
            )
        cmd = command_from_msg(msg)
        validate_command(self.net, cmd)
        # a newer command for the same start replaces the older one
        held = [h for h in self._held if h.msg.valid_from_step != msg.valid_from_step]
        held.append(HeldCommand(msg, cmd))
        held.sort(key=lambda h: h.msg.valid_from_step)
        # when full, drop the one starting latest: never the command in force or the next ones
        if len(held) > KEEP and held[-1].msg is msg:
            raise MessageError(
                "valid_from_step",
                f"{KEEP} commands for earlier steps are held already; not keeping one from step {msg.valid_from_step}",
            )
        self._held = held[:KEEP]
        return msg

    def fresh_for(self, step: int) -> bool:
        """A command computed for exactly this step has arrived (what lock-step waits for)."""
        return any(h.msg.valid_from_step == step for h in self._held)

    @property
    def held(self) -> tuple[HeldCommand, ...]:
        """The commands kept, by valid_from_step."""
        return tuple(self._held)

    def latest_start(self) -> int | None:
        """valid_from_step of the latest command held; None if none is."""
        return self._held[-1].msg.valid_from_step if self._held else None

    def command_for(self, step: int) -> HeldCommand | None:
        """The command to apply at `step`, or None for the plant's default."""
        live = [h for h in self._held if h.msg.valid_from_step <= step <= h.msg.valid_until_step]
        return live[-1] if live else None

    def forget_before(self, step: int) -> None:
        """Drop commands that expired before `step` (they can never apply again); refuse such commands from now on."""
        self._now = max(self._now, step)
        self._held = [h for h in self._held if h.msg.valid_until_step >= step]
