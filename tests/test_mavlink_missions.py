"""A ground station flies the learned autopilot: a pymavlink GCS uploads a mission over the real
MAVLink adapter, switches to AUTO, and the shipped policy flies it on a real-time bridge (ten
times real time) through :mod:`agent.navigation`; then GUIDED, RTL and the answers to what a
ground station sends."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest

from bridge.mavlink import mav
from bridge.mavlink.fleet import MODE_AUTO, MODE_AUTOPILOT, MODE_GUIDED, MODE_RTL
from sim.units import M_PER_FT, lat_lon_ahead, lat_lon_at, north_east_m
from skybridge.monitor import Track
from tests.bus import wait_until
from tests.test_mavlink import command, flying, receive

SPEED = 10.0  # times real time
RADIUS_M = 250.0  # each waypoint's acceptance radius


@contextlib.contextmanager
def mission_flight(router_endpoint, hosted):
    """:func:`tests.test_mavlink.flying` with one aircraft at :data:`SPEED` and no episode time
    limit (as ``skybridge bridge --realtime``); GLOBAL_POSITION_INT at 50 Hz (5 Hz of sim
    time)."""
    with flying(router_endpoint, hosted, count=1, speed=SPEED, episode_s=86_400.0) as (
        gcs,
        adapter,
        autopilot,
        _,
    ):
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT, timeout=10.0)
        ack = command(
            gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e4
        )
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        yield gcs, adapter, autopilot


def upload(gcs, items: list[tuple]) -> int:
    """MAVProxy's upload: MISSION_COUNT, then each item as the vehicle requests it (item 0 is
    home); the MISSION_ACK's result."""
    gcs.mav.mission_count_send(1, 1, len(items))
    while True:
        msg = gcs.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
            blocking=True,
            timeout=2.0,
        )
        assert msg is not None, "the vehicle stopped asking"
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        frame, cmd, p1, p2, p3, lat, lon, alt = items[msg.seq]
        gcs.mav.mission_item_int_send(
            1,
            1,
            msg.seq,
            frame,
            cmd,
            0,
            1,
            p1,
            p2,
            p3,
            math.nan,
            round(lat * 1e7),
            round(lon * 1e7),
            alt,
        )


def test_a_ground_station_uploads_a_mission_and_the_policy_flies_it(router_endpoint, hosted):
    with mission_flight(router_endpoint, hosted) as (gcs, adapter, autopilot):
        start = receive(gcs, "GLOBAL_POSITION_INT", system=1)
        lat0, lon0 = start.lat / 1e7, start.lon / 1e7
        home = receive(gcs, "HOME_POSITION")
        home_lat, home_lon = home.latitude / 1e7, home.longitude / 1e7

        def ahead(forward: float, right: float) -> tuple[float, float]:
            return lat_lon_ahead(lat0, lon0, start.hdg / 100, forward, right)

        rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        above = start.relative_alt / 1000  # metres above home
        climb = above + 60.0  # 200 ft up from the second waypoint to the third
        wps = {1: ahead(3000, 0), 2: ahead(4500, 1500), 4: ahead(2500, 4500), 5: ahead(0, 3000)}
        loiter = ahead(5000, 4000)
        wp = mav.MAV_CMD_NAV_WAYPOINT
        items = [
            (mav.MAV_FRAME_GLOBAL, wp, 0, 0, 0, home_lat, home_lon, 0.0),  # home
            (rel, wp, 0, RADIUS_M, 0, *wps[1], above),
            (rel, wp, 0, RADIUS_M, 0, *wps[2], climb),
            (rel, mav.MAV_CMD_NAV_LOITER_TIME, 30, 0, 900, *loiter, climb),
            (rel, wp, 0, RADIUS_M, 0, *wps[4], climb),
            (rel, wp, 0, RADIUS_M, 0, *wps[5], above),
            (rel, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0),
        ]
        assert upload(gcs, items) == mav.MAV_MISSION_ACCEPTED
        # The mission reads back as it went up (MISSION_REQUEST_LIST, then each item).
        gcs.mav.mission_request_list_send(1, 1)
        assert receive(gcs, "MISSION_COUNT").count == len(items)
        gcs.mav.mission_request_int_send(1, 1, 2)
        second = receive(gcs, "MISSION_ITEM_INT", seq=2)
        assert (second.x, second.y) == (round(wps[2][0] * 1e7), round(wps[2][1] * 1e7))
        assert second.z == pytest.approx((climb + home.altitude / 1000), abs=0.01)
        gcs.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
        assert receive(gcs, "COMMAND_ACK", command=mav.MAV_CMD_DO_SET_MODE).result == 0
        heartbeat = receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTO)
        flying = mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        assert heartbeat.base_mode & flying == flying  # as ArduPlane's in AUTO

        # What `skybridge monitor` shows of it: item 1 of 6 (MISSION_CURRENT's total leaves
        # home out), its distance and cross-track.
        track = Track(1)
        while (
            "NAV_CONTROLLER_OUTPUT" not in track.messages or "MISSION_CURRENT" not in track.messages
        ):
            msg = gcs.recv_match(
                type=["MISSION_CURRENT", "NAV_CONTROLLER_OUTPUT"], blocking=True, timeout=3.0
            )
            assert msg is not None
            track.hear(msg, time.monotonic())
        shown = track.record(time.monotonic())["mission"]
        assert (shown["current"], shown["items"]) == (1, len(items) - 1)
        assert RADIUS_M < shown["distance_m"] < 3100.0  # on the way to waypoint 1, 3 km out
        assert abs(shown["crosstrack_m"]) < 200.0

        targets = wps
        positions: list[tuple[float, float, float]] = []  # lat, lon, relative alt (m)
        reached: list[int] = []
        at_reach: dict[int, tuple[float, float]] = {}  # distance (m), altitude error (ft)
        marks: dict[int, int] = {}  # the position sample at which each item was reached
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and len(reached) < 5:
            msg = gcs.recv_match(
                type=["GLOBAL_POSITION_INT", "MISSION_ITEM_REACHED"], blocking=True, timeout=1.0
            )
            if msg is None:
                continue
            if msg.get_type() == "GLOBAL_POSITION_INT":
                positions.append((msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1000))
                continue
            reached.append(msg.seq)
            marks[msg.seq] = len(positions)
            if msg.seq in targets:
                lat, lon, alt = positions[-1]
                north, east = north_east_m(*targets[msg.seq], lat, lon)
                wanted = items[msg.seq][7]
                at_reach[msg.seq] = (math.hypot(north, east), (alt - wanted) / M_PER_FT)
        print("reached", reached, {k: (round(d), round(a, 1)) for k, (d, a) in at_reach.items()})
        assert reached == [1, 2, 3, 4, 5]  # in order; the loiter (3) once its 30 s are flown
        for seq, (distance, _) in at_reach.items():
            # The last position seen (0.2 s of flight earlier, about 11 m, more if the adapter
            # lags) was inside.
            assert distance <= RADIUS_M + 30.0, (seq, distance)
        # Cross-track error on the two straight legs (1 -> 2, 4 -> 5), after the turn onto
        # each (its first 30 s of sim time, 150 samples).
        crosstrack = []
        for first, second in ((1, 2), (4, 5)):
            a = north_east_m(*wps[second], *wps[first])
            for lat, lon, _ in positions[marks[first] + 150 : marks[second]]:
                p = north_east_m(*wps[second], lat, lon)
                crosstrack.append((a[0] * p[1] - a[1] * p[0]) / math.hypot(*a))
        rms = float(np.sqrt(np.mean(np.square(crosstrack))))
        print(f"cross-track RMS on the straight legs: {rms:.1f} m over {len(crosstrack)} samples")
        assert rms < 60.0
        receive(gcs, "HEARTBEAT", custom_mode=MODE_RTL, timeout=5.0)  # the mission's last item

        def circles_home() -> None:
            """Home within 90 s of wall clock, then a minute of sim time inside the loiter's
            ring around it."""

            def over_home() -> bool:
                msg = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
                if msg is not None:
                    positions.append((msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1000))
                return math.hypot(*north_east_m(home_lat, home_lon, *positions[-1][:2])) < 1300.0

            assert wait_until(over_home, timeout=90.0, interval=0.0)
            circling = []
            end = time.monotonic() + 60.0 / SPEED
            while time.monotonic() < end:
                msg = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
                if msg is not None:
                    circling.append(
                        math.hypot(*north_east_m(home_lat, home_lon, msg.lat / 1e7, msg.lon / 1e7))
                    )
            assert 500.0 < np.median(circling) < 1300.0
            assert max(circling) < 1500.0

        circles_home()
        # GUIDED: MAVProxy's "guided LAT LON ALT" (a MISSION_ITEM_INT with current 2) 5 km
        # away ends in a circle around it.
        goto = lat_lon_at(home_lat, home_lon, -5000.0, 0.0)
        gcs.mav.mission_item_int_send(
            1, 1, 0, rel, mav.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, math.nan,
            round(goto[0] * 1e7), round(goto[1] * 1e7), above,
        )  # fmt: skip
        assert receive(gcs, "MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
        receive(gcs, "HEARTBEAT", custom_mode=MODE_GUIDED)
        distances = []
        end = time.monotonic() + 240.0 / SPEED
        while time.monotonic() < end:
            msg = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
            if msg is not None:
                distances.append(math.hypot(*north_east_m(*goto, msg.lat / 1e7, msg.lon / 1e7)))
        print(
            f"guided: {distances[0]:.0f} m away, the last minute {min(distances[-300:]):.0f}"
            f"-{max(distances[-300:]):.0f} m from the point"
        )
        assert distances[0] > 4000.0
        assert min(distances[-300:]) > 500.0
        assert max(distances[-300:]) < 1500.0
        # RTL from there (MAVProxy's "rtl"): back over home.
        ack = command(gcs, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        receive(gcs, "HEARTBEAT", custom_mode=MODE_RTL)
        circles_home()
        assert adapter.counts["bad"] == 0
        assert autopilot.rejected_commands == 0


def test_every_request_a_ground_station_sends_is_answered_within_a_second(router_endpoint, hosted):
    """QGroundControl's connect sequence (its Vehicle / InitialConnectStateMachine) and
    MAVProxy's (its modules' first requests), and what each sends during a mission: each gets
    its answer or a refusal with the reason."""
    with flying(router_endpoint, hosted) as (gcs, _, _, _):
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)
        m = gcs.mav
        nan = math.nan

        def long(cmd: int, *params: float):
            return lambda: m.command_long_send(1, 1, cmd, 0, *params, *[0.0] * (7 - len(params)))

        def ack(cmd: int, result: int | None = None):
            return "COMMAND_ACK", {"command": cmd} | ({} if result is None else {"result": result})

        far = (round(47.0 * 1e7), round(-122.0 * 1e7))
        requests = [
            ("AUTOPILOT_VERSION", long(mav.MAV_CMD_REQUEST_MESSAGE, 148), ack(512, 0)),
            ("PROTOCOL_VERSION", long(519), ack(519, mav.MAV_RESULT_UNSUPPORTED)),
            ("capabilities", long(520, 1), ack(520, 0)),
            ("PARAM_REQUEST_LIST", lambda: m.param_request_list_send(1, 1), ("PARAM_VALUE", {})),
            (
                "PARAM_REQUEST_READ",
                lambda: m.param_request_read_send(1, 1, b"TGT_ALT_FT", -1),
                ("PARAM_VALUE", {"param_id": "TGT_ALT_FT"}),
            ),
            (
                "mission list",
                lambda: m.mission_request_list_send(1, 1, 0),
                ("MISSION_COUNT", {"count": 1}),
            ),
            (
                "fence list",
                lambda: m.mission_request_list_send(1, 1, 1),
                ("MISSION_COUNT", {"count": 0}),
            ),
            (
                "rally list",
                lambda: m.mission_request_list_send(1, 1, 2),
                ("MISSION_COUNT", {"count": 0}),
            ),
            (
                "home item",
                lambda: m.mission_request_int_send(1, 1, 0),
                ("MISSION_ITEM_INT", {"seq": 0}),
            ),
            ("legacy item", lambda: m.mission_request_send(1, 1, 0), ("MISSION_ITEM", {"seq": 0})),
            ("GET_HOME_POSITION", long(mav.MAV_CMD_GET_HOME_POSITION), ack(410, 0)),
            ("TIMESYNC", lambda: m.timesync_send(0, 12345), ("TIMESYNC", {"ts1": 12345})),
            ("stream rate", lambda: m.request_data_stream_send(1, 1, 0, 4, 1), ("ATTITUDE", {})),
            ("clear all", lambda: m.mission_clear_all_send(1, 1), ("MISSION_ACK", {"type": 0})),
            (
                "fence upload",
                lambda: m.mission_count_send(1, 1, 3, 1),
                ("MISSION_ACK", {"type": mav.MAV_MISSION_UNSUPPORTED}),
            ),
            ("empty mission", lambda: m.mission_count_send(1, 1, 0), ("MISSION_ACK", {"type": 0})),
            (
                "AUTO without a mission",
                lambda: m.set_mode_send(1, 1, 10),
                ack(176, mav.MAV_RESULT_DENIED),
            ),
            (
                "set current, no mission",
                lambda: m.mission_set_current_send(1, 1, 3),
                ("STATUSTEXT", {}),
            ),
            ("DO_CHANGE_SPEED", long(178, 0, 30, -1), ack(178, mav.MAV_RESULT_DENIED)),
            ("disarm", long(400, 0), ack(400, mav.MAV_RESULT_DENIED)),
            ("arm", long(400, 1), ack(400, 0)),
            ("land", long(21), ack(21, mav.MAV_RESULT_DENIED)),
            ("unknown mode", lambda: m.set_mode_send(1, 1, 99), ack(176, mav.MAV_RESULT_DENIED)),
            (
                "item out of upload",
                lambda: m.mission_item_int_send(1, 1, 4, 6, 16, 0, 1, 0, 0, 0, nan, *far, 100.0),
                ("MISSION_ACK", {"type": mav.MAV_MISSION_OPERATION_CANCELLED}),
            ),
            ("LOITER", lambda: m.set_mode_send(1, 1, 12), ack(176, 0)),
            ("RTL", long(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH), ack(20, 0)),
            ("reposition", long(192, -1, 0, 0, nan, 47.0, -122.0, 1800.0), ack(192, 0)),
            (
                "position target",
                lambda: m.set_position_target_global_int_send(
                    0, 1, 1, 6, 0xFF8, *far, 500.0, 0, 0, 0, 0, 0, 0, 0, 0
                ),
                ("POSITION_TARGET_GLOBAL_INT", {"lat_int": far[0]}),
            ),
            ("MANUAL", lambda: m.set_mode_send(1, 1, 0), ack(176, 0)),
            ("hold", lambda: m.set_mode_send(1, 1, MODE_AUTOPILOT), ack(176, 0)),
        ]
        for name, send, (kind, fields) in requests:
            while gcs.recv_match(blocking=False) is not None:
                pass
            sent = time.monotonic()
            send()
            reply = receive(gcs, kind, timeout=1.0, system=1, **fields)
            print(f"{name}: {reply.get_type()} in {1000 * (time.monotonic() - sent):.0f} ms")
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)  # it holds its targets again
