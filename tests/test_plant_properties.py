"""Property tests: random small networks, demands and commands never break the plant.

Every step of every run must keep the plant's physics: no InvariantViolation,
vehicles conserved to 1e-9 relative, nothing negative, queues <= Q_bar,
chargers <= C_bar, density <= rho_J, and EVs leave their charging group only
by connecting to a charger (S^d - S^c = EVs with demand not yet connected).
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfd_model.command import PlantCommand, default_command, outflow_share_sum, validate_command
from mfd_model.network import network_from_dict
from mfd_model.state import empty_state
from mfd_sim.plant import Plant
from netfactory import net_dict

TOL = 1e-9

SETTINGS = settings(
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=False,
)


@st.composite
def networks(draw, min_groups=1):
    """A random connected network of 2-6 regions with valid parameters."""
    n = draw(st.integers(2, 6))
    # a random spanning tree keeps it connected; extra edges add cycles
    edges = {(draw(st.integers(0, i - 1)), i) for i in range(1, n)}
    for a, b in draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=5)):
        if a != b:
            edges.add((min(a, b), max(a, b)))
    ids = draw(st.permutations(list(range(1, n + 1))))  # file order differs from id order
    regions = {}
    min_cross_s = np.inf
    for i in ids:
        rho_c = draw(st.floats(5.0, 60.0))
        p = {
            "length_km": draw(st.floats(0.3, 3.0)),
            "rho_c": rho_c,
            "rho_j": rho_c + draw(st.floats(5.0, 150.0)),
            "q_c": draw(st.floats(200.0, 3000.0)),
            "b_max": draw(st.one_of(st.just(0.0), st.floats(0.0, 6000.0))),
            "alpha": draw(st.floats(0.0, 0.95)),
            "chargers": draw(st.one_of(st.just(0.0), st.floats(0.0, 30.0))),
            "queue": draw(st.one_of(st.just(0.0), st.floats(0.0, 12.0))),
        }
        regions[i] = p
        min_cross_s = min(min_cross_s, p["length_km"] / (p["q_c"] / p["rho_c"]) * 3600.0)
    # T_s up to the longest valid one (v_f*T_s = L_r: a region can empty in one step)
    ts = min_cross_s * draw(st.one_of(st.just(1.0), st.floats(0.05, 1.0)))
    n_groups = draw(st.integers(min_groups, 3))
    weights = [draw(st.floats(0.05, 1.0)) for _ in range(n_groups)]
    groups = [
        {
            "name": f"g{l}",
            "charging_steps": 0 if l == 0 else draw(st.integers(1, 4)),
            "share": w / sum(weights),
        }
        for l, w in enumerate(weights)
    ]
    origins = draw(st.lists(st.sampled_from(ids), min_size=1, max_size=n, unique=True))
    dests = draw(st.lists(st.sampled_from(ids), min_size=1, max_size=n, unique=True))
    d = net_dict(
        ids,
        [(ids[a], ids[b]) for a, b in sorted(edges)],
        origins,
        dests,
        groups=groups,
        regions=regions,
        sampling_time_s=ts,
    )
    d["region_defaults"] = None
    return network_from_dict(d)


def random_command(net, rng) -> PlantCommand:
    """Random non-negative shares per (r, d, l) over edges + charge + exit, summing to at most 1.

    Some layers send all of their sending flow, some hold a random part of it
    (perimeter metering), some hold all of it.
    """
    R, D, G, E, O = (
        net.n_regions,
        len(net.destinations),
        net.n_groups,
        len(net.edges),
        len(net.origins),
    )
    sparsity = rng.choice([0.0, 0.5, 0.9])

    def shares(shape):
        return rng.random(shape) * (rng.random(shape) >= sparsity)

    def admission(shape):
        # a mix of closed, open and partial gates
        return rng.choice([0.0, 1.0, rng.random()], size=shape) * rng.random(shape) ** 0.2

    route, charge, exit_ = shares((E, D, G)), shares((R, D, G)), shares(D)
    charge[:, :, 0] = 0.0
    cmd = PlantCommand(admission((O, D, G)), route, charge, exit_, admission((R, D, G)), admission((R, D, G)))
    total = outflow_share_sum(net, cmd)
    # an (r, d, l) whose shares all came out 0 falls back to the default's
    dflt = default_command(net)
    none = total == 0
    cmd.route += dflt.route * none[net.edges[:, 0]]
    cmd.charge += dflt.charge * none
    cmd.exit += dflt.exit * none[net.destinations, np.arange(D), 0]
    sent = rng.choice([1.0, 1.0, rng.random(), 0.0], size=(R, D, G))  # the part not held
    scale = sent / outflow_share_sum(net, cmd)
    cmd.route *= scale[net.edges[:, 0]]
    cmd.charge *= scale
    cmd.exit *= scale[net.destinations, np.arange(D), 0]
    return cmd


def check_state(net, st_, demanded: float):
    n, buf, q, rel = st_.n, st_.buffer, st_.queue, st_.release
    for name, a in (("n", n), ("buffer", buf), ("queue", q), ("release", rel)):
        assert (a >= 0).all(), f"{name} negative: {a.min()}"
    assert abs(st_.requested - demanded) <= 1e-12 * max(1.0, demanded)
    present = n.sum() + buf.sum() + q.sum() + rel.sum()
    assert abs(present + st_.exited - st_.requested) <= TOL * max(1.0, st_.requested)
    assert (q.sum(axis=(1, 2)) <= net.queue * (1 + TOL) + TOL).all()
    assert (rel.sum(axis=(1, 2, 3)) <= net.chargers * (1 + TOL) + TOL).all()
    assert (n.sum(axis=(1, 2)) / net.length_km <= net.rho_j * (1 + TOL)).all()
    # group 0 never queues nor charges
    assert (q[:, :, 0] == 0).all() and (rel[:, :, 0] == 0).all()
    # EVs stop owing a charge only by connecting (none exits first): S^d - S^c equals
    # the EVs of groups >= 1 still in buffers, in the network and in queues
    owing = buf[:, :, 1:].sum() + n[:, :, 1:].sum() + q[:, :, 1:].sum()
    assert abs((st_.ev_requested - st_.connected) - owing) <= TOL * max(1.0, st_.requested)


@SETTINGS
@given(
    net=networks(),
    seed=st.integers(0, 2**32 - 1),
    steps=st.integers(5, 80),
    scale=st.sampled_from([0.0, 1.0, 10.0, 100.0, 1000.0]),
    p_default=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_random_plant_runs_keep_the_invariants(net, seed, steps, scale, p_default):
    rng = np.random.default_rng(seed)
    plant = Plant(net)
    shape = plant.state.buffer.shape
    demanded = 0.0
    exited = 0.0
    for _ in range(steps):
        demand = scale * rng.random(shape) * (rng.random(shape) < 0.7)
        demanded += demand.sum()
        if rng.random() < p_default:
            cmd = None
        else:
            cmd = random_command(net, rng)
            validate_command(net, cmd)
        rec = plant.step(cmd, demand=demand)  # raises InvariantViolation on a broken step
        assert rec.conservation_rel_error <= TOL
        assert plant.state.exited >= exited - 1e-12
        exited = plant.state.exited
        for v in (rec.admitted, rec.exited, rec.transferred, rec.connected, rec.released):
            assert v >= 0
        assert rec.turned_back >= -1e-12 and rec.held_release >= -1e-12
        check_state(net, plant.state, demanded)


@SETTINGS
@given(net=networks(), steps=st.integers(20, 120))
def test_default_command_with_the_scenario_keeps_the_invariants(net, steps):
    # the scenario's trapezoid (mean 3000 veh/h) under the uncontrolled default
    plant = Plant(net, net.scenario("s"))
    demanded = 0.0
    for k in range(steps):
        demanded += plant.demand(k).sum()
        rec = plant.step()
        assert rec.conservation_rel_error <= TOL
        check_state(net, plant.state, demanded)


def random_state(net, rng):
    """A random reachable-looking state: regions up to jam, queues up to Q_bar, chargers
    up to C_bar (EVs of group l due within tau_l steps), some vehicles buffered."""
    st_ = empty_state(net)
    R, D, G = st_.n.shape
    full = rng.choice([0.0, 0.5, 0.9, 0.99, 1.0], size=R) * rng.random(R) ** 0.1
    layers = rng.random((R, D, G)) * (rng.random((R, D, G)) < 0.7) + 1e-12
    st_.n[...] = layers / layers.sum(axis=(1, 2), keepdims=True) * (full * net.rho_j * net.length_km)[:, None, None]
    if G > 1:
        q = rng.random((R, D, G - 1)) + 1e-12
        st_.queue[:, :, 1:] = q / q.sum(axis=(1, 2), keepdims=True) * (net.queue * rng.random(R))[:, None, None]
        rel = rng.random(st_.release.shape)
        rel[:, :, 0] = 0.0
        for l in range(1, G):
            rel[:, :, l, net.charging_steps[l]:] = 0.0
        tot = rel.sum(axis=(1, 2, 3))
        frac = rng.choice([0.5, 1.0], size=R)
        rel *= np.divide(net.chargers * frac, tot, out=np.zeros(R), where=tot > 0)[:, None, None, None]
        st_.release[...] = rel
    st_.buffer[...] = rng.random(st_.buffer.shape) * 20.0
    st_.requested = st_.vehicles_present()
    owing = st_.buffer[:, :, 1:].sum() + st_.n[:, :, 1:].sum() + st_.queue[:, :, 1:].sum()
    st_.ev_requested = owing  # so that S^d - S^c = owing holds from the start
    return st_


@SETTINGS
@given(
    net=networks(min_groups=2),
    seed=st.integers(0, 2**32 - 1),
    steps=st.integers(3, 30),
    scale=st.sampled_from([0.0, 10.0, 1000.0]),
)
def test_random_congested_states_keep_the_invariants(net, seed, steps, scale):
    # start near jam with busy stations, so held releases, turned-back EVs and
    # inflows scaled to the room left all occur
    rng = np.random.default_rng(seed)
    start = random_state(net, rng)
    plant = Plant(net, state=start)
    shape = start.buffer.shape
    demanded = start.requested
    for _ in range(steps):
        demand = scale * rng.random(shape)
        demanded += demand.sum()
        cmd = random_command(net, rng) if rng.random() < 0.8 else None
        rec = plant.step(cmd, demand=demand)
        assert rec.conservation_rel_error <= TOL
        check_state(net, plant.state, demanded)
