"""mfd_msgs_py: exact round trips, one test per validation rule, garbage never crashes."""

import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfd_msgs_py import (
    COMMAND_TOPIC,
    MAX_MESSAGE_BYTES,
    TOPIC_QOS,
    CommandMsg,
    Dims,
    ForecastMsg,
    LeaseMsg,
    MessageError,
    MetricsMsg,
    StateMsg,
    decode,
    decode_command,
    decode_forecast,
    decode_metrics,
    decode_state,
    encode,
    encode_command,
    encode_state,
    from_ros,
    qos_profile,
    to_ros,
)

DIMS = Dims(
    region_ids=(1, 2),
    origin_ids=(1,),
    destination_ids=(2,),
    edges=((1, 2), (2, 1)),
    G=2,
    S=3,
    network="two",
)

# floats whose shortest repr is long, tiny or at the bounds: exactness must hold for all
AWKWARD = [0.1 + 0.2, 1 / 3, 5e-324, 2.2250738585072014e-308, 1e9, 123456.789e-3, -0.0, 0.0]


def _values(rng, shape, hi=1.0):
    a = rng.uniform(0.0, hi, size=shape)
    special = [x for x in AWKWARD if 0.0 <= x <= hi]
    k = min(len(special), a.size)
    a.reshape(-1)[:k] = special[:k]
    return a


def make(kind, dims=DIMS, seed=0):
    """A valid message of `kind` for `dims`, with awkward floats in its arrays."""
    rng = np.random.default_rng(seed)
    R, O, D, E, G, S = dims.R, dims.O, dims.D, dims.E, dims.G, dims.S
    counts = lambda *shape: _values(rng, shape, hi=1e9)  # noqa: E731
    shares = lambda *shape: _values(rng, shape)  # noqa: E731
    if kind is StateMsg:
        return StateMsg(
            network=dims.network, step=7, sim_time_s=420.0, region_ids=dims.region_ids,
            origin_ids=dims.origin_ids, destination_ids=dims.destination_ids,
            n=counts(R, D, G), buffer=counts(O, D, G), queue=counts(R, D, G), release=counts(R, D, G, S),
            requested=0.1 + 0.2, exited=1 / 3, ev_requested=0.0, connected=5e-324, outflow=counts(R),
        )  # fmt: skip
    if kind is ForecastMsg:
        return ForecastMsg(network=dims.network, start_step=3, demand=counts(5, O, D, G))
    if kind is CommandMsg:
        return CommandMsg(
            network=dims.network, valid_from_step=7, valid_until_step=7, strategy="proposed", horizon=60,
            status="optimal", objective=-1 / 3, solve_time_s=0.125, edges=dims.edges,
            admission=shares(O, D, G), route=shares(E, D, G), charge=shares(R, D, G),
            exit=shares(D), queue_release=shares(R, D, G), connect=shares(R, D, G),
        )  # fmt: skip
    return MetricsMsg(
        network=dims.network, step=7, in_network=1 / 3, in_buffers=2.0, in_queues=0.0, on_chargers=1e9,
        exited=0.1 + 0.2, conservation_rel_error=3.6e-16,
        density=counts(R), queue=counts(R), charging=counts(R),
    )  # fmt: skip


KINDS = [StateMsg, ForecastMsg, CommandMsg, MetricsMsg]
DECODERS = dict(zip(KINDS, [decode_state, decode_forecast, decode_command, decode_metrics]))


def assert_same(a, b):
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert y.dtype == np.float64 and y.shape == x.shape, name
            assert x.astype(float).tobytes() == y.tobytes(), name  # bit-exact, -0.0 included
        else:
            assert x == y and type(x) is type(y), name


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
def test_round_trip_is_exact(kind):
    msg = make(kind)
    text = encode(msg, DIMS)
    assert json.loads(text)["schema"] == kind.SCHEMA
    assert_same(msg, DECODERS[kind](text, DIMS))
    assert_same(msg, decode(text.encode("utf-8"), DIMS))  # generic decoder, bytes input


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
def test_round_trip_without_dims(kind):
    msg = make(kind)
    assert_same(msg, DECODERS[kind](encode(msg), None))


def test_encode_accepts_dicts_objects_and_fills_from_dims():
    msg = make(StateMsg)
    # a PlantState-like object: no network, sim time or ids, plus attributes the message ignores
    plant_state = SimpleNamespace(**{k: getattr(msg, k) for k in ("step", "n", "buffer", "queue", "release",
                                                                  "requested", "exited", "ev_requested", "connected",
                                                                  "outflow")},
                                  charging="ignored")  # fmt: skip
    text = encode_state(plant_state, DIMS, sim_time_s=420.0)
    assert_same(msg, decode_state(text, DIMS))
    as_dict = {k: getattr(msg, k) for k in msg.__dataclass_fields__}
    assert decode_state(encode_state(as_dict, DIMS), DIMS).step == 7


def test_command_without_objective_round_trips_as_null():
    msg = make(CommandMsg)
    msg.objective = None
    text = encode(msg, DIMS)
    assert json.loads(text)["objective"] is None
    assert decode_command(text, DIMS).objective is None


def test_real_network_plant_state_and_default_command_round_trip():
    network = pytest.importorskip("mfd_model.network")
    from mfd_model.command import default_command
    from mfd_sim.plant import run_plant

    net = network.load_network()
    dims = Dims.from_network(net)
    assert (dims.R, dims.O, dims.D, dims.E, dims.G, dims.S) == (16, 4, 4, 48, 3, 40)
    _, _, plant = run_plant(net, net.scenario("heavy"), max_steps=40)
    st_ = plant.state
    got = decode_state(encode_state(st_, dims, sim_time_s=st_.step * net.sampling_time_s), dims)
    for name in ("n", "buffer", "queue", "release", "outflow"):
        assert np.array_equal(getattr(got, name), getattr(st_, name))
    assert (got.requested, got.connected) == (st_.requested, st_.connected)
    cmd = default_command(net)
    solve = dict(valid_from_step=0, valid_until_step=9, strategy="sp", horizon=1, status="fallback",
                 objective=None, solve_time_s=0.0)  # fmt: skip
    back = decode_command(encode_command(cmd, dims, **solve), dims)
    assert all(np.array_equal(getattr(back, f), a) for f, a in zip(
        ("admission", "route", "charge", "exit", "queue_release"), cmd.arrays()))  # fmt: skip


def test_a_state_without_outflow_leaves_it_out_and_a_version_1_state_reads_as_one():
    """`outflow` came with @2; a plant that does not measure it leaves it out, and @1 states read without it."""
    msg = make(StateMsg)
    msg.outflow = None
    obj = json.loads(encode(msg, DIMS))
    assert "outflow" not in obj and obj["schema"] == "mfd/state@2"
    assert decode_state(json.dumps(obj), DIMS).outflow is None
    obj["schema"] = "mfd/state@1"
    old = decode_state(json.dumps(obj), DIMS)
    assert old.outflow is None and np.array_equal(old.n, msg.n)
    with_outflow = json.loads(encode(make(StateMsg), DIMS))
    assert len(with_outflow["outflow"]) == DIMS.R
    assert decode_state(json.dumps(with_outflow), DIMS).outflow.shape == (DIMS.R,)


def test_dims_from_duck_typed_network():
    net = SimpleNamespace(name="two", region_ids=("a", "b"), origins=np.array([0]), destinations=np.array([1]),
                          edges=np.array([[0, 1], [1, 0]]), group_names=("g0", "g1"),
                          charging_steps=np.array([0, 4]))  # fmt: skip
    d = Dims.from_network(net)
    assert (d.R, d.O, d.D, d.E, d.G, d.S, d.edges) == (2, 1, 1, 2, 2, 4, (("a", "b"), ("b", "a")))


@pytest.mark.parametrize(
    "change",
    [dict(origin_ids=(9,)), dict(region_ids=(1, 1)), dict(G=0), dict(S=True), dict(edges=((1, 2, 1),))],
    ids=["unknown-origin", "duplicate-region", "no-groups", "bool-slots", "bad-edge"],
)
def test_dims_rejects_inconsistent_networks(change):
    base = {k: getattr(DIMS, k) for k in ("region_ids", "origin_ids", "destination_ids", "edges", "G", "S")}
    with pytest.raises(ValueError):
        Dims(**{**base, **change})


def test_every_example_in_schemas_md_decodes():
    doc = (Path(__file__).parents[1] / "src" / "mfd_msgs_py" / "SCHEMAS.md").read_text()
    examples = re.findall(r"```json\n(.*?)```", doc, flags=re.S)
    doc_dims = Dims(region_ids=(1, 2), origin_ids=(1,), destination_ids=(2,),
                    edges=((1, 2), (2, 1)), G=2, S=3, network="two-regions")  # fmt: skip
    kinds = [type(decode(text, doc_dims)) for text in examples]
    assert kinds == [*KINDS, LeaseMsg]


# ---- validation: one case per rule, each must name the field and the reason ----


def as_obj(kind):
    return json.loads(encode(make(kind), DIMS))


def set_field(kind, name, value):
    obj = as_obj(kind)
    obj[name] = value
    return json.dumps(obj)


def set_entry(kind, name, value):
    obj = as_obj(kind)
    target = obj[name]
    while isinstance(target[0], list):
        target = target[0]
    target[0] = value
    return json.dumps(obj)  # allow_nan: NaN/Infinity literals are what a sloppy publisher sends


def set_literal(kind, name, literal):
    """Raw JSON for a field, for literals Python's json never writes (e.g. 1e999)."""
    return set_field(kind, name, "@@").replace('"@@"', literal)


def drop(kind, name):
    obj = as_obj(kind)
    del obj[name]
    return json.dumps(obj)


CASES = {
    "invalid-json": (StateMsg, lambda: '{"schema": "mfd/state@1",', "message", "invalid JSON"),
    "not-an-object": (StateMsg, lambda: "[1, 2, 3]", "message", "not a JSON object"),
    "not-text": (StateMsg, lambda: 42, "message", "expected JSON text"),
    "not-utf8": (StateMsg, lambda: b'{"a": "\xff"}', "message", "invalid JSON"),
    "missing-field": (StateMsg, lambda: drop(StateMsg, "queue"), "queue", "missing field"),
    "missing-schema": (MetricsMsg, lambda: drop(MetricsMsg, "schema"), "schema", "missing field"),
    "unknown-field": (StateMsg, lambda: set_field(StateMsg, "speed", 1.0), "speed", "unknown field"),
    "wrong-kind": (StateMsg, lambda: set_field(StateMsg, "schema", "mfd/command@1"), "schema", "wrong message kind"),
    "unsupported-version": (StateMsg, lambda: set_field(StateMsg, "schema", "mfd/state@3"), "schema",
                            "unsupported version '3' of mfd/state (this build reads mfd/state@2 and mfd/state@1)"),
    "null-outflow": (StateMsg, lambda: set_field(StateMsg, "outflow", None), "outflow", "wrong shape"),
    "negative-outflow": (StateMsg, lambda: set_entry(StateMsg, "outflow", -1.0), "outflow", "negative value -1.0"),
    "outflow-per-layer": (StateMsg, lambda: set_field(StateMsg, "outflow", [[1.0], [2.0]]), "outflow",
                          "wrong shape"),  # fmt: skip
    "command-version-1": (CommandMsg, lambda: set_field(CommandMsg, "schema", "mfd/command@1"), "schema",
                          "unsupported version '1' of mfd/command (this build reads mfd/command@2)"),  # fmt: skip
    "edges-of-another-order": (CommandMsg, lambda: set_field(CommandMsg, "edges", [[2, 1], [1, 2]]), "edges",
                               "does not match the network's 2 edges in their order"),  # fmt: skip
    "edge-not-a-pair": (CommandMsg, lambda: set_field(CommandMsg, "edges", [[1, 2, 1], [2, 1]]), "edges",
                        "every edge is a [from, to] pair"),  # fmt: skip
    "schema-not-string": (CommandMsg, lambda: set_field(CommandMsg, "schema", 1), "schema", "expected a string"),
    "wrong-shape": (StateMsg, lambda: set_field(StateMsg, "n", [[[0.0, 0.0]]] * 3), "n",
                    "wrong shape: expected (R, D, G) = (2, 1, 2), axis R has length 3"),  # fmt: skip
    "too-deep": (MetricsMsg, lambda: set_field(MetricsMsg, "density", [[1.0], [2.0]]), "density", "wrong shape"),
    "not-nested": (StateMsg, lambda: set_field(StateMsg, "release", [1.0, 2.0]), "release", "wrong shape"),
    "ragged-forecast": (ForecastMsg, lambda: set_field(ForecastMsg, "demand", [[[[1.0, 1.0]]], [[[1.0]]]]),
                        "demand", "wrong shape"),  # fmt: skip
    "empty-forecast": (ForecastMsg, lambda: set_field(ForecastMsg, "demand", []), "demand", "empty forecast"),
    "nan": (StateMsg, lambda: set_entry(StateMsg, "n", float("nan")), "n", "NaN or infinity"),
    "infinity": (CommandMsg, lambda: set_entry(CommandMsg, "route", float("inf")), "route", "NaN or infinity"),
    "overflow-literal": (MetricsMsg, lambda: set_literal(MetricsMsg, "exited", "-1e999"), "exited", "NaN or infinity"),
    "negative-count": (StateMsg, lambda: set_entry(StateMsg, "buffer", -1.0), "buffer", "negative value -1.0"),
    "negative-scalar": (StateMsg, lambda: set_field(StateMsg, "requested", -2), "requested", "negative"),
    "share-above-1": (CommandMsg, lambda: set_entry(CommandMsg, "route", 1.5), "route", "share 1.5 outside [0, 1]"),
    "share-below-0": (CommandMsg, lambda: set_entry(CommandMsg, "exit", -0.1), "exit", "outside [0, 1]"),
    "above-bound": (StateMsg, lambda: set_entry(StateMsg, "release", 2e9), "release", "physical bound 1e+09"),
    "huge-int": (StateMsg, lambda: set_entry(StateMsg, "queue", 10**400), "queue", "physical bound"),
    "step-above-bound": (MetricsMsg, lambda: set_field(MetricsMsg, "step", 10**10), "step", "physical bound"),
    "unknown-region": (StateMsg, lambda: set_field(StateMsg, "region_ids", [1, 99]), "region_ids",
                       "unknown region id 99"),  # fmt: skip
    "region-order": (StateMsg, lambda: set_field(StateMsg, "region_ids", [2, 1]), "region_ids",
                     "does not match the network"),  # fmt: skip
    "duplicate-region": (StateMsg, lambda: set_field(StateMsg, "origin_ids", [1, 1]), "origin_ids", "duplicate"),
    "bool-region": (StateMsg, lambda: set_field(StateMsg, "destination_ids", [True]), "destination_ids",
                    "integer or a string"),  # fmt: skip
    "step-negative": (StateMsg, lambda: set_field(StateMsg, "step", -1), "step", "negative (-1)"),
    "step-not-int": (StateMsg, lambda: set_field(StateMsg, "step", 7.0), "step", "expected an integer, got 7.0"),
    "horizon-zero": (CommandMsg, lambda: set_field(CommandMsg, "horizon", 0), "horizon", "must be >= 1"),
    "valid-until-before-from": (CommandMsg, lambda: set_field(CommandMsg, "valid_until_step", 6),
                                "valid_until_step", "6 is before valid_from_step 7"),  # fmt: skip
    "bool-number": (MetricsMsg, lambda: set_field(MetricsMsg, "in_queues", True), "in_queues", "got boolean"),
    "string-in-array": (MetricsMsg, lambda: set_entry(MetricsMsg, "queue", "1"), "queue", "expected numbers"),
    "null-not-allowed": (CommandMsg, lambda: set_field(CommandMsg, "solve_time_s", None), "solve_time_s",
                         "expected a number, got null"),  # fmt: skip
    "wrong-network": (CommandMsg, lambda: set_field(CommandMsg, "network", "manhattan16"), "network",
                      "'manhattan16' is not this network ('two')"),  # fmt: skip
    "empty-status": (CommandMsg, lambda: set_field(CommandMsg, "status", ""), "status", "length 0"),
    "too-large": (StateMsg, lambda: " " * (MAX_MESSAGE_BYTES + 1), "message", "over the limit"),
    # checked before parsing: invalid JSON past the limit reports the size, not the syntax
    "too-large-unparsed": (StateMsg, lambda: "[" * (MAX_MESSAGE_BYTES + 1), "message", "over the limit"),
    "too-large-bytes": (StateMsg, lambda: ("é" * (MAX_MESSAGE_BYTES // 2 + 1)), "message", "bytes over the limit"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_decode_rejects(case):
    kind, text, field, reason = CASES[case]
    with pytest.raises(MessageError) as err:
        DECODERS[kind](text(), DIMS)
    assert err.value.field == field, str(err.value)
    assert reason in err.value.reason, str(err.value)
    assert str(err.value).startswith(f"{field}: ")


def test_deep_nesting_is_a_message_error_not_a_recursion_error():
    with pytest.raises(MessageError, match="invalid JSON"):
        decode("[" * 100_000 + "]" * 100_000)


@pytest.mark.parametrize(
    "change, field, reason",
    [
        (dict(n=np.full((2, 1, 2), np.nan)), "n", "NaN or infinity"),
        (dict(n=np.zeros((2, 1))), "n", "wrong shape"),
        (dict(n=[[1.0], [1.0, 2.0]]), "n", "not a regular numeric array"),
        (dict(step=1.5), "step", "expected an integer, got 1.5"),
        (dict(speed=1.0), "speed", "unknown field"),
    ],
    ids=["nan", "ndim", "ragged", "float-step", "typo"],
)
def test_encode_refuses_what_decode_would_reject(change, field, reason):
    msg = make(StateMsg)
    with pytest.raises(MessageError) as err:
        encode_state(msg, DIMS, **change)
    assert err.value.field == field and reason in err.value.reason


def test_encode_reports_a_missing_field():
    with pytest.raises(MessageError, match="^sim_time_s: missing field$"):
        encode_state(SimpleNamespace(step=0), DIMS)


def test_generic_decode_rejects_unknown_kinds():
    with pytest.raises(MessageError, match="^schema: unknown message kind 'mfd/plan@1'"):
        decode('{"schema": "mfd/plan@1"}')
    with pytest.raises(MessageError, match="^schema: missing field"):
        decode("{}")


# ---- robustness: nothing but MessageError, whatever arrives ----

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30,
)
ALL_DECODERS = [*DECODERS.values(), decode]


def assert_only_message_error(text):
    for decoder in ALL_DECODERS:
        for dims in (DIMS, None):
            try:
                decoder(text, dims)
            except MessageError:
                pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text() | st.binary())
def test_garbage_text_only_raises_message_error(text):
    assert_only_message_error(text)


@settings(max_examples=300, deadline=None)
@given(json_values)
def test_random_json_only_raises_message_error(value):
    assert_only_message_error(json.dumps(value))


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(KINDS), st.data())
def test_valid_message_with_one_field_replaced_only_raises_message_error(kind, data):
    obj = as_obj(kind)
    name = data.draw(st.sampled_from(sorted(obj)))
    obj[name] = data.draw(json_values)
    assert_only_message_error(json.dumps(obj))


# ---- topics ----


@pytest.mark.ros
def test_qos_profiles_build_for_every_topic():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    for topic, spec in TOPIC_QOS.items():
        qos = qos_profile(topic)
        assert qos.depth == spec.depth
        assert qos.reliability == ReliabilityPolicy.RELIABLE
    assert qos_profile(COMMAND_TOPIC).durability == DurabilityPolicy.TRANSIENT_LOCAL
    with pytest.raises(KeyError):
        qos_profile("/mfd/unknown")


@pytest.mark.ros
def test_ros_string_round_trip():
    text = encode(make(CommandMsg), DIMS)
    msg = to_ros(text)
    assert type(msg).__name__ == "String"
    assert_same(make(CommandMsg), decode_command(from_ros(msg), DIMS))


@pytest.mark.process
def test_encoding_imports_neither_ros_nor_mfd_sim():
    code = (
        "import sys, mfd_msgs_py as m\n"
        "m.decode(m.encode(m.MetricsMsg('x', 0, 0, 0, 0, 0, 0, 0, [1.0], [0.0], [0.0])))\n"
        "bad = [k for k in ('rclpy', 'std_msgs', 'mfd_sim') if k in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_command_message_carries_exactly_the_plant_commands_arrays():
    from dataclasses import fields

    from mfd_model.command import COMMAND_FIELDS, PlantCommand
    from mfd_msgs_py import CommandMsg

    arrays = tuple(f.name for f in fields(CommandMsg) if "spec" in f.metadata and f.metadata["spec"].kind == "array")
    assert COMMAND_FIELDS == tuple(f.name for f in fields(PlantCommand)) == arrays
