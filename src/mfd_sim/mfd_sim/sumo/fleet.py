"""The bridge's book of vehicles: the places a vehicle can be in, and its record (`_Veh`).

`SumoPlant` keeps one record per vehicle that requested entry and moves it from
place to place as SUMO reports what happened (the places: `bridge`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mfd_sim.sumo.scenario import Trip

BUFFER, PENDING, NETWORK, QUEUE, CHARGING, EXITED = "buffer", "pending", "network", "queue", "charging", "exited"
QUEUE_PARK_S = 1e7  # a queued EV stays parked until the bridge releases it


@dataclass
class _Veh:
    trip: Trip
    group: int
    status: str = BUFFER
    region: int = -1
    edge: str = ""
    decide: bool = False  # entered a region (or departed, or left a charger): choose where to go
    wait_edge: str = ""  # decision deferred until it leaves this street
    target: str = ""  # "exit", "edge", "charge", "queue"
    station: int = -1
    goal: int = -1  # the region a vehicle routed to a neighbour is sent to
    sent_over: int = -1  # the region edge it was sent over to `goal` (its gates'), -1 if not sent to a neighbour
    release_s: float = 0.0
    queued_s: float = 0.0
    regions: list = field(default_factory=list)  # regions passed, in order (for tests and figures)
    charged_at: int = -1  # region of the station it charged at
    charge_start_s: float = -1.0
    charge_end_s: float = -1.0
    admitted_s: float = -1.0
    odo: float = 0.0  # odometer (m) when it entered its region
    last_odo: float = 0.0
    exited_s: float = -1.0
