"""The MAVLink mission protocol of one simulated PX4 vehicle: upload, download, clear, set current (MISSION_INT).

It follows PX4's mission manager (src/modules/mavlink/mavlink_mission.cpp) and the protocol's
description: an upload is MISSION_COUNT -> MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT(seq) ... ->
MISSION_ACK, the vehicle asking for each item and asking again (every 0.25 s, for 5 s) when one does
not come; a download is MISSION_REQUEST_LIST -> MISSION_COUNT -> the ground station's requests. The
legacy float messages (MISSION_REQUEST, MISSION_ITEM) are answered in kind. Only the MISSION type is
stored: fence and rally uploads are refused (the limits file is this vehicle's fence). Flying the
mission is sim_hil/navigator.py's job.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

MAX_ITEMS = 500  # PX4's dataman holds more; a mission of more waypoints than this does not fit the arena anyway
RETRY_S = 0.25  # PX4: MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TRANSFER_TIMEOUT_S = 5.0  # PX4: MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT

# Navigation commands the navigator flies, and the frames their positions may be given in.
NAV_POSITION_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LAND,
                         mavlink.MAV_CMD_NAV_TAKEOFF)  # fmt: skip
NAV_OTHER_COMMANDS = (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_DELAY)
GLOBAL_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
)  # fmt: skip
AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
# Commands that are not navigation (camera, gimbal, speed, ...): accepted, and done the moment they are reached.
# DO_CHANGE_SPEED changes the mission's speed; the others have nothing to act on in a point-mass world.
_NAV_RANGE = range(16, 96)


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT as stored: x, y are latitude and longitude in 1e-7 degrees in the global frames."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @property
    def is_navigation(self) -> bool:
        return self.command in NAV_POSITION_COMMANDS or self.command in NAV_OTHER_COMMANDS


def check_item(item: MissionItem) -> tuple[int, str] | None:
    """(MAV_MISSION_RESULT, reason) if PX4 would refuse the item, None if it flies it."""
    if item.command in NAV_POSITION_COMMANDS:
        if item.frame not in GLOBAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME, f"item {item.seq}: frame {item.frame} is not a global frame"
        return None
    if item.command in NAV_OTHER_COMMANDS:
        return None
    if item.command in _NAV_RANGE:
        return mavlink.MAV_MISSION_UNSUPPORTED, f"item {item.seq}: navigation command {item.command} is not simulated"
    return None  # a DO_ / camera / gimbal command: done on reaching it


class MissionServer:
    """The vehicle's side of the mission protocol. `send(message)` sends a MAVLink message to the peer;
    `on_new_mission()` runs when an upload or a clear replaced the mission."""

    def __init__(self, mav, system_id: int, send: Callable, say: Callable[[int, str], None],
                 on_new_mission: Callable[[], None]) -> None:  # fmt: skip
        self.mav = mav
        self.system_id = system_id
        self.send = send
        self.say = say  # STATUSTEXT (severity, text)
        self.on_new_mission = on_new_mission
        self.items: list[MissionItem] = []
        self._upload: dict | None = None  # an upload under way: partner, count, items so far, when last asked / progressed

    # -- receiving ---------------------------------------------------------------------------------------
    def handle(self, msg, sender: tuple[int, int], now_s: float) -> bool:
        """Handle a mission-protocol message for this vehicle; False if `msg` is not one."""
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            self._on_count(msg, sender, now_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(msg, sender, now_s, integer=kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_REQUEST_LIST":
            count = len(self.items) if msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
            self.send(self.mav.mission_count_encode(sender[0], sender[1], count, msg.mission_type))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_request(msg, sender, integer=kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_CLEAR_ALL":
            if msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
                self._replace([])
            self.send(self.mav.mission_ack_encode(sender[0], sender[1], mavlink.MAV_MISSION_ACCEPTED, msg.mission_type))
        elif kind == "MISSION_ACK":
            pass  # the end of a download
        else:
            return False
        return True

    def _ack(self, sender, result: int, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> None:
        self.send(self.mav.mission_ack_encode(sender[0], sender[1], result, mission_type))

    def _on_count(self, msg, sender, now_s: float) -> None:
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self.say(mavlink.MAV_SEVERITY_WARNING, "Fence and rally uploads are not simulated: the limits file is the fence")
            self._ack(sender, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if msg.count == 0:  # an empty upload clears the mission, as PX4 does
            self._upload = None
            self._replace([])
            self._ack(sender, mavlink.MAV_MISSION_ACCEPTED)
            return
        if msg.count > MAX_ITEMS:
            self.say(mavlink.MAV_SEVERITY_WARNING, f"Mission of {msg.count} items refused: at most {MAX_ITEMS}")
            self._ack(sender, mavlink.MAV_MISSION_NO_SPACE)
            return
        self._upload = {"partner": sender, "count": msg.count, "items": [], "requested_s": now_s, "progress_s": now_s,
                        "integer": True}  # fmt: skip
        self._request_next(now_s)

    def _request_next(self, now_s: float) -> None:
        up = self._upload
        seq = len(up["items"])
        encode = self.mav.mission_request_int_encode if up["integer"] else self.mav.mission_request_encode
        self.send(encode(up["partner"][0], up["partner"][1], seq, mavlink.MAV_MISSION_TYPE_MISSION))
        up["requested_s"] = now_s

    def _on_item(self, msg, sender, now_s: float, integer: bool) -> None:
        up = self._upload
        if up is None or sender != up["partner"] or msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        up["integer"] = integer
        if msg.seq != len(up["items"]):  # a repeat or one ahead: ask again for the one we need
            self._request_next(now_s)
            return
        if integer:
            x, y = int(msg.x), int(msg.y)
        else:  # legacy MISSION_ITEM: degrees as floats
            x = round(msg.x * 1e7) if math.isfinite(msg.x) else 0
            y = round(msg.y * 1e7) if math.isfinite(msg.y) else 0
        item = MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.autocontinue), float(msg.param1),
                           float(msg.param2), float(msg.param3), float(msg.param4), x, y, float(msg.z))  # fmt: skip
        refused = check_item(item)
        if refused is not None:
            self._upload = None
            self.say(mavlink.MAV_SEVERITY_WARNING, f"Mission rejected: {refused[1]}")
            self._ack(sender, refused[0])
            return
        up["items"].append(item)
        up["progress_s"] = now_s
        if len(up["items"]) < up["count"]:
            self._request_next(now_s)
            return
        self._upload = None
        self._replace(up["items"])
        self._ack(sender, mavlink.MAV_MISSION_ACCEPTED)

    def _on_request(self, msg, sender, integer: bool) -> None:
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self.items):
            self._ack(sender, mavlink.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        it = self.items[msg.seq]
        if integer:
            self.send(self.mav.mission_item_int_encode(sender[0], sender[1], it.seq, it.frame, it.command, 0,
                                                       it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                       it.x, it.y, it.z, mavlink.MAV_MISSION_TYPE_MISSION))  # fmt: skip
        else:
            self.send(self.mav.mission_item_encode(sender[0], sender[1], it.seq, it.frame, it.command, 0,
                                                   it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                   it.x * 1e-7, it.y * 1e-7, it.z, mavlink.MAV_MISSION_TYPE_MISSION))  # fmt: skip

    def _replace(self, items: list[MissionItem]) -> None:
        self.items = list(items)
        self.on_new_mission()

    # -- timers ------------------------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """Ask again for an item that did not come; give up on an upload that made no progress for 5 s."""
        up = self._upload
        if up is None:
            return
        if now_s - up["progress_s"] > TRANSFER_TIMEOUT_S and now_s - up["requested_s"] >= RETRY_S:
            self._upload = None
            self.say(mavlink.MAV_SEVERITY_WARNING, "Mission upload timed out: the mission is unchanged")
            self._ack(up["partner"], mavlink.MAV_MISSION_OPERATION_CANCELLED)
        elif now_s - up["requested_s"] >= RETRY_S:
            self._request_next(now_s)

    def next_due_s(self) -> float | None:
        return None if self._upload is None else self._upload["requested_s"] + RETRY_S
