"""TurtleBot 4 through zenoh-bridge-ros2dds: ROS 2 ``cmd_vel`` as CDR on a Zenoh key, no ROS here.

The bridge maps a ROS topic to a Zenoh key by dropping its leading ``/`` and prefixing its own
namespace (``-n /robot1``: the robot's ``/cmd_vel`` is ``robot1/cmd_vel``; a robot namespaced
itself, ``/robot1/cmd_vel``, is ``robot1/cmd_vel`` without ``-n``), and forwards raw CDR without
checking the type, so ``message`` must match the robot's ROS distribution: ``Twist`` on Humble,
``TwistStamped`` on Jazzy (TurtleBot 4 image 2.x). Messages are made by
``rosbags`` (Twist: 52 bytes, TwistStamped with an empty frame_id: 68 bytes).

The motions are velocity setpoints streamed at ``rate_hz`` (the Create 3 stops by itself when
``cmd_vel`` goes quiet): ``forward``/``backward``, and ``turn_left``/``turn_right``, a rotation
in place at ``angular_speed`` (within the robot's 1.9 rad/s); ``stop`` (zero twist) is the safe
action, sent first after every (re)connect.

``dock`` and ``undock`` (ONCE, never mapped by default) are the Create 3's ROS 2 actions
(``irobot_create_msgs/action/Dock``, ``Undock``), reached without ROS: the bridge serves a ROS
action as Zenoh queryables ``<key>/_action/send_goal``, ``.../get_result`` and
``.../cancel_goal`` (zenoh-plugin-ros2dds' ``route_action_srv.rs``; the bridge must see the
robot's action server), each taking the request's CDR (with its encapsulation header) as the
query's payload and answering the response's. The backend stops the robot, sends the goal,
then waits up to ``dock_timeout_s`` for the result; the robot drives itself meanwhile. A goal
that was accepted and then does not succeed (no result in time: zenoh answers the query with a
``Timeout`` error reply; an error reply; an unreadable result; the daemon stopping) is cancelled
by its goal id (``action_msgs/srv/CancelGoal``, stamp 0: that goal whenever it was accepted, on
``<key>/_action/cancel_goal``), and the cancel is logged (``turtlebot4_goal_cancelled``), so the
robot never goes on docking while the runner streams ``cmd_vel`` again.

Replies are CDR with the 4-byte encapsulation header passed through by the bridge as the server
wrote it. Like the bridge (``is_cdr_little_endian`` in ``dds_utils.rs``), a reply is judged by
its endianness bit alone (``header[1] & 1``): the options bytes may carry XTypes 1.3's padding
count, and a big-endian server's reply is read big-endian.
"""

from __future__ import annotations

import asyncio
import struct
import time
import uuid
from collections.abc import Callable
from functools import cache
from typing import Any, ClassVar, Literal

import structlog
from pydantic import Field, field_validator, model_validator

from uwbposed.robots.base import ActionKind, Robot, RobotError
from uwbposed.types import Posture
from uwbposed.zenoh_session import ZenohLink, ZenohRobotConfig, check_key

# The robot's limits (Create 3: 0.31 m/s with its safety on, 0.46 m/s with it overridden).
MAX_LINEAR_M_S = 0.46
MAX_ANGULAR_RAD_S = 1.9
CANCEL_TIMEOUT_S = 0.3  # a goal's cancel, on the way out (inside the daemon's shutdown budget)

log = structlog.get_logger("uwbposed.turtlebot4")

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
    dock_action: str = Field("dock", description="the dock action's name under namespace (ROS /dock)")
    undock_action: str = Field("undock", description="the undock action's name under namespace (ROS /undock)")
    goal_timeout_s: float = Field(3.0, gt=0.0, le=60.0, description="wait this long for the robot to accept a goal (s)")
    dock_timeout_s: float = Field(60.0, gt=0.0, le=600.0, description="wait this long for a dock or undock to end (s)")
    # The runner bounds every perform() by command_timeout_s: it must outlast a dock.
    command_timeout_s: float = Field(70.0, gt=0.0, le=720.0, description="the runner's bound on one command (s)")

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

    @field_validator("dock_action", "undock_action")
    @classmethod
    def _action_name(cls, v: str) -> str:
        return check_key(v, "action")

    @model_validator(mode="after")
    def _timeouts_fit(self) -> TurtleBot4Config:
        if self.command_timeout_s <= self.goal_timeout_s + self.dock_timeout_s:
            raise ValueError(f"command_timeout_s ({self.command_timeout_s:g}) must exceed goal_timeout_s + "
                             f"dock_timeout_s ({self.goal_timeout_s + self.dock_timeout_s:g} s): the runner "
                             "would cut a dock short")
        return self

    @property
    def key(self) -> str:
        return self.under_namespace(self.topic)

    def under_namespace(self, name: str) -> str:
        return f"{self.namespace}/{name}" if self.namespace else name


# A ROS 2 action over the bridge (our requests CDR little-endian; the structs of action_msgs and
# of Dock, whose goal is empty: rosidl gives an empty struct one uint8 placeholder).
CDR_LE = b"\x00\x01\x00\x00"
GOAL_SUCCEEDED = 4  # action_msgs/msg/GoalStatus
GOAL_STATUS = {1: "accepted", 2: "executing", 3: "canceling", 4: "succeeded", 5: "canceled", 6: "aborted"}
# action_msgs/srv/CancelGoal_Response.return_code
CANCEL_RETURN = {0: "canceling", 1: "rejected", 2: "unknown goal id", 3: "goal already terminated"}


def send_goal_request(goal_id: bytes) -> bytes:
    """``<Action>_SendGoal_Request``: the goal's UUID (16 bytes), then the empty goal."""
    return CDR_LE + goal_id + b"\x00"


def get_result_request(goal_id: bytes) -> bytes:
    """``<Action>_GetResult_Request``: the goal's UUID."""
    return CDR_LE + goal_id


def cancel_goal_request(goal_id: bytes) -> bytes:
    """``action_msgs/srv/CancelGoal_Request``: GoalInfo(goal_id, stamp 0: that goal, whenever)."""
    return CDR_LE + goal_id + struct.pack("<iI", 0, 0)


def cdr_order(reply: bytes) -> str | None:
    """The byte order of a CDR reply (``<`` or ``>``) by its encapsulation header's endianness
    bit, whatever its options bytes hold; None if it is shorter than a header and one byte."""
    if len(reply) < 5:
        return None
    return "<" if reply[1] & 1 else ">"


def goal_accepted(reply: bytes) -> bool:
    """``<Action>_SendGoal_Response``: ``bool accepted`` first (then the stamp)."""
    return cdr_order(reply) is not None and reply[4] == 1


def goal_status(reply: bytes) -> int | None:
    """``<Action>_GetResult_Response``: ``int8 status`` first (then the result); None if unreadable."""
    order = cdr_order(reply)
    return struct.unpack_from(f"{order}b", reply, 4)[0] if order is not None else None


def cancel_return_code(reply: bytes) -> int | None:
    """``action_msgs/srv/CancelGoal_Response``: ``int8 return_code`` first; None if unreadable."""
    order = cdr_order(reply)
    return struct.unpack_from(f"{order}b", reply, 4)[0] if order is not None else None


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
    ACTIONS: ClassVar[dict[str, ActionKind]] = {**{name: ActionKind.STREAM for name in MOTIONS},
                                                "dock": ActionKind.ONCE, "undock": ActionKind.ONCE}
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
        await self.link.open([self.key], matched=[self.key])
        # The robot may have been left moving by a lost link: zero velocity before anything else,
        # once the bridge's subscriber is known (a put before that is dropped at our end).
        self._send("stop")

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        if action in MOTIONS:
            self._send(action)
        elif action in ("dock", "undock"):
            self._send("stop")
            await self._run_action(action, getattr(self.config, f"{action}_action"))
        else:
            raise RobotError(f"unknown turtlebot4 action {action!r}")

    async def _run_action(self, action: str, name: str) -> None:
        """Send the goal of the robot's ROS action ``name``, then wait for its end (see above)."""
        c = self.config
        base = c.under_namespace(name) + "/_action"
        goal_id = uuid.uuid4().bytes
        self.emit(f"{base}/send_goal")
        replies = await self.link.query(f"{base}/send_goal", send_goal_request(goal_id), c.goal_timeout_s)
        if not replies:
            raise RobotError(f"{action}: no action server answered on {base}/send_goal (is the robot's "
                             f"/{name} action up, and seen by zenoh-bridge-ros2dds?)")
        if not goal_accepted(replies[0]):
            raise RobotError(f"{action}: the robot refused the goal")
        errors: list[str] = []
        try:
            replies = await self.link.query(f"{base}/get_result", get_result_request(goal_id), c.dock_timeout_s,
                                            errors=errors)
        except asyncio.CancelledError:
            # The daemon stops: the robot must not go on alone (within the shutdown budget).
            await self._cancel_goal(base, goal_id, "the daemon stops", CANCEL_TIMEOUT_S)
            raise
        except Exception as e:
            await self._cancel_goal(base, goal_id, f"get_result failed: {e}", c.goal_timeout_s)
            raise
        status = goal_status(replies[0]) if replies else None
        if status == GOAL_SUCCEEDED:
            return
        if status is None:
            why = f"no result within {c.dock_timeout_s:g} s" if not replies else "an unreadable result"
            if errors:
                why += f" ({'; '.join(errors)})"
        else:
            why = GOAL_STATUS.get(status, f"status {status}")
        if status not in (5, 6):  # canceled or aborted: over already, nothing to cancel
            await self._cancel_goal(base, goal_id, why, c.goal_timeout_s)
        raise RobotError(f"{action}: {why}")

    async def _cancel_goal(self, base: str, goal_id: bytes, why: str, timeout_s: float) -> None:
        """Ask the action server to cancel the goal ``goal_id``; log it (and its answer). Never raises
        but for the task's own cancellation."""
        self.emit(f"{base}/cancel_goal")
        answer: str = "no answer"
        try:
            async with asyncio.timeout(timeout_s + 0.5):
                replies = await self.link.query(f"{base}/cancel_goal", cancel_goal_request(goal_id), timeout_s)
            code = cancel_return_code(replies[0]) if replies else None
            if code is not None:
                answer = CANCEL_RETURN.get(code, f"return code {code}")
        except TimeoutError:
            pass
        except Exception as e:  # noqa: BLE001 - the cancel is the last resort: it is logged, whatever fails
            answer = f"not sent: {e}"
        log.warning("turtlebot4_goal_cancelled", robot=self.config.name, action=base, goal_id=goal_id.hex(),
                    why=why, answer=answer)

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
