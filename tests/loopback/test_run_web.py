"""The web process's link to the cell (channels + telemetry) and the supervisor's helpers, in process."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from fastapi.testclient import TestClient

from cellctl.channels import Channel
from cellctl.config import CellConfig
from cellctl.loop import ControlLoop, LoopChannels, model_from_config
from cellctl.messages import LoopCommand, LoopEvent, PredictorWarning, VoiceId, VoiceInput
from cellctl.run import DEFAULT_CYCLE_RAD, SWEEP_A_RAD, Cycler, RunStats, StatusFormatter, describe_event
from cellctl.safety import SafetyScaler
from cellctl.telemetry import TelemetryReader, TelemetryWriter, create_telemetry
from cellctl.testing.double import DoubleBackend
from cellctl.web_process import CellInfo, ChannelCellLink, WebChannels, bind_listener, build_app
from sim_backend.operator import OperatorSource, demo_scene

TOKEN = "test-token-0123456789abcdef"


@pytest.fixture
def cell():
    """A control loop on the test double with the simulated operator, ticking in this process."""
    config = CellConfig()
    channels = LoopChannels.create(config, predictor=False)
    handle = create_telemetry(512, config.loop.max_human_parts)
    model = model_from_config(config)
    backend = DoubleBackend(q0_rad=np.array(SWEEP_A_RAD))
    scaler = SafetyScaler.from_config(model, config)
    loop = ControlLoop(config, backend, scaler, human_source=OperatorSource(demo_scene()), mailbox=channels.mailbox,
                       events=channels.events, telemetry=TelemetryWriter(handle), limits=model.limits)  # fmt: skip
    web = WebChannels(
        mailbox=channels.mailbox,
        telemetry=handle,
        robot_events=Channel.create("robot-events", slots=4, slot_bytes=16384, writers="many"),
        fusion_in=Channel.create("fusion-in", slots=4, slot_bytes=4096, writers="many"),
    )
    link = ChannelCellLink(web, CellInfo(backend="double", robot="test double", human_source="sim"))
    yield config, loop, link, web, handle
    channels.unlink()
    web.robot_events.unlink()
    web.fusion_in.unlink()
    handle.block.unlink()


def test_status_reports_robot_safety_and_loop_figures(cell):
    _config, loop, link, _web, _handle = cell
    before = link.status()
    assert before["loop"]["state"] == "unknown" and before["loop"]["ticks"] == 0
    loop.submit(LoopCommand("path", 0.0, source="test", waypoints_rad=(DEFAULT_CYCLE_RAD[1],)))
    loop.run(max_ticks=300)
    body = link.status()
    assert body["loop"]["state"] == "moving" and body["loop"]["ticks"] == 300
    assert body["loop"]["trajectory_id"] == 1 and 0.0 < body["loop"]["s"] < body["loop"]["s_end"]
    assert body["loop"]["timing"]["samples"] > 0
    assert body["robot"]["backend"] == "double" and len(body["robot"]["q_rad"]) == 6
    human = body["safety"]["human"]
    assert human["source"] == "sim" and human["valid"] is True and human["reason"] == "" and human["parts"] == 6
    assert 0.0 <= body["safety"]["alpha"] <= 1.0 and body["safety"]["min_separation_m"] > 1.0
    assert body["predictor"]["last_warning"] is None


def test_commands_reach_the_loop_mailbox(cell):
    _config, loop, link, _web, _handle = cell
    link.send_loop_command(LoopCommand("path", 0.0, source="rest", waypoints_rad=(DEFAULT_CYCLE_RAD[1],)))
    loop.run(max_ticks=50)
    assert loop.loop_state.name == "MOVING"
    link.send_loop_command(LoopCommand("stop", 0.0, source="rest"))
    loop.run(max_ticks=400)
    assert loop.loop_state.name == "IDLE" and np.abs(loop.state.qd_rad_s).max() < 0.01
    assert link.status()["web"]["loop_commands"] == 2


def test_voice_inputs_go_to_fusion_and_a_full_channel_drops_the_oldest(cell):
    _config, _loop, link, web, _handle = cell
    for i in range(6):
        link.send_voice_input(VoiceInput(VoiceId.CAN_GO, float(i)))
    received = web.fusion_in.poll()
    assert [v.stamp_s for v in received] == [2.0, 3.0, 4.0, 5.0]
    assert link.counters["voice_inputs_dropped_oldest"] == 2


def test_robot_events_and_the_last_warning(cell):
    _config, _loop, link, web, _handle = cell
    warning = PredictorWarning(7, 10.0, 14.0, 4.0, 2.0, 0.4, 0.0, "tool", "torso", "center", 0.3, "stationary",
                               "step back", "I will have to slow down near the center area")  # fmt: skip
    web.robot_events.put(warning)
    web.robot_events.put({"type": "say", "text": "hello"})
    assert link.poll_robot_events() == [warning, {"type": "say", "text": "hello"}]
    assert link.status()["predictor"]["last_warning"]["seconds_lost"] == 4.0


def test_the_voice_api_serves_status_through_the_link(cell):
    config, loop, link, _web, _handle = cell
    loop.run(max_ticks=20)
    app = build_app(config, link, tokens={TOKEN: {"viewer"}})
    with TestClient(app, base_url="http://127.0.0.1") as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/v1/status").status_code == 401
        body = client.get("/v1/status", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    assert body["cell"]["loop"]["ticks"] == 20 and body["cell"]["robot"]["backend"] == "double"


def test_status_line_stats_and_the_cycler(cell):
    _config, loop, _link, _web, handle = cell
    sent = []

    class FakeLoopProcess:
        def send(self, command):
            sent.append(command)
            loop.submit(command)

    cycler = Cycler(FakeLoopProcess(), DEFAULT_CYCLE_RAD, retry_s=0.0)
    stats = RunStats(TelemetryReader(handle))
    reader = TelemetryReader(handle)
    for _ in range(14):  # 2.8 s of robot time: the first leg and part of the second
        cycler.step(reader.latest())
        loop.run(max_ticks=100)
        for event in loop.events:
            cycler.on_event(event)
        loop.events.clear()
        stats.update()
    assert [c.waypoints_rad[0] for c in sent[:2]] == [DEFAULT_CYCLE_RAD[1], DEFAULT_CYCLE_RAD[0]]
    assert len(stats.trajectories) >= 2 and stats.moving_ticks > 800
    assert "trajectories" in stats.summary()
    line = StatusFormatter(reader, 0.0).line()
    assert "α" in line and "sep" in line and "human ok" in line
    assert describe_event(LoopEvent("state", 0.0, "fault", "robot reports a protective stop", {"previous": "moving"}))
    assert describe_event(LoopEvent("state", 0.0, "moving", "trajectory 3", {"previous": "idle"})) is None


def test_bind_listener_reports_a_taken_port():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        with pytest.raises(OSError, match=r"cannot listen on 127.0.0.1:\d+ for the web API"):
            bind_listener("127.0.0.1", taken.getsockname()[1])


def test_bind_listener_gives_asyncio_connections_tcp_nodelay():
    """asyncio sets TCP_NODELAY only when the socket's proto is TCP; without it small responses wait ~40 ms (Nagle)."""
    import asyncio

    sock = bind_listener("127.0.0.1", 0)
    port = sock.getsockname()[1]

    async def main() -> int:
        seen: asyncio.Future = asyncio.get_running_loop().create_future()

        async def handle(_reader, writer) -> None:
            conn = writer.get_extra_info("socket")
            seen.set_result(conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            writer.close()

        server = await asyncio.start_server(handle, sock=sock)
        async with server:
            _r, w = await asyncio.open_connection("127.0.0.1", port)
            nodelay = await asyncio.wait_for(seen, 10.0)
            w.close()
        return nodelay

    assert sock.proto == socket.IPPROTO_TCP
    assert asyncio.run(main()) != 0


def _warning(trajectory_id: int) -> PredictorWarning:
    return PredictorWarning(trajectory_id, 1.1, 9.0, 7.9, 0.3, 0.2, 0.0, "tool", "torso", "center", 0.2, "stationary",
                            "step_back", "I need to pass near the center area")  # fmt: skip


def test_run_stats_compare_the_warning_with_the_real_slowdown():
    """A warning that arrives before the robot slows for the person counts as ahead; one after it as late."""
    from dataclasses import replace

    from sim_backend.operator import TABLE_FRONT_X_M, Body, Keyframe, Pose, ScriptedOperator

    config = CellConfig()
    person = ScriptedOperator([Keyframe(0.0, replace(Pose(TABLE_FRONT_X_M, 0.0, yaw_rad=np.pi), lean_m=0.15))], Body())
    channels = LoopChannels.create(config, predictor=True)
    handle = create_telemetry(4096, config.loop.max_human_parts)
    model = model_from_config(config)
    loop = ControlLoop(config, DoubleBackend(q0_rad=np.array(SWEEP_A_RAD)), SafetyScaler.from_config(model, config),
                       human_source=OperatorSource(person), warnings=channels.warnings,
                       telemetry=TelemetryWriter(handle), limits=model.limits)  # fmt: skip
    try:
        stats = RunStats(TelemetryReader(handle))
        channels.warnings.put(_warning(1))  # arrives with the first ticks: before trajectory 1 starts and slows
        loop.run(max_ticks=5)
        loop.submit(LoopCommand("path", 0.0, source="test", waypoints_rad=(DEFAULT_CYCLE_RAD[1],)))
        loop.run(max_ticks=600)
        stats.update()
        assert 1 in stats.slowed_at_s and stats.warned_at_s[1] < stats.slowed_at_s[1]
        loop.submit(LoopCommand("stop", 0.0, source="test"))
        loop.run(max_ticks=300)
        loop.submit(LoopCommand("path", 0.0, source="test", waypoints_rad=(DEFAULT_CYCLE_RAD[1],)))
        loop.run(max_ticks=600)  # trajectory 2 (on towards the person) slows before its warning comes
        channels.warnings.put(_warning(2))
        loop.run(max_ticks=20)
        stats.update()
        assert stats.warnings == 2 and stats.warned_at_s[2] > stats.slowed_at_s[2]
        text = stats.predictor_summary()
        assert "2 warning(s); 2 trajectories slowed for a person" in text
        assert "warned ahead on 1 (lead" in text and "warned after the slowdown began on 1 (late by" in text
    finally:
        channels.unlink()
        handle.block.unlink()


def test_event_lines_for_a_warning_and_for_heavy_modules_in_the_loop():
    event = LoopEvent("warning", 0.0, "moving", "I need to pass near the center area",
                      {"trajectory_id": 4, "slowdown_in_s": 2.5, "seconds_lost": 3.0, "suggested_action": "step_back"})
    assert describe_event(event) == ("PREDICTOR WARNING (trajectory 4): I need to pass near the center area "
                                     "(slowdown in 2.5 s; 3.0 s lost; suggested: step_back)")  # fmt: skip
    assert describe_event(LoopEvent("ready", 0.0, "idle", "ticking", {"heavy_modules": []})) is None
    assert "imported torch" in describe_event(LoopEvent("ready", 0.0, "idle", "ticking", {"heavy_modules": ["torch"]}))


def test_fused_commands_from_the_perception_process_show_in_status_and_latest_fused(cell):
    from cellctl.messages import FusedCommand, FusedId

    _config, _loop, _link, web, _handle = cell
    fused_channel = Channel.create("fused", slots=4, slot_bytes=16384, writers="many")
    try:
        link = ChannelCellLink(WebChannels(web.mailbox, web.telemetry, web.robot_events, web.fusion_in, fused_channel),
                               CellInfo(backend="double", robot="test double", human_source="sim"))  # fmt: skip
        assert link.status()["fusion"] == {"last_fused": None, "fused": 0} and link.latest_fused() == []
        voice = VoiceInput(VoiceId.PUT_OBJECT_IN_GIVEN_AREA, 1.0, area="left", text="put it left")
        fused_channel.put(FusedCommand(FusedId.PLACE_OBJECT_GIVEN_AREA, 0.98, 3.1, area="left", voices=(voice,)))
        fused_channel.put("not a fused command")  # ignored, not shown
        status = link.status()["fusion"]
        assert status["fused"] == 1 and status["last_fused"]["command"] == "PLACE_OBJECT_GIVEN_AREA"
        assert status["last_fused"]["area"] == "left" and status["last_fused"]["voices"] == ["PUT_OBJECT_IN_GIVEN_AREA"]
        assert [f.command for f in link.latest_fused()] == [FusedId.PLACE_OBJECT_GIVEN_AREA]
        web.robot_events.put(_warning(3))
        link.poll_robot_events()
        assert link.status()["predictor"]["warnings"] == 1
    finally:
        fused_channel.unlink()
