"""Versioned JSON messages, topic names and QoS of the MFD coordinator suite.

Encoding and decoding need only numpy; ROS is imported lazily by
`topics.qos_profile`, `topics.to_ros` and `topics.from_ros`.
"""

from types import ModuleType as _ModuleType

from .codec import MAX_ABS, MAX_MESSAGE_BYTES, MAX_OBJECTIVE, MAX_TEXT, MessageError
from .dims import Dims
from .schemas import (
    COMMAND,
    COORDINATOR_CONFIG,
    FORECAST,
    LEASE,
    MESSAGE_TYPES,
    METRICS,
    STATE,
    CommandMsg,
    CoordinatorConfigMsg,
    ForecastMsg,
    LeaseMsg,
    MetricsMsg,
    StateMsg,
    decode,
    decode_command,
    decode_coordinator_config,
    decode_forecast,
    decode_lease,
    decode_metrics,
    decode_state,
    encode,
    encode_command,
    encode_coordinator_config,
    encode_forecast,
    encode_lease,
    encode_metrics,
    encode_state,
)
from .topics import (
    COMMAND_TOPIC,
    COORDINATOR_CONFIG_TOPIC,
    FORECAST_TOPIC,
    LEASE_TOPIC,
    METRICS_TOPIC,
    RECORDED_TOPICS,
    STATE_TOPIC,
    TOPIC_QOS,
    TOPIC_SCHEMAS,
    QosSpec,
    command_gate,
    from_ros,
    qos_profile,
    start_gate,
    to_ros,
)

__all__ = [n for n, v in dict(globals()).items() if not n.startswith("_") and not isinstance(v, _ModuleType)]
