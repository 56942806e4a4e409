"""Plumbing every node of the suite shares: parameter tables, --help, spin and clean exit.

A node lists its parameters once as `Param` rows; the same table declares
them on the node, checks their types and prints ``--help`` (which must work
without starting ROS, so `colcon build` users and CI can ask an executable
what it takes).  ROS is imported only inside the functions that need it.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Callable, Sequence


@dataclass(frozen=True)
class Param:
    """One ROS parameter: its name, default (which fixes its type) and meaning."""

    name: str
    default: Any
    description: str
    choices: tuple = ()
    minimum: float | None = None  # numbers: the smallest allowed value
    above: bool = False  # the value must be strictly above `minimum` (a period, a rate)


class ParamError(ValueError):
    """A parameter value the node cannot use; the message names the parameter."""


def log_at(logger, level: str, text: str) -> None:
    """Log `text` at `level` (debug / info / warning / error; anything else: info).

    One call site per severity: rclpy remembers each call site's severity and
    raises when the same line logs at another ("Logger severity cannot be
    changed between calls"), so ``getattr(logger, level)(text)`` would end a
    node at its second severity.
    """
    if level == "debug":
        logger.debug(text)
    elif level == "warning":
        logger.warning(text)
    elif level == "error":
        logger.error(text)
    else:
        logger.info(text)


def _type_name(value) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, list):
        return "string list"
    return {int: "int", float: "float", str: "string"}[type(value)]


def coerce(param: Param, value):
    """`value` as the type of `param.default`; an int is accepted for a float.

    Parameters are declared with dynamic typing so that ``-p horizon_s:=60``
    (an int) does not fail with rclpy's terse type error for a float
    parameter; the check here names the parameter and the expected type.
    """
    want = type(param.default)
    if want is float and type(value) is int:
        value = float(value)
    if want is list:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        value = list(value) if ok else value
    else:
        ok = type(value) is want
    if not ok:
        raise ParamError(f"parameter {param.name!r}: expected {_type_name(param.default)}, got {value!r}")
    if param.choices and value not in param.choices:
        raise ParamError(f"parameter {param.name!r}: {value!r} is not one of {', '.join(map(str, param.choices))}")
    if param.minimum is not None:
        # written as "not ok" so that NaN, which compares false with anything, is refused
        ok = value > param.minimum if param.above else value >= param.minimum
        if not ok:
            bound = f"> {param.minimum:g}" if param.above else f">= {param.minimum:g}"
            raise ParamError(f"parameter {param.name!r}: must be {bound}, got {value!r}")
    return value


def declare_params(node, params: Sequence[Param]) -> SimpleNamespace:
    """Declare `params` on an rclpy node; return their (checked) values as attributes."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for p in params:
        desc = ParameterDescriptor(description=p.description, dynamic_typing=True)
        # an empty list has no ROS type: declare string lists by their type
        default = p.default
        if isinstance(default, list) and not default:
            from rclpy.parameter import Parameter

            default = Parameter.Type.STRING_ARRAY
        node.declare_parameter(p.name, default, desc)
        value = node.get_parameter(p.name).value
        values[p.name] = coerce(p, [] if value is None and isinstance(p.default, list) else value)
    return SimpleNamespace(**values)


def overrides(params: Sequence[Param], values: dict) -> list:
    """rclpy `Parameter` overrides from a dict (for in-process nodes in tests and tools)."""
    from rclpy.parameter import Parameter

    known = {p.name for p in params}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ParamError(f"unknown parameter {unknown[0]!r} (known: {', '.join(sorted(known))})")
    return [Parameter(k, value=v) for k, v in values.items()]


def help_text(prog: str, description: str, params: Sequence[Param]) -> str:
    lines = [
        f"usage: {prog} [--help] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r __node:=NAME]]",
        "",
        description,
        "",
        "parameters:",
    ]
    for p in params:
        choices = f", one of {'/'.join(map(str, p.choices))}" if p.choices else ""
        if p.minimum is not None:
            choices += f", {'>' if p.above else '>='} {p.minimum:g}"
        lines.append(f"  {p.name} ({_type_name(p.default)}, default {p.default!r}{choices})")
        lines.append(f"      {p.description}")
    return "\n".join(lines)


def _wants_help(argv: Sequence[str]) -> bool:
    user = list(argv[1:])
    if "--ros-args" in user:
        user = user[: user.index("--ros-args")]
    return "-h" in user or "--help" in user


def _rcl_reason(err: Exception) -> str:
    """rcl's error text without its prefix and C source locations."""
    text = str(err).removeprefix("failed to initialize rcl: ")
    return re.sub(r", at [^,]*:\d+", "", text).strip()


def init_ros(argv: Sequence[str]) -> str | None:
    """`rclpy.init(args=argv)`; if rcl refuses to start, return its reason instead of raising.

    That is a malformed ``--ros-args`` (a ``-p`` rule, a ``--params-file``)
    or a security set-up that cannot be met (``ROS_SECURITY_STRATEGY=Enforce``
    without the enclave's keys).  rcl also logs the failure on stderr itself;
    that output is held back while rcl starts (and replayed if it starts), so
    the caller's line is the only one.
    """
    import tempfile

    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _impl

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            rclpy.init(args=list(argv))
            failure = None
        except _impl.RCLError as err:
            failure = _rcl_reason(err)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        if failure is None:
            held.seek(0)
            data = held.read()
            if data:
                os.write(2, data)
    return failure


def run_node(
    make_node: Callable[[], Any],
    prog: str,
    description: str,
    params: Sequence[Param],
    argv: Sequence[str] | None = None,
) -> int:
    """Entry point body of a node executable; returns the exit code.

    Spins until the node reports ``finished`` (the simulator at the end of a
    run), the context is shut down (SIGINT/SIGTERM: rclpy's handlers), or
    Ctrl-C.  The node's ``close()`` always runs, so the recorder's bag is
    finalised however the process is stopped.  Bad parameters or a bad network
    file end the process with code 2 and one line on stderr, not a traceback.
    """
    argv = list(sys.argv if argv is None else argv)
    if _wants_help(argv):
        print(help_text(prog, description, params))
        return 0
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    failure = init_ros(argv)
    if failure is not None:
        print(f"{prog}: cannot start ROS: {failure}", file=sys.stderr)
        return 2
    node = None
    code = 0
    try:
        node = make_node()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not getattr(node, "finished", False):
            executor.spin_once(timeout_sec=0.1)
        code = getattr(node, "exit_code", 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        code = getattr(node, "exit_code", 0) if node is not None else 0
    except (ValueError, ParameterException) as err:  # ParamError, ConfigError, rclpy type errors
        print(f"{prog}: {' '.join(str(err).split())}", file=sys.stderr)  # one line, whatever the text
        code = 2
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
                code = code or getattr(node, "exit_code", 0)  # close() may find a fault (an incomplete bag)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
