"""A SUMO scenario generated from a network file: street grid, regions, stations, demand.

* `netgenerate` builds a grid of signalised intersections; each region of the network
  file is a `block` x `block` square of them (regions row by row from the north-west
  corner, as in docs/model.md §7).
* Regions are assigned by geometry: a junction belongs to the region whose square holds
  it; a street belongs to the region of the junction it starts from, so a boundary street
  (r -> j) is the last street of r, where a vehicle waits before it enters j.
* Each region has one station street near its centre: a `parkingArea` with C_bar places
  linked to a `chargingStation` (the EV's battery device charges while it is parked
  there), and upstream on the same lane a second `parkingArea` with Q_bar places, the
  charging queue.
* Demand: each step's vehicles per (origin, destination, group) from the scenario
  (`demand_at`), made whole by cumulative rounding with a seeded phase per layer, so the
  run requests the scenario's total to within one vehicle per layer; departure times
  uniform within the step, departure and arrival streets drawn among the streets inside
  the origin and destination regions.  EVs (groups >= 1) have SUMO's battery device.

Everything is seeded; nothing needs SUMO's GUI (`write_gui_config` writes a file a
person can open in `sumo-gui`).
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mfd_model.demand import demand_at
from mfd_model.network import ConfigError, Network, Scenario

CAR_TYPE = "car"
EV_TYPE = "ev"


def sumo_home() -> Path:
    """SUMO's installation directory (the `eclipse-sumo` wheel)."""
    try:
        import sumo
    except ImportError:
        raise RuntimeError("SUMO is not installed: pip install -r requirements.txt (eclipse-sumo, libsumo)") from None
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise RuntimeError(f"SUMO binary {name!r} not found in {path.parent}")
    return path


@dataclass(frozen=True)
class GridLayout:
    """How a region becomes streets: `block` x `block` intersections, `spacing_m` apart."""

    block: int = 3
    spacing_m: float = 300.0
    lanes: int = 2
    speed_mps: float = 13.89  # 50 km/h, an urban street
    battery_wh: float = 60000.0
    charge_power_w: float = 22000.0

    def __post_init__(self):
        if not (isinstance(self.block, int) and self.block >= 2):
            raise ConfigError(f"layout.block: need a whole number >= 2 (streets inside a region), got {self.block!r}")
        if not self.spacing_m >= 60.0:
            raise ConfigError(f"layout.spacing_m: need at least 60 m (room for the station), got {self.spacing_m!r}")
        if not (isinstance(self.lanes, int) and self.lanes >= 1):
            raise ConfigError(f"layout.lanes: need a whole number >= 1, got {self.lanes!r}")
        if not self.speed_mps > 0:
            raise ConfigError(f"layout.speed_mps: must be positive, got {self.speed_mps!r}")


@dataclass(frozen=True)
class Trip:
    """One vehicle that requests entry."""

    vid: str
    step: int  # the step during which it requests entry
    depart_s: float
    origin: int  # position in net.origins
    dest: int  # position in net.destinations
    group: int
    from_edge: str
    to_edge: str


@dataclass
class SumoScenario:
    net: Network
    scenario: Scenario
    layout: GridLayout
    rows: int
    cols: int
    seed: int
    directory: Path
    net_file: Path
    additional_file: Path
    junction_region: dict[str, int]
    edge_region: dict[str, int]  # every normal street -> region index
    edge_length: dict[str, float]
    inner_edges: list[list[str]]  # per region: streets with both ends inside it
    boundary_edges: dict[tuple[int, int], list[str]]  # (r, j) -> streets from r into j
    station_edge: list[str]  # per region
    trips: list[Trip] = field(default_factory=list)

    def charger_id(self, r: int) -> str:
        return f"cs_{self.net.region_ids[r]}"

    def queue_id(self, r: int) -> str:
        return f"csq_{self.net.region_ids[r]}"

    @property
    def requested(self) -> int:
        return len(self.trips)


def grid_shape(net: Network) -> tuple[int, int]:
    """(rows, cols) of a network whose regions are a grid numbered row by row (4-neighbour adjacency)."""
    R = net.n_regions
    have = {(int(a), int(b)) for a, b in net.edges}
    for rows in range(1, R + 1):
        if R % rows:
            continue
        cols = R // rows
        want = set()
        for i in range(rows):
            for j in range(cols):
                r = i * cols + j
                if j + 1 < cols:
                    want |= {(r, r + 1), (r + 1, r)}
                if i + 1 < rows:
                    want |= {(r, r + cols), (r + cols, r)}
        if want == have:
            return rows, cols
    raise ConfigError(
        f"adjacency: network {net.name!r} is not a grid of regions numbered row by row; "
        "the SUMO scenario needs one"
    )


def _netgenerate(path: Path, rows: int, cols: int, layout: GridLayout, seed: int) -> None:
    cmd = [
        str(sumo_binary("netgenerate")), "--grid",
        "--grid.x-number", str(cols * layout.block), "--grid.y-number", str(rows * layout.block),
        "--grid.length", str(layout.spacing_m),
        "--default-junction-type", "traffic_light",
        "--default.lanenumber", str(layout.lanes), "--default.speed", str(layout.speed_mps),
        "--seed", str(seed), "--no-warnings", "--output-file", str(path),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not path.is_file():
        raise RuntimeError(f"netgenerate failed ({res.returncode}): {res.stderr.strip() or res.stdout.strip()}")


def _regions_by_geometry(net_file: Path, rows: int, cols: int, layout: GridLayout):
    import sumolib

    sn = sumolib.net.readNet(str(net_file))
    side = layout.block * layout.spacing_m

    def region_at(x: float, y: float) -> int:
        # half a spacing of slack: junction coordinates are multiples of the spacing
        col = min(cols - 1, max(0, int((x + 0.5 * layout.spacing_m) // side)))
        row_from_south = min(rows - 1, max(0, int((y + 0.5 * layout.spacing_m) // side)))
        return (rows - 1 - row_from_south) * cols + col

    junction_region = {n.getID(): region_at(*n.getCoord()) for n in sn.getNodes()}
    edge_region, edge_length, edge_mid = {}, {}, {}
    inner = [[] for _ in range(rows * cols)]
    boundary: dict[tuple[int, int], list[str]] = {}
    for e in sn.getEdges():
        eid = e.getID()
        a, b = junction_region[e.getFromNode().getID()], junction_region[e.getToNode().getID()]
        edge_region[eid] = a
        edge_length[eid] = e.getLength()
        (x0, y0), (x1, y1) = e.getFromNode().getCoord(), e.getToNode().getCoord()
        edge_mid[eid] = ((x0 + x1) / 2, (y0 + y1) / 2)
        if a == b:
            inner[a].append(eid)
        else:
            boundary.setdefault((a, b), []).append(eid)
    for lst in inner:
        lst.sort()
    for lst in boundary.values():
        lst.sort()
    return junction_region, edge_region, edge_length, edge_mid, inner, boundary


def _station_edges(inner, edge_mid, rows: int, cols: int, layout: GridLayout) -> list[str]:
    side = layout.block * layout.spacing_m
    out = []
    for r, edges in enumerate(inner):
        row, col = divmod(r, cols)
        cx = col * side + (layout.block - 1) * layout.spacing_m / 2
        cy = (rows - 1 - row) * side + (layout.block - 1) * layout.spacing_m / 2
        out.append(min(edges, key=lambda e: (math.hypot(edge_mid[e][0] - cx, edge_mid[e][1] - cy), e)))
    return out


def station_positions(length: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """(queue start, end), (chargers start, end) on the station street: the queue upstream."""
    return (5.0, 0.35 * length), (0.45 * length, length - 5.0)


def _write_additional(path: Path, net: Network, scn_edges, edge_length, layout: GridLayout) -> None:
    lines = ["<additional>",
             f'    <vType id="{CAR_TYPE}" vClass="passenger"/>',
             f'    <vType id="{EV_TYPE}" vClass="passenger" emissionClass="Energy/unknown">',
             '        <param key="has.battery.device" value="true"/>',
             f'        <param key="device.battery.capacity" value="{layout.battery_wh:g}"/>',
             f'        <param key="device.battery.chargeLevel" value="{0.2 * layout.battery_wh:g}"/>',
             "    </vType>"]
    for r, edge in enumerate(scn_edges):
        rid = net.region_ids[r]
        (q0, q1), (c0, c1) = station_positions(edge_length[edge])
        lane = f"{edge}_0"
        chargers, queue = int(round(net.chargers[r])), int(round(net.queue[r]))
        if queue > 0:
            lines.append(f'    <parkingArea id="csq_{rid}" lane="{lane}" startPos="{q0:.2f}" endPos="{q1:.2f}" '
                         f'roadsideCapacity="{queue}"/>')
        if chargers > 0:
            lines.append(f'    <parkingArea id="cs_{rid}" lane="{lane}" startPos="{c0:.2f}" endPos="{c1:.2f}" '
                         f'roadsideCapacity="{chargers}"/>')
            lines.append(f'    <chargingStation id="ch_{rid}" lane="{lane}" startPos="{c0:.2f}" endPos="{c1:.2f}" '
                         f'power="{layout.charge_power_w:g}" parkingArea="cs_{rid}"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")


def generate_trips(net: Network, scenario: Scenario, inner_edges, origin_edges=None, dest_edges=None,
                   seed: int = 0, demand_scale: float = 1.0) -> list[Trip]:
    """The vehicles that request entry, in order of departure (seeded)."""
    if not demand_scale >= 0:
        raise ConfigError(f"demand_scale: must be >= 0, got {demand_scale!r}")
    rng = np.random.default_rng(seed)
    steps = int(math.ceil(scenario.end_min * 60.0 / net.sampling_time_s))
    fluid = demand_at(net, scenario, np.arange(steps)) * demand_scale  # (K, O, D, G)
    cum = np.concatenate([np.zeros((1,) + fluid.shape[1:]), np.cumsum(fluid, axis=0)])
    phase = rng.random(fluid.shape[1:])
    counts = np.diff(np.floor(cum + phase), axis=0).astype(int)
    origin_edges = origin_edges or [inner_edges[o] for o in net.origins]
    dest_edges = dest_edges or [inner_edges[d] for d in net.destinations]
    trips = []
    for k in range(steps):
        for (o, d, g) in zip(*np.nonzero(counts[k])):
            for _ in range(counts[k, o, d, g]):
                t = (k + rng.random()) * net.sampling_time_s
                fe = origin_edges[o][rng.integers(len(origin_edges[o]))]
                choices = [e for e in dest_edges[d] if e != fe]
                te = choices[rng.integers(len(choices))]
                trips.append(Trip("", k, round(t, 2), int(o), int(d), int(g), fe, te))
    trips.sort(key=lambda tr: (tr.depart_s, tr.origin, tr.dest, tr.group))
    return [replace(tr, vid=f"v{i}_{tr.origin}_{tr.dest}_{tr.group}") for i, tr in enumerate(trips)]


def build_scenario(
    net: Network,
    scenario: Scenario | str | None,
    directory: str | Path,
    layout: GridLayout | None = None,
    seed: int = 0,
    demand_scale: float = 1.0,
) -> SumoScenario:
    """Generate the street network, stations and demand of `net` in `directory` (created)."""
    layout = layout or GridLayout()
    if not isinstance(scenario, Scenario):
        scenario = net.scenario(scenario)
    rows, cols = grid_shape(net)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    net_file = out / "grid.net.xml"
    _netgenerate(net_file, rows, cols, layout, seed)
    junction_region, edge_region, edge_length, edge_mid, inner, boundary = _regions_by_geometry(
        net_file, rows, cols, layout)
    stations = _station_edges(inner, edge_mid, rows, cols, layout)
    add_file = out / "stations.add.xml"
    _write_additional(add_file, net, stations, edge_length, layout)
    trips = generate_trips(net, scenario, inner, seed=seed, demand_scale=demand_scale)
    return SumoScenario(net, scenario, layout, rows, cols, seed, out, net_file, add_file, junction_region,
                        edge_region, edge_length, inner, boundary, stations, trips)


def write_gui_config(scn: SumoScenario, path: str | Path | None = None) -> Path:
    """A `sumo-gui`-loadable configuration of the uncontrolled run (no coordinator).

    Every EV stops at the station of its origin region for its group's charging time,
    which is the plant's default command; the queue area is not used (no bridge decides).
    """
    path = Path(path) if path is not None else scn.directory / "uncontrolled.sumocfg"
    routes = path.with_suffix(".rou.xml")
    ts = scn.net.sampling_time_s
    lines = ["<routes>"]
    for tr in scn.trips:
        vtype = EV_TYPE if tr.group else CAR_TYPE
        lines.append(f'    <trip id="{tr.vid}" type="{vtype}" depart="{tr.depart_s:.2f}" from="{tr.from_edge}" '
                     f'to="{tr.to_edge}" departLane="best">')
        if tr.group:
            station = scn.charger_id(int(scn.net.origins[tr.origin]))
            lines.append(f'        <stop parkingArea="{station}" '
                         f'duration="{scn.net.charging_steps[tr.group] * ts:g}"/>')
        lines.append("    </trip>")
    lines.append("</routes>")
    routes.write_text("\n".join(lines) + "\n")
    path.write_text(
        "<configuration>\n    <input>\n"
        f'        <net-file value="{scn.net_file.name}"/>\n'
        f'        <route-files value="{routes.name}"/>\n'
        f'        <additional-files value="{scn.additional_file.name}"/>\n'
        "    </input>\n"
        f'    <random_number><seed value="{scn.seed}"/></random_number>\n'
        "</configuration>\n"
    )
    return path
