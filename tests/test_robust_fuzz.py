"""Hostile input on real topics: both nodes refuse it with a clear reason, keep their last good state, stay alive.

Every message below is malformed in a way the generator knows: invalid JSON,
a wrong schema version, missing and extra fields, wrong types and shapes,
NaN / ±inf / negative / huge values, unknown regions, a command for a past
step, and messages of several MB.  Each goes through a real DDS topic into
an in-process node (own Context and domain, bounded spins, one message at a
time: the command and forecast topics keep only the last message).  After
each message the node must have counted one rejection and logged one line
naming the field the generator broke; after each batch its state must be
unchanged, and a valid message must then get exactly the answer a ROS-free
reference gives (the simulator's plant step, the coordinator's command).
A second pass calls the nodes' subscription callbacks directly with more of
the same (and texts DDS cannot carry: lone surrogates, NUL characters).

Size: ``MFD_FUZZ_MESSAGES`` messages in total over this file (default 1500,
about 20 s); the documented full run is ``MFD_FUZZ_MESSAGES=20000``.  With
``MFD_FUZZ_REPORT=path.json`` the counts per node and category are written
there (docs/robustness.md quotes them).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_experiments.robustness import small_network_dict, write_network
from mfd_model.command import default_command
from mfd_model.demand import demand_series
from mfd_model.messages import command_text, dims_of, forecast_text, state_from_msg, state_text
from mfd_model.network import load_network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    FORECAST_TOPIC,
    MAX_MESSAGE_BYTES,
    MAX_TEXT,
    STATE_TOPIC,
    CommandMsg,
    ForecastMsg,
    StateMsg,
    decode_command,
    decode_state,
    qos_profile,
)
from mfd_sim.plant import Plant
from mfd_sim.simulator_node import SimulatorNode
from ros_harness import RosHarness, assert_records_equal, assert_states_equal

pytestmark = pytest.mark.ros

TOTAL = int(os.environ.get("MFD_FUZZ_MESSAGES", "1500"))
BATCH = 25  # hostile messages per hypothesis example on a topic
DIRECT_BATCH = 100  # per example, straight into the callbacks
H = 4  # coordinator horizon (small: every answer is a real solve)
MAX_LOG_LINE = 1000  # a reason longer than this is not "clear" (and floods logs)
SPIN_S = 10.0
# of TOTAL: the simulator over DDS, the coordinator over DDS, both directly, and the multi-MB messages
SHARES = {"sim-topic": 0.35, "coord-topic": 0.35, "sim-direct": 0.15, "coord-direct": 0.15}
COUNTS: dict[str, Counter] = {}


def _budget(part: str, batch: int) -> int:
    return max(2, math.ceil(TOTAL * SHARES[part] / batch))


def _count(node: str, category: str, n: int = 1) -> None:
    COUNTS.setdefault(node, Counter())[category] += n


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    total = sum(sum(c.values()) for c in COUNTS.values())
    path = os.environ.get("MFD_FUZZ_REPORT")
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps({"messages": total, "requested": TOTAL,
                                          "by_node": {k: dict(v) for k, v in COUNTS.items()}}, indent=2) + "\n")
    print(f"\nfuzz: {total} hostile messages, {dict((k, sum(v.values())) for k, v in COUNTS.items())}")


@pytest.fixture(scope="module")
def net_path(tmp_path_factory):
    d = small_network_dict(3)
    # demand for days: the simulator steps once per example and must not reach the end of its run
    d["scenarios"]["peak"].update(plateau_end_min=10_000, end_min=10_000)
    d["max_run_min"] = 10_000
    return write_network(d, tmp_path_factory.mktemp("fuzznet"))


@pytest.fixture(scope="module")
def net(net_path):
    return load_network(net_path)


# -- logs -------------------------------------------------------------------------------
class LogTap:
    """Stands in for a node's logger: records every line and passes it on to the real one."""

    def __init__(self, logger):
        self._logger = logger
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, level):
        real = getattr(self._logger, level)

        def log(message, *args, **kwargs):
            self.lines.append((level, message))
            return real(message, *args, **kwargs)

        return log


def tap(node) -> LogTap:
    t = LogTap(node.get_logger())
    node.get_logger = lambda: t  # the instance attribute shadows Node.get_logger
    return t


def assert_clear_refusal(line, prefix: str, field: str):
    level, text = line
    assert level == "warning", line
    assert text.startswith(prefix), text[:200]
    assert text.isprintable(), f"not one printable line: {text[:200]!r}"
    reason = text[len(prefix):]
    if field is None:  # the field's name is hostile itself: any name
        assert ": " in reason
    elif field.endswith("."):  # the plant's check: "command.route: ..."
        assert reason.startswith(field), reason[:200]
    else:
        assert reason.startswith(f"{field}: "), (field, reason[:200])
    assert len(text) <= MAX_LOG_LINE, f"log line of {len(text)} characters: {text[:200]}..."


# -- hostile messages ------------------------------------------------------------------------
KINDS = {"command": CommandMsg, "state": StateMsg, "forecast": ForecastMsg}
SCHEMAS = ("mfd/state@2", "mfd/state@1", "mfd/forecast@1", "mfd/command@2", "mfd/metrics@1", "mfd/command@1")
# the versions a reader of each kind accepts: not a hostile schema for it
READABLE = {cls.SCHEMA: {cls.SCHEMA, *cls.READS} for cls in KINDS.values()}
RAW = "@@raw@@"  # marks a literal that Python values cannot produce: "@@raw@@1e999" -> 1e999


class Hostile(tuple):
    """(category, field the refusal must name, text), shown short when hypothesis reports an example."""

    def __new__(cls, category, field, text):
        return super().__new__(cls, (category, field, text))

    def __repr__(self):
        cat, field, text = self
        return f"Hostile({cat!r}, {field!r}, {len(text)} chars: {text[:160]!r})"


def specs(kind):
    return [(f.name, f.metadata["spec"]) for f in dataclasses.fields(KINDS[kind])]


def dumps(obj) -> str:
    text = json.dumps(obj, separators=(",", ":"))  # NaN and Infinity as JSON tokens (Python reads them)
    return re.sub(f'"{RAW}([^"]*)"', r"\1", text) if RAW in text else text


SAFE_CHARS = st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00")  # what DDS carries as it is
safe_text = st.text(SAFE_CHARS, max_size=40)
any_text = st.text(max_size=40)  # inside JSON: json.dumps escapes every character (ASCII on the wire)
json_scalars = (
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False, allow_infinity=False) | any_text
)
json_values = st.recursive(json_scalars, lambda c: st.lists(c, max_size=3) | st.dictionaries(any_text, c, max_size=3),
                           max_leaves=6)


def _wrong_type(spec_kind: str, nullable: bool):
    options = [st.just({"a": 1}), st.booleans()]
    if spec_kind in ("number", "array", "ids"):
        options.append(st.just("7"))
    if spec_kind in ("int",):
        options += [st.floats(-1e6, 1e6).map(lambda x: float(int(x))), st.just("3"),
                    st.lists(st.integers(0, 5), max_size=2)]
    if spec_kind == "number":
        options += [st.just("1.5"), st.lists(st.floats(0, 1), min_size=1, max_size=2)]
    if spec_kind in ("text", "network"):
        options += [st.integers(), st.lists(safe_text, max_size=2)]
    if spec_kind == "ids":
        options += [st.integers(), safe_text]
    if spec_kind == "array":
        options += [safe_text]
    if not nullable:
        options.append(st.none())
    return st.one_of(options)


def _bad_number(rule: str):
    common = [st.sampled_from([float("nan"), float("inf"), float("-inf"), RAW + "1e999", RAW + "-1e999",
                               RAW + "1" + "0" * 400])]
    if rule == "share":
        return st.one_of(common + [st.floats(min_value=1.0, max_value=1e308, exclude_min=True),
                                   st.floats(min_value=-1e12, max_value=-1e-300), st.integers(2, 10**30),
                                   st.integers(-10**30, -1)])
    if rule == "objective":
        return st.one_of(common + [st.floats(min_value=1e15, max_value=1e308, exclude_min=True),
                                   st.floats(min_value=-1e308, max_value=-1e15, exclude_max=True)])
    return st.one_of(common + [st.floats(min_value=1e9, max_value=1e308, exclude_min=True),
                               st.floats(min_value=-1e12, max_value=-1e-300), st.integers(10**9 + 1, 10**30),
                               st.integers(-10**30, -1)])


def _lists_at(value, depth):
    """Every list at nesting depth `depth` (0 = the array itself), with the path to it."""
    level = [((), value)]
    for _ in range(depth):
        level = [(p + (i,), x) for p, v in level if isinstance(v, list) for i, x in enumerate(v)]
    return [(p, v) for p, v in level if isinstance(v, list)]


def _set(obj, path, value):
    for i in path[:-1]:
        obj = obj[i]
    obj[path[-1]] = value


@st.composite
def hostile(draw, kind: str, base: dict, step: int | None = None, network: str = ""):
    """(category, field the refusal must name, JSON text) for a message of `kind` derived from a valid `base`."""
    fields = specs(kind)
    names = [n for n, _ in fields]
    required = [n for n, s in fields if not s.optional]  # an optional field left out is no fault
    cats = ["json", "schema", "missing", "extra", "type", "value", "shape", "ids", "int"]
    if kind == "command":
        cats += ["past", "window", "semantic"]
    cat = draw(st.sampled_from(cats))
    obj = copy.deepcopy(base)
    if cat == "json":
        how = draw(st.sampled_from(["truncated", "garbage", "not-object", "bom", "trailing"]))
        text = dumps(base)
        if how == "truncated":
            return Hostile(cat, "message", text[: draw(st.integers(0, 10**9)) % len(text)])
        if how == "garbage":
            g = draw(safe_text)
            try:
                if isinstance(json.loads(g), dict):
                    g = g + "]"
            except ValueError:
                pass
            return Hostile(cat, "message", g)
        if how == "not-object":
            v = draw(json_values.filter(lambda x: not isinstance(x, dict)))
            return Hostile(cat, "message", json.dumps(v))
        if how == "bom":
            return Hostile(cat, "message", "\ufeff" + text)
        return Hostile(cat, "message", text + draw(st.sampled_from(["x", "}", ",", " 1", "{}"])))
    if cat == "schema":
        if draw(st.booleans()):
            del obj["schema"]
        else:
            right = obj["schema"]
            obj["schema"] = draw(st.one_of(
                st.sampled_from([s for s in SCHEMAS if s not in READABLE.get(right, {right})]
                                + [right.rpartition("@")[0] + v for v in ("@0", "@3", "@1.1", "@", "") if v]),
                safe_text.filter(lambda s: s != right), st.integers(), st.none(), st.lists(st.just(right), max_size=1)))
        return Hostile(cat, "schema", dumps(obj))
    if cat == "missing":
        gone = draw(st.sets(st.sampled_from(required), min_size=1))
        for n in gone:
            del obj[n]
        return Hostile(cat, next(n for n in names if n in gone), dumps(obj))
    if cat == "extra":
        key = draw(st.one_of(any_text, st.text(min_size=MAX_TEXT, max_size=MAX_TEXT + 50), st.just("\ud800"))
                   .filter(lambda k: k != "schema" and k not in names))
        obj[key] = draw(json_values)
        # a key with control characters or lone surrogates is named escaped (any name, but a clean line)
        return Hostile(cat, key[:MAX_TEXT] if key[:MAX_TEXT].isprintable() else None, dumps(obj))
    if cat == "type":
        name, s = draw(st.sampled_from(fields))
        obj[name] = draw(_wrong_type(s.kind, s.nullable))
        return Hostile(cat, name, dumps(obj))
    if cat == "value":
        name, s = draw(st.sampled_from([(n, s) for n, s in fields if s.kind in ("number", "array")]))
        bad = draw(_bad_number(s.rule))
        if s.kind == "number":
            obj[name] = bad
        else:
            leaf_lists = _lists_at(obj[name], len(s.axes) - 1)
            path, lst = draw(st.sampled_from(leaf_lists))
            lst[draw(st.integers(0, len(lst) - 1))] = bad
        return Hostile(cat, name, dumps(obj))
    if cat == "shape":
        name, s = draw(st.sampled_from([(n, s) for n, s in fields if s.kind == "array"]))
        free0 = s.axes[0] == "steps"
        how = draw(st.sampled_from(["drop", "append", "scalar", "empty", "deeper", "flatter"]))
        depth = draw(st.integers(1 if free0 else 0, len(s.axes) - 1))
        if how == "scalar":
            obj[name] = draw(st.floats(0, 1))
        elif how == "empty":
            obj[name] = []
        else:
            path, lst = draw(st.sampled_from(_lists_at(obj[name], depth)))
            i = draw(st.integers(0, len(lst) - 1))
            if how == "drop":
                lst.pop(i)
            elif how == "append":
                lst.append(copy.deepcopy(lst[i]))
            elif how == "deeper":
                lst[i] = [lst[i]]
            else:  # a number where a list was, or a list where a number was
                lst[i] = 0.5 if isinstance(lst[i], list) else [lst[i], lst[i]]
        return Hostile(cat, name, dumps(obj))
    if cat == "ids":
        id_fields = [n for n, s in fields if s.kind in ("ids", "network")]
        name = draw(st.sampled_from(id_fields))
        if name == "network":
            obj[name] = draw(st.one_of(st.just(""), st.just("n" * (MAX_TEXT + 1)),
                                       st.text(min_size=1, max_size=MAX_TEXT).filter(lambda x: x != network),
                                       st.just("\ud800\n")))
            return Hostile(cat, name, dumps(obj))
        ids = obj[name]
        how = draw(st.sampled_from(
            ["unknown", "unknown-text", "long-text", "duplicate", "reversed", "drop", "float", "null"]))
        if how == "unknown":
            ids[draw(st.integers(0, len(ids) - 1))] = draw(st.sampled_from([0, -1, 10, 99, 10**9, 10**20]))
        elif how == "unknown-text":
            ids[draw(st.integers(0, len(ids) - 1))] = str(ids[0])  # "1" is not region 1
        elif how == "long-text":
            ids.append("r" * draw(st.integers(MAX_TEXT, 200_000)))
        elif how == "duplicate":
            ids.append(ids[0])
        elif how == "reversed":
            ids.reverse()
        elif how == "drop":
            ids.pop()
        elif how == "float":
            ids[0] = float(ids[0])
        else:
            ids[0] = None
        return Hostile(cat, name, dumps(obj))
    if cat == "int":
        name, s = draw(st.sampled_from([(n, s) for n, s in fields if s.kind == "int"]))
        obj[name] = draw(st.one_of(st.integers(-10**12, s.minimum - 1), st.integers(10**9 + 1, 10**15)))
        return Hostile(cat, name, dumps(obj))
    if cat == "past":  # a command whose window ended before the plant's current step
        # draws whose bounds do not depend on the step: hypothesis replays them against another step
        start = max(0, step - 1 - draw(st.integers(0, 10**6)) % step)
        obj["valid_from_step"], obj["valid_until_step"] = start, start + draw(st.integers(0, 10**6)) % (step - start)
        return Hostile(cat, "valid_until_step", dumps(obj))
    if cat == "window":
        obj["valid_until_step"] = obj["valid_from_step"] - 1 - draw(st.integers(0, 10**6)) % obj["valid_from_step"]
        return Hostile(cat, "valid_until_step", dumps(obj))
    # semantic: decodes, but the plant cannot apply it
    how = draw(st.sampled_from(["route-sum", "charge-group0"]))
    if how == "route-sum":  # every share raised toward 1: each layer then sends more than it has
        lift = draw(st.floats(0.5, 1.0))
        obj["route"] = [[[v + lift * (1.0 - v) for v in g] for g in d] for d in obj["route"]]
        return Hostile(cat, "command.", dumps(obj))
    r, d = draw(st.integers(0, len(obj["charge"]) - 1)), draw(st.integers(0, len(obj["charge"][0]) - 1))
    obj["charge"][r][d][0] = draw(st.floats(0.01, 1.0))
    return Hostile(cat, "command.", dumps(obj))


def big_message(kind: str, base: dict, how: str, mb: float):
    """(field, text) of a message of about `mb` MB (over the 8 MiB limit for "oversize")."""
    n = int(mb * 1024 * 1024)
    obj = copy.deepcopy(base)
    array = {"command": "exit", "state": "n", "forecast": "demand"}[kind]
    text_field = {"command": "status", "state": "network", "forecast": "network"}[kind]
    if how == "oversize":
        return "message", dumps(base)[:-1] + " " * (MAX_MESSAGE_BYTES + n - len(dumps(base))) + "}"
    if how == "padded-bad":  # valid JSON, several MB of whitespace, one bad value at the end
        obj["schema"] = obj["schema"].rpartition("@")[0] + "@9"
        return "schema", dumps(obj)[:-1] + " " * n + "}"
    if how == "long-array":
        obj[array] = [0.5] * (n // 4)
        return array, dumps(obj)
    if how == "deep":
        return "message", "[" * n
    if how == "many-keys":
        for i in range(n // 12):
            obj[f"k{i:09d}"] = 0
        return "k000000000", dumps(obj)
    if how == "long-text":
        obj[text_field] = "x" * n
        return text_field, dumps(obj)
    if how == "long-number":
        field = {"command": "solve_time_s", "state": "requested", "forecast": "start_step"}[kind]
        obj[field] = RAW + "1" + "0" * n + ".0"
        return field, dumps(obj)
    # a region id (state) / network name (others) of several MB
    if kind == "state":
        obj["region_ids"][0] = "r" * n
        return "region_ids", dumps(obj)
    obj["network"] = "n" * n
    return "network", dumps(obj)


BIG_KINDS = ("oversize", "padded-bad", "long-array", "deep", "many-keys", "long-text", "long-number", "long-id")
def fuzz(examples: int):
    return settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


# -- the simulator -----------------------------------------------------------------------------
class SimRig:
    """The simulator waiting in lock-step for its next command, a vandal beside it, and a reference plant."""

    def __init__(self, net, net_path):
        from std_msgs.msg import String

        self.String = String
        self.net, self.dims = net, dims_of(net)
        self.ros = RosHarness()
        self.sim = self.ros.add(SimulatorNode(
            context=self.ros.context, network_config=str(net_path), min_state_subscribers=0, exit_on_done=False,
            log_every=0, lockstep_timeout_s=3600.0, forecast_steps=H))
        self.log = tap(self.sim)
        vandal = self.ros.node("vandal")
        self.pub = vandal.create_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC))
        self.states = []
        vandal.create_subscription(String, STATE_TOPIC,
                                   lambda m: self.states.append((json.loads(m.data)["step"], m.data)),
                                   qos_profile(STATE_TOPIC))
        assert self.ros.spin_until(
            lambda: self.pub.get_subscription_count() == 1 and self.sim.waiting_for_command, SPIN_S)
        self.ref = Plant(net, net.scenario())
        self.rng = np.random.default_rng(0)
        # a command held for the whole test: what the simulator must keep whatever arrives
        self.apply(default_command(net), until=10**6)

    def command(self, cmd, k, until=None):
        return command_text(cmd, self.dims, valid_from_step=k, valid_until_step=k if until is None else until,
                            strategy="proposed", horizon=H, status="optimal", objective=1.0, solve_time_s=0.01)

    def apply(self, cmd, until=None):
        """A valid command for the current step: the simulator steps exactly as the reference plant."""
        k = self.sim.session.step
        self.pub.publish(self.String(data=self.command(cmd, k, until)))
        assert self.ros.spin_until(lambda: self.states and self.states[-1][0] == k + 1, SPIN_S)
        want = self.ref.step(cmd)
        assert_records_equal(self.sim.session.records[-1:], [want], atol=0.0)
        assert_states_equal(state_from_msg(decode_state(self.states[-1][1], self.dims)), self.ref.state, atol=0.0)

    def random_command(self):
        cmd = default_command(self.net)
        cmd.admission[:] = self.rng.uniform(0.2, 1.0, cmd.admission.shape)
        cmd.queue_release[:] = self.rng.uniform(0.0, 1.0, cmd.queue_release.shape)
        return cmd

    def snapshot(self):
        s = self.sim.session
        held = [(id(h), h.msg.valid_from_step, h.msg.valid_until_step) for h in s.commands.held]
        return (s.step, s.plant.state.copy(), held,
                len(s.records), self.sim.waiting_for_command, self.sim.timeouts, len(self.states))

    def assert_unchanged(self, snap):
        now = self.snapshot()
        assert now[0] == snap[0] and now[2:] == snap[2:], (now[0], snap[0], now[2:], snap[2:])
        assert_states_equal(now[1], snap[1], atol=0.0)

    def base(self) -> dict:
        return json.loads(self.command(self.random_command(), self.sim.session.step))

    def close(self):
        self.ros.close()


@pytest.fixture(scope="module")
def sim_rig(net, net_path):
    rig = SimRig(net, net_path)
    yield rig
    rig.close()


def _send_all(rig, node, messages, send, counter, prefix, name):
    for cat, field, text in messages:
        before, lines = counter(), len(rig.log.lines)
        send(text)
        assert rig.ros.spin_until(lambda before=before: counter() == before + 1, SPIN_S), (cat, field, text[:300])
        new = rig.log.lines[lines:]
        assert len(new) == 1, new
        assert_clear_refusal(new[0], prefix, field)
        _count(name, cat)


@fuzz(_budget("sim-topic", BATCH))
@given(data=st.data())
def test_simulator_refuses_hostile_commands_over_dds(sim_rig, data):
    rig = sim_rig
    base = rig.base()
    k = rig.sim.session.step
    msgs = data.draw(st.lists(hostile("command", base, k, rig.dims.network), min_size=BATCH, max_size=BATCH))
    snap = rig.snapshot()
    _send_all(rig, rig.sim, msgs, lambda t: rig.pub.publish(rig.String(data=t)), lambda: rig.sim.rejected,
              "command rejected: ", "simulator")
    rig.assert_unchanged(snap)
    rig.apply(rig.random_command())  # and it still answers a valid command correctly


@fuzz(_budget("sim-direct", DIRECT_BATCH))
@given(data=st.data())
def test_simulator_callback_refuses_hostile_commands(sim_rig, data):
    """Straight into the subscription callback: more volume, and texts DDS cannot carry."""
    rig = sim_rig
    base = rig.base()
    k = rig.sim.session.step
    msgs = data.draw(st.lists(hostile("command", base, k, rig.dims.network),
                              min_size=DIRECT_BATCH, max_size=DIRECT_BATCH))
    text = json.dumps(base)
    inside = text.index('"network": "') + len('"network": "') + 3  # within the network name
    # a raw lone surrogate and a raw NUL (DDS can carry neither): a foreign name, a control character in JSON
    msgs += [("ids", "network", text[:inside] + "\ud800" + text[inside:]),
             ("json", "message", text[:inside] + "\x00" + text[inside:])]
    snap = rig.snapshot()
    for cat, field, t in msgs:
        before, lines = rig.sim.rejected, len(rig.log.lines)
        rig.sim._on_command(rig.String(data=t))
        assert rig.sim.rejected == before + 1, (cat, field, t[:300])
        assert_clear_refusal(rig.log.lines[-1], "command rejected: ", field)
        assert len(rig.log.lines) == lines + 1
        _count("simulator (callback)", cat)
    rig.assert_unchanged(snap)
    rig.apply(rig.random_command())


BIG_EXAMPLES = max(1, TOTAL // 2000)  # per kind of big message and node


@pytest.mark.parametrize("how", BIG_KINDS)
@fuzz(BIG_EXAMPLES)
@given(mb=st.floats(1.0, 6.0))
def test_simulator_refuses_messages_of_several_megabytes(sim_rig, how, mb):
    rig = sim_rig
    field, text = big_message("command", rig.base(), how, mb)
    snap = rig.snapshot()
    _send_all(rig, rig.sim, [(f"big-{how}", field, text)], lambda t: rig.pub.publish(rig.String(data=t)),
              lambda: rig.sim.rejected, "command rejected: ", "simulator (big)")
    rig.assert_unchanged(snap)
    rig.apply(rig.random_command())


def test_simulator_logs_the_reason_on_its_logger(sim_rig, capfd):
    """The tap passes every line on: the node's own log output carries the reason."""
    rig = sim_rig
    before = rig.sim.rejected
    rig.pub.publish(rig.String(data='{"schema": "mfd/command@7"}'))
    assert rig.ros.spin_until(lambda: rig.sim.rejected == before + 1, SPIN_S)
    err = capfd.readouterr().err
    assert "[simulator]: command rejected: schema: unsupported version '7' of mfd/command" in err


def test_a_flood_of_future_commands_does_not_evict_the_one_in_force(sim_rig):
    """Valid commands for far-future steps are kept only as far as room allows; the command in force stays."""
    rig = sim_rig
    k = rig.sim.session.step
    held = rig.sim.session.commands.command_for(k)
    accepted = rig.sim.session.commands
    for i in range(40):
        rig.sim._on_command(rig.String(data=rig.command(rig.random_command(), k + 1000 + i, until=k + 2000)))
    assert rig.sim.session.commands.command_for(k) is held
    assert len(accepted.held) <= 16
    # a command for the next step is still taken: the far-future ones give way to it
    rig.apply(rig.random_command())


# -- the coordinator ----------------------------------------------------------------------------
class CoordRig:
    """The coordinator with a vandal feeding it, and a ROS-free closed loop giving the answers it must send."""

    def __init__(self, net, net_path):
        from std_msgs.msg import String

        self.String = String
        self.net, self.dims = net, dims_of(net)
        self.sc = net.scenario()
        self.ros = RosHarness()
        self.coord = self.ros.add(CoordinatorNode(context=self.ros.context, network_config=str(net_path), horizon=H))
        self.log = tap(self.coord)
        vandal = self.ros.node("vandal")
        self.pubs = {t: vandal.create_publisher(String, t, qos_profile(t)) for t in (STATE_TOPIC, FORECAST_TOPIC)}
        self.commands = []
        vandal.create_subscription(String, COMMAND_TOPIC, lambda m: self.commands.append(m.data),
                                   qos_profile(COMMAND_TOPIC))
        assert self.ros.spin_until(lambda: all(p.get_subscription_count() == 1 for p in self.pubs.values()), SPIN_S)
        self.plant = Plant(net, self.sc)
        self.ref = Coordinator(net, ProblemSettings(horizon=H))
        self.answer()

    def texts(self):
        k = self.plant.state.step
        forecast = forecast_text(k, demand_series(self.net, self.sc, k, H), self.dims)
        return state_text(self.net, self.plant.state, self.dims), forecast

    def answer(self):
        """A valid forecast and state: the command sent is the reference coordinator's, exactly; the plant steps."""
        state, forecast = self.texts()
        k = self.plant.state.step
        n = len(self.commands)
        self.pubs[FORECAST_TOPIC].publish(self.String(data=forecast))
        self.pubs[STATE_TOPIC].publish(self.String(data=state))
        assert self.ros.spin_until(lambda: len(self.commands) > n, 30.0), f"no answer to state {k}"
        got = decode_command(self.commands[-1], self.dims)
        want = self.ref.step(self.plant.state, demand_series(self.net, self.sc, k, H)).command
        assert got.valid_from_step == k and got.status == "optimal"
        for name in ("admission", "route", "charge", "exit", "queue_release"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        self.plant.step(want)

    def snapshot(self):
        s = self.coord.service
        return (s._last, id(s.coord), id(s.coord.plan), [(a, id(b)) for a, b in s._forecasts], s.answered, s._pending,
                len(self.commands))

    def close(self):
        self.ros.close()


@pytest.fixture(scope="module")
def coord_rig(net, net_path):
    rig = CoordRig(net, net_path)
    yield rig
    rig.close()


def _coord_messages(rig, data, size):
    state, forecast = (json.loads(t) for t in rig.texts())
    k = rig.plant.state.step
    kinds = data.draw(st.lists(st.sampled_from([STATE_TOPIC, FORECAST_TOPIC]), min_size=size, max_size=size))
    out = []
    for topic in kinds:
        kind, base = ("state", state) if topic == STATE_TOPIC else ("forecast", forecast)
        out.append((topic, kind, data.draw(hostile(kind, base, k, rig.dims.network))))
    return out


@fuzz(_budget("coord-topic", BATCH))
@given(data=st.data())
def test_coordinator_refuses_hostile_states_and_forecasts_over_dds(coord_rig, data):
    rig = coord_rig
    msgs = _coord_messages(rig, data, BATCH)
    snap = rig.snapshot()
    for topic, kind, (cat, field, text) in msgs:
        before, lines = rig.coord.rejected, len(rig.log.lines)
        rig.pubs[topic].publish(rig.String(data=text))
        delivered = rig.ros.spin_until(lambda before=before: rig.coord.rejected == before + 1, SPIN_S)
        assert delivered, (kind, cat, field, text[:300])
        new = rig.log.lines[lines:]
        assert len(new) == 1, new
        assert_clear_refusal(new[0], f"{kind} rejected: ", field)
        _count("coordinator", f"{kind}:{cat}")
    rig.ros.spin_for(0.05)  # nothing is answered for garbage
    assert rig.snapshot() == snap
    rig.answer()


@fuzz(_budget("coord-direct", DIRECT_BATCH))
@given(data=st.data())
def test_coordinator_callbacks_refuse_hostile_states_and_forecasts(coord_rig, data):
    rig = coord_rig
    msgs = _coord_messages(rig, data, DIRECT_BATCH)
    snap = rig.snapshot()
    for topic, kind, (cat, field, text) in msgs:
        before = rig.coord.rejected
        (rig.coord._on_state if topic == STATE_TOPIC else rig.coord._on_forecast)(rig.String(data=text))
        assert rig.coord.rejected == before + 1, (kind, cat, field, text[:300])
        assert_clear_refusal(rig.log.lines[-1], f"{kind} rejected: ", field)
        _count("coordinator (callback)", f"{kind}:{cat}")
    assert rig.snapshot() == snap
    rig.answer()


@pytest.mark.parametrize("how", BIG_KINDS)
@fuzz(BIG_EXAMPLES)
@given(mb=st.floats(1.0, 6.0), topic=st.sampled_from([STATE_TOPIC, FORECAST_TOPIC]))
def test_coordinator_refuses_messages_of_several_megabytes(coord_rig, how, mb, topic):
    rig = coord_rig
    state, forecast = (json.loads(t) for t in rig.texts())
    kind, base = ("state", state) if topic == STATE_TOPIC else ("forecast", forecast)
    field, text = big_message(kind, base, how, mb)
    snap = rig.snapshot()
    before = rig.coord.rejected
    rig.pubs[topic].publish(rig.String(data=text))
    assert rig.ros.spin_until(lambda: rig.coord.rejected == before + 1, SPIN_S), (how, kind)
    assert_clear_refusal(rig.log.lines[-1], f"{kind} rejected: ", field)
    _count("coordinator (big)", f"{kind}:big-{how}")
    assert rig.snapshot() == snap
    rig.answer()


def test_the_fuzz_reached_its_size():
    """Every part that ran in this process reached its size (the counts are what docs/robustness.md reports).

    The counts live in this process: under pytest-xdist the parts may run in
    other workers, so each part is checked where it ran, and the totals only
    where all of them ran.
    """
    parts = {"simulator": ("sim-topic", BATCH), "simulator (callback)": ("sim-direct", DIRECT_BATCH),
             "coordinator": ("coord-topic", BATCH), "coordinator (callback)": ("coord-direct", DIRECT_BATCH)}
    ran = {node: sum(COUNTS[node].values()) for node in parts if node in COUNTS}
    if not ran:
        pytest.skip("no fuzz part ran in this worker")
    for node, sent in ran.items():
        part, batch = parts[node]
        assert sent >= 0.9 * _budget(part, batch) * batch, (node, sent)
    if len(ran) < len(parts):
        return
    total = sum(sum(c.values()) for c in COUNTS.values())
    assert total >= 0.9 * TOTAL, (total, TOTAL)
    cats = Counter()
    for c in COUNTS.values():
        for k, v in c.items():
            cats[k.split(":")[-1]] += v
    categories = ("json", "schema", "missing", "extra", "type", "value", "shape", "ids", "int", "past", "window",
                  "semantic")
    for cat in categories:
        assert cats[cat] > 0, cat
    assert any(k.startswith("big-") for k in cats)
