"""TurtleBot 4 through zenoh-bridge-ros2dds: ROS 2 ``cmd_vel`` as CDR on a Zenoh key, no ROS here.

The bridge maps a ROS topic to a Zenoh key by dropping its leading ``/`` and prefixing its own
namespace (``-n /robot1``: the robot's ``/cmd_vel`` is ``robot1/cmd_vel``; a robot namespaced
itself, ``/robot1/cmd_vel``, is ``robot1/cmd_vel`` without ``-n``), and forwards raw CDR without
checking the type, so ``message`` must match the robot's ROS distribution: ``Twist`` on Humble,
``TwistStamped`` on Jazzy (TurtleBot 4 image 2.x). Messages are made by
``rosbags`` (Twist: 52 bytes, TwistStamped with an empty frame_id: 68 bytes).

Every action is a velocity setpoint streamed at ``rate_hz`` (the Create 3 stops by itself when
``cmd_vel`` goes quiet), and ``stop`` (zero twist) is the safe action, sent first after every
(re)connect.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import cache
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from uwbposed.robots.base import ActionKind, Robot
from uwbposed.types import Posture
from uwbposed.zenoh_session import ZenohLink, ZenohRobotConfig, check_key

# The robot's limits (Create 3: 0.31 m/s with its safety on, 0.46 m/s with it overridden).
MAX_LINEAR_M_S = 0.46
MAX_ANGULAR_RAD_S = 1.9

# action -> (sign of linear.x, sign of angular.z); ROS: +x ahead, +z turns left (counter-clockwise).
MOTIONS: dict[str, tuple[int, int]] = {
    "stop": (0, 0),
    "forward": (1, 0),
    "backward": (-1, 0),
    "turn_left": (0, 1),
    "turn_right": (0, -1),
}


class TurtleBot4Config(ZenohRobotConfig):
    type: Literal["turtlebot4"] = "turtlebot4"
    namespace: str = Field("", description="the key's prefix: the bridge's -n, then the robot's own ROS namespace "
                           "(e.g. robot1 -> key robot1/cmd_vel)")
    topic: str = Field("cmd_vel", description="e.g. cmd_vel_unstamped to send Twist to a Jazzy robot")
    message: Literal["Twist", "TwistStamped"] = Field("Twist", description="Twist (Humble) or TwistStamped (Jazzy)")
    frame_id: str = Field("", description="header.frame_id of TwistStamped")
    linear_speed: float = Field(0.2, gt=0.0, description=f"forward/backward speed (m/s, at most {MAX_LINEAR_M_S})")
    angular_speed: float = Field(0.5, gt=0.0, description=f"turn rate (rad/s, at most {MAX_ANGULAR_RAD_S})")

    @field_validator("linear_speed")
    @classmethod
    def _linear_limit(cls, v: float) -> float:
        if v > MAX_LINEAR_M_S:
            raise ValueError(f"linear_speed {v} m/s is above the TurtleBot 4's limit of {MAX_LINEAR_M_S} m/s "
                             "(0.31 m/s with the Create 3 safety on)")
        return v

    @field_validator("angular_speed")
    @classmethod
    def _angular_limit(cls, v: float) -> float:
        if v > MAX_ANGULAR_RAD_S:
            raise ValueError(f"angular_speed {v} rad/s is above the TurtleBot 4's limit of {MAX_ANGULAR_RAD_S} rad/s")
        return v

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str) -> str:
        return check_key(v, "namespace") if v else v

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        return check_key(v, "topic")

    @property
    def key(self) -> str:
        return f"{self.namespace}/{self.topic}" if self.namespace else self.topic


@cache
def _types() -> Any:
    from rosbags.typesys import Stores, get_typestore

    # Twist and TwistStamped are the same on Humble and Jazzy; only which one cmd_vel takes differs.
    return get_typestore(Stores.ROS2_HUMBLE)


def twist_cdr(message: str, linear_x: float, angular_z: float, frame_id: str = "",
              stamp_ns: int | None = None) -> bytes:
    """The CDR bytes (with the encapsulation header) of a Twist or TwistStamped."""
    ts = _types()
    vec = ts.types["geometry_msgs/msg/Vector3"]
    twist = ts.types["geometry_msgs/msg/Twist"](linear=vec(x=linear_x, y=0.0, z=0.0),
                                                 angular=vec(x=0.0, y=0.0, z=angular_z))
    if message == "Twist":
        return bytes(ts.serialize_cdr(twist, "geometry_msgs/msg/Twist"))
    ns = time.time_ns() if stamp_ns is None else stamp_ns
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    header = ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
    msg = ts.types["geometry_msgs/msg/TwistStamped"](header=header, twist=twist)
    return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))


def decode_twist(message: str, payload: bytes) -> Any:
    """The rosbags message of ``payload`` (for tests and tools)."""
    return _types().deserialize_cdr(payload, f"geometry_msgs/msg/{message}")


class TurtleBot4Robot(Robot):
    Config = TurtleBot4Config
    config: TurtleBot4Config
    ACTIONS: ClassVar[dict[str, ActionKind]] = {name: ActionKind.STREAM for name in MOTIONS}
    # The paper's ground robot: drive and turn; standby stops; other postures are not its business
    # (the runner sends the safe action for a posture the mapping does not name).
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {
        "standby": "stop",
        "forward": "forward",
        "backward": "backward",
        "left": "turn_left",
        "right": "turn_right",
    }
    SAFE_ACTION = "stop"
    LAND_ACTION = None
    REAL_RATE = True

    def __init__(self, config: TurtleBot4Config, emit: Callable[[str], None]) -> None:
        super().__init__(config, emit)
        self.link = ZenohLink(config, config.name)
        self.key = config.key
        self.sent = 0

    def velocity(self, action: str) -> tuple[float, float]:
        lin, ang = MOTIONS[action]
        return lin * self.config.linear_speed, ang * self.config.angular_speed

    async def connect(self) -> None:
        await self.link.open([self.key])
        # The robot may have been left moving by a lost link: zero velocity before anything else.
        self._send("stop")

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        self._send(action)

    def _send(self, action: str) -> None:
        lin, ang = self.velocity(action)
        self.link.put(self.key, twist_cdr(self.config.message, lin, ang, self.config.frame_id))
        self.sent += 1
        self.emit(f"{self.key} linear.x={lin:.2f} angular.z={ang:.2f}")

    async def close(self) -> None:
        await self.link.close()

    def status(self) -> dict[str, Any]:
        return {"key": self.key, "message": self.config.message, "sent": self.sent,
                "peers": self.link.peers(), "subscribed": self.link.matching(self.key)}
