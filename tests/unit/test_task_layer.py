"""The task layer: every fused command's effect, the robot's questions, and a run on the real loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cellctl.config import CellConfig, parse_config
from cellctl.loop import model_from_config
from cellctl.messages import FusedCommand, FusedId, LoopEvent, PredictorWarning
from cellctl.safety import HumanState
from cellctl.task.layer import Hold, Phase, RobotView, TaskLayer
from cellctl.task.scenario import BinInventory, Scenario

CONFIG = CellConfig()
MODEL = model_from_config(CONFIG)


def same_pose(q_rad, want_rad) -> None:
    """Equal joint angles up to whole turns (the base may take the 2π-equivalent: the short way)."""
    d = np.asarray(q_rad, dtype=float) - np.asarray(want_rad, dtype=float)
    np.testing.assert_allclose((d + np.pi) % (2 * np.pi) - np.pi, 0.0, atol=1e-9)


class Harness:
    """A task layer on a scripted loop: it records commands and robot events and plays the loop's events."""

    def __init__(self, config: CellConfig = CONFIG, dialogue: bool = True, stock: dict | None = None) -> None:
        self.config = config
        self.sent = []
        self.robot_events = []
        scenario = Scenario.from_config(config)
        self.inventory = BinInventory(stock if stock is not None else scenario.stock())
        self.task = TaskLayer(config, MODEL, self.sent.append, self.robot_events.append, parts=self.inventory,
                              dialogue=dialogue)  # fmt: skip
        self.q = np.asarray(config.loop.poses_rad["home"], dtype=float)
        self.state, self.alpha, self.now, self.human = "idle", 1.0, 0.0, None
        self.active_tid = None

    # -- the scripted loop -------------------------------------------------------------
    def view(self) -> RobotView:
        return RobotView(self.now, self.q.copy(), self.state, self.alpha, self.active_tid, self.human)

    def event(self, kind: str, state: str, text: str, **data) -> None:
        self.state = state
        self.task.on_loop_event(LoopEvent(kind, self.now, state, text, data), self.view())

    def take(self) -> list:
        """Commands sent since the last call; a path starts moving (as the loop's next tick would)."""
        out, self.sent[:] = list(self.sent), []
        for c in out:
            if c.kind == "path":
                self.active_tid = c.trajectory_id
                if self.state == "idle":
                    self.event("state", "moving", f"trajectory {c.trajectory_id} (path)", trajectory_id=c.trajectory_id)
                else:
                    self.event("command", self.state, f"trajectory {c.trajectory_id} replaces the current one",
                               trajectory_id=c.trajectory_id)
                self.path = c
            elif c.kind == "stop" and self.state in ("moving", "paused"):
                self.event("state", "stopping", "stop from task")
                self.event("state", "idle", "stopped")
                self.active_tid = None
            elif c.kind == "pause" and self.state == "moving":
                self.event("state", "paused", "pause from task")
            elif c.kind == "resume" and self.state == "paused":
                self.event("state", "moving", "resume from task")
        return out

    def finish(self) -> None:
        """The current path ends at its last waypoint."""
        self.take()
        tid = self.active_tid
        self.q = np.asarray(self.path.waypoints_rad[-1], dtype=float)
        self.active_tid = None
        self.event("state", "idle", f"trajectory {tid} done", trajectory_id=tid)

    def advance(self, dt_s: float) -> None:
        self.now += dt_s
        self.task.update(self.view())

    def fused(self, command: FusedId, **kw) -> None:
        self.task.on_fused(FusedCommand(command, 1.0, self.now, **kw), self.view())

    def kinds(self, commands) -> list[str]:
        return [c.kind for c in commands]

    def prompts(self, prefix: str = "") -> list[dict]:
        return [e for e in self.robot_events if isinstance(e, dict) and e.get("type") == "prompt"
                and str(e.get("correlation_id", "")).startswith(prefix)]  # fmt: skip

    # -- getting somewhere --------------------------------------------------------------
    def to_carry(self, area: str = "left") -> None:
        """Start, give the area, reach the bin, grasp: the carry path is under way."""
        self.fused(FusedId.START_EXPERIMENT)
        self.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area=area)
        self.finish()  # to the bin
        self.advance(self.config.task.grasp_s + 0.01)
        assert self.task.phase == Phase.CARRY
        self.take()


def test_start_fetches_the_first_part_from_its_bin():
    h = Harness()
    h.fused(FusedId.START_EXPERIMENT)
    (path,) = h.take()
    step = h.task.current_step
    assert path.kind == "path" and h.task.phase == Phase.TO_BIN
    same_pose(path.waypoints_rad[-1], h.task.poses.at(step.bin))
    # the IK pose puts the tool tip at place height over the bin
    tcp = MODEL.workspace().tcp_pose(np.array(path.waypoints_rad[-1]))[:3, 3]
    want = np.array(CONFIG.task.bins[step.bin]) + [0, 0, CONFIG.task.place_height_m + CONFIG.capsules.tool_length_m]
    np.testing.assert_allclose(tcp, want, atol=1e-3)


def test_empty_command_does_nothing():
    h = Harness()
    h.fused(FusedId.EMPTY_COMMAND)
    assert h.take() == [] and h.task.phase == Phase.WAITING_START


@pytest.mark.parametrize("command", [FusedId.PLACE_OBJECT_GIVEN_AREA, FusedId.PLACE_OBJECT_GIVEN_AREA_POINT_AT,
                                     FusedId.PLACE_OBJECT_POINT_AT])
def test_place_commands_send_the_part_to_the_area(command):
    h = Harness()
    h.to_carry("right")
    same_pose(h.path.waypoints_rad[-1], h.task.poses.at("right"))
    h.fused(FusedId.START_EXPERIMENT)  # ignored: already started
    h.finish()
    assert h.task.phase == Phase.PLACE
    h.advance(CONFIG.task.place_s + 0.01)
    assert h.inventory.on_table["right"] == [h.task.current_step.part]
    # the area command for the next part, in the chosen form
    h.fused(command, area="center")
    assert h.task.destinations[1] == "center"


def test_place_retargets_a_carry_under_way():
    h = Harness()
    h.to_carry("left")
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="right")
    (path,) = h.take()
    assert path.kind == "path"
    same_pose(path.waypoints_rad[-1], h.task.poses.at("right"))


def test_point_at_without_an_area_asks_where():
    h = Harness()
    h.fused(FusedId.START_EXPERIMENT)
    h.take()
    h.fused(FusedId.PLACE_OBJECT_POINT_AT, area=None)
    assert h.prompts("task:where") and h.task.destinations == {}


def test_unknown_area_is_said_and_ignored():
    h = Harness()
    h.fused(FusedId.START_EXPERIMENT)
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="box")
    assert h.task.destinations == {}
    assert any(e.get("type") == "say" and "box" in e["text"] for e in h.robot_events)


def test_point_at_alone_is_only_remembered():
    h = Harness()
    h.fused(FusedId.START_EXPERIMENT)
    h.take()
    h.fused(FusedId.POINT_AT, area="left")
    assert h.task.last_pointed_area == "left" and h.take() == [] and h.task.destinations == {}


def test_stop_drops_the_motion_and_go_plans_the_rest_from_where_the_robot_is():
    h = Harness()
    h.to_carry("left")
    targets = [np.array(w) for w in h.path.waypoints_rad]
    h.q = 0.5 * (targets[0] + h.q)  # stopped half way to the first waypoint
    h.fused(FusedId.STOP)
    assert h.kinds(h.take()) == ["stop"] and h.task.hold == Hold.STOP
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="left")  # same area: nothing moves while stopped
    assert h.take() == []
    h.fused(FusedId.CAN_GO)
    (path,) = h.take()
    assert path.kind == "path" and h.task.hold is None
    same_pose(path.waypoints_rad[-1], h.task.poses.at("left"))
    assert len(path.waypoints_rad) <= len(targets)


def test_pause_and_go():
    h = Harness()
    h.to_carry()
    h.fused(FusedId.PAUSE)
    assert h.kinds(h.take()) == ["pause"] and h.task.hold == Hold.PAUSE
    h.fused(FusedId.CAN_GO)
    assert h.kinds(h.take()) == ["resume"] and h.task.hold is None and h.state == "moving"


def test_wait_for_command_holds_until_start_or_go():
    h = Harness()
    h.to_carry()
    h.fused(FusedId.WAIT_FOR_COMMAND)
    assert h.kinds(h.take()) == ["pause"] and h.task.hold == Hold.WAIT_COMMAND
    h.advance(60.0)
    assert h.take() == [] and h.task.hold == Hold.WAIT_COMMAND
    h.fused(FusedId.START_EXPERIMENT)
    assert h.kinds(h.take()) == ["resume"] and h.task.hold is None


def test_wait_time_resumes_by_itself():
    h = Harness()
    h.to_carry()
    h.fused(FusedId.WAIT_TIME, wait_time_s=3.0)
    assert h.kinds(h.take()) == ["pause"] and h.task.hold == Hold.WAIT_TIME
    assert "more seconds" in h.task.describe()
    h.advance(2.9)
    assert h.take() == []
    h.advance(0.2)
    assert h.kinds(h.take()) == ["resume"] and h.task.hold is None


def test_wait_time_without_a_duration_asks_for_one():
    h = Harness()
    h.to_carry()
    h.fused(FusedId.WAIT_TIME, wait_time_s=None)
    assert h.take() == [] and h.task.hold is None
    assert any(e.get("type") == "say" and "How long" in e["text"] for e in h.robot_events)


def _person_at(p_m, radius_m: float = 0.25, stamp_s: float = 0.0) -> HumanState:
    x, y, z = p_m
    return HumanState.capsules({"torso": ([x, y, z - 0.6], [x, y, z + 0.3], radius_m)}, stamp_s)


@pytest.mark.parametrize("command", [FusedId.USER_CANT_MOVE, FusedId.REPLAN_TRAJECTORY])
def test_cant_move_with_the_person_on_the_goal_waits_until_the_way_is_clear(command):
    h = Harness()
    h.to_carry("center")
    goal_tcp = MODEL.workspace().tcp_pose(h.task.poses.at("center"))[:3, 3]
    h.human = _person_at(goal_tcp + [0.1, 0.0, 0.0], stamp_s=h.now)
    h.fused(command)
    assert h.take() == []  # no pause: the path stays with the loop, whose SSM holds it
    assert h.task.hold == Hold.BLOCKED
    assert any(e.get("type") == "say" and "can't find a way" in e["text"] for e in h.robot_events)
    assert "until the way is clear" in h.task.describe()
    h.advance(1.0)
    assert h.task.hold == Hold.BLOCKED
    h.human = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), h.now)  # the person left
    h.advance(CONFIG.task.clear_check_s + 0.01)
    assert h.task.hold is None


def test_user_moved_releases_a_blocked_wait():
    h = Harness()
    h.to_carry("center")
    goal_tcp = MODEL.workspace().tcp_pose(h.task.poses.at("center"))[:3, 3]
    h.human = _person_at(goal_tcp, stamp_s=h.now)
    h.fused(FusedId.USER_CANT_MOVE)
    assert h.task.hold == Hold.BLOCKED
    h.fused(FusedId.USER_MOVED)
    assert h.task.hold is None


def test_replan_goes_around_a_person_in_the_middle_of_the_path():
    cfg = parse_config({"task": {"replan_clearance_m": 0.15}})
    h = Harness(cfg)
    h.fused(FusedId.START_EXPERIMENT)
    h.take()
    q0, q1 = h.q.copy(), np.asarray(h.path.waypoints_rad[0])
    kin = MODEL.workspace()
    mid = kin.tcp_pose(0.5 * (q0 + h.task._short_way(q0, [q1])[0]))[:3, 3]
    h.human = _person_at(mid + [0.0, 0.0, -0.3], radius_m=0.12, stamp_s=h.now)
    h.fused(FusedId.REPLAN_TRAJECTORY)
    replans = [e for e in h.task.log if e.kind == "replan"]
    assert replans and replans[-1].data["found"], replans[-1].text
    (path,) = h.take()
    assert path.kind == "path" and len(path.waypoints_rad) > 2
    same_pose(path.waypoints_rad[-1], h.task.poses.at(h.task.current_step.bin))


def test_replan_with_no_motion_says_so():
    h = Harness()
    h.fused(FusedId.REPLAN_TRAJECTORY)
    assert h.take() == []
    assert any(e.get("type") == "say" and "nothing to re-plan" in e["text"] for e in h.robot_events)


@pytest.mark.parametrize("dialogue", [True, False])
def test_missing_part_asks_only_with_dialogue_and_go_retries(dialogue):
    cfg = CONFIG
    first = Scenario.from_config(cfg).steps[0]
    stock = Scenario.from_config(cfg).stock()
    stock[(first.bin, first.part)] = 0
    h = Harness(dialogue=dialogue, stock=stock)
    h.fused(FusedId.START_EXPERIMENT)
    h.finish()
    h.advance(cfg.task.grasp_s + 0.01)
    h.finish()  # up out of the bin, empty-handed
    assert h.task.phase == Phase.MISSING and h.task.waiting_for_operator() == "refill"
    assert bool(h.prompts("task:missing")) == dialogue
    h.inventory.refill(first.bin, first.part)
    h.fused(FusedId.CAN_GO)
    (path,) = h.take()
    same_pose(path.waypoints_rad[-1], h.task.poses.at(first.bin))
    if dialogue:
        assert any(e == {"type": "cancel", "correlation_id": "task:missing:0"} for e in h.robot_events)


def test_object_moved_retries_an_empty_bin():
    first = Scenario.from_config(CONFIG).steps[0]
    stock = Scenario.from_config(CONFIG).stock()
    stock[(first.bin, first.part)] = 0
    h = Harness(stock=stock)
    h.fused(FusedId.START_EXPERIMENT)
    h.finish()
    h.advance(CONFIG.task.grasp_s + 0.01)
    h.finish()
    h.fused(FusedId.OBJECT_MOVED)
    assert h.kinds(h.take()) == ["path"] and h.task.phase == Phase.TO_BIN


@pytest.mark.parametrize("dialogue", [True, False])
def test_handover_timeout_asks_where_only_with_dialogue(dialogue):
    h = Harness(dialogue=dialogue)
    h.fused(FusedId.START_EXPERIMENT)
    h.finish()
    h.advance(CONFIG.task.grasp_s + 0.01)
    h.finish()
    assert h.task.phase == Phase.WAIT_AREA and h.task.waiting_for_operator() == "area"
    h.advance(CONFIG.task.handover_timeout_s - 0.5)
    assert not h.prompts("task:where")
    h.advance(1.0)
    assert bool(h.prompts("task:where")) == dialogue
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="left")
    assert h.task.phase == Phase.CARRY and h.kinds(h.take()) == ["path"]


def _warning(tid: int) -> PredictorWarning:
    return PredictorWarning(trajectory_id=tid, t_rem_s=2.0, t_virt_s=5.0, seconds_lost=3.0, slowdown_in_s=1.0,
                            s_slowdown=0.5, min_alpha=0.0, robot_part="tool", human_part="torso", near_area="left",
                            min_separation_m=0.3, human_model="stationary", suggested_action="step_back",
                            text="I need to pass near the left area.")  # fmt: skip


@pytest.mark.parametrize("dialogue", [True, False])
def test_predictor_warning_becomes_a_prompt_only_with_dialogue(dialogue):
    h = Harness(dialogue=dialogue)
    h.to_carry()
    tid = h.active_tid
    h.task.on_warning(_warning(tid + 100), h.view())  # another trajectory: not ours
    h.task.on_warning(_warning(tid), h.view())
    h.task.on_warning(_warning(tid), h.view())  # once per trajectory
    sent = [e for e in h.robot_events if isinstance(e, PredictorWarning)]
    assert len(sent) == (1 if dialogue else 0)
    h.finish()
    if dialogue:
        assert {"type": "cancel", "correlation_id": f"trajectory:{tid}"} in h.robot_events


def test_a_motion_held_by_safety_asks_the_person_to_move():
    h = Harness()
    h.to_carry()
    h.alpha = 0.0
    h.advance(0.1)
    h.advance(CONFIG.task.blocked_prompt_s + 0.1)
    (prompt,) = h.prompts("task:blocked")
    assert prompt["dialog"] == "RobotStoppedScaling" and prompt["trajectory_id"] == h.active_tid
    assert "someone is close" in h.task.describe()


def test_a_stop_from_elsewhere_holds_the_task_until_go():
    h = Harness()
    h.to_carry()
    h.event("state", "stopping", "stop from rest:tok")  # e.g. POST /v1/commands/stop
    h.event("state", "idle", "stopped")
    assert h.task.hold == Hold.STOP and h.task.waiting_for_operator() == "go"
    h.fused(FusedId.CAN_GO)
    assert h.kinds(h.take()) == ["path"]


def test_a_motion_made_during_a_hold_waits_for_the_release():
    h = Harness()
    h.fused(FusedId.START_EXPERIMENT)
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="left")
    h.finish()  # at the bin: grasping, no motion
    h.fused(FusedId.WAIT_FOR_COMMAND)
    h.advance(CONFIG.task.grasp_s + 0.5)
    assert h.take() == [] and h.task.phase == Phase.GRASP  # the dwell waits too
    h.fused(FusedId.CAN_GO)
    h.advance(0.05)
    assert h.kinds(h.take()) == ["path"] and h.task.phase == Phase.CARRY


def test_describe_and_status_say_what_the_robot_does():
    h = Harness()
    assert "start" in h.task.describe()
    h.to_carry("left")
    status = h.task.status()
    assert status["phase"] == "carry" and status["area"] == "left"
    assert h.task.describe() == f"bringing the {status['part'].replace('_', ' ')} to the left area"


def test_whole_task_on_the_real_loop_with_a_stop_on_the_way():
    """The real control loop and in-process simulator: a 2-part task, a STOP and a go on the way."""
    from cellctl.testing.scenes import NobodySource, make_loop
    from sim_backend.inprocess import InProcessBackend

    cfg = parse_config({"ssm": {"t_ctrl_s": 0.01}, "task": {"sequence": ["base_plate", "blue_brick"]}})
    home = np.asarray(cfg.loop.poses_rad["home"])
    backend = InProcessBackend.from_config(cfg, q0_rad=home, tcp_pose=False)

    class Sink(list):
        def put(self, item):
            self.append(item)
            return True

    events = Sink()
    loop = make_loop(cfg, backend, NobodySource(), events=events)
    inventory = BinInventory.full(Scenario.from_config(cfg))
    said = []
    task = TaskLayer(cfg, model_from_config(cfg), loop.submit, said.append, parts=inventory)

    def view() -> RobotView:
        tr = loop.tracker
        q = np.asarray(loop.state.q_rad) if loop.state is not None else home
        return RobotView(loop.now_s, q, loop.loop_state.name.lower(), loop.alpha, tr.trajectory_id if tr else None)

    loop.tick()
    loop.after_tick()
    task.on_fused(FusedCommand(FusedId.START_EXPERIMENT, 1.0, loop.now_s), view())
    task.on_fused(FusedCommand(FusedId.PLACE_OBJECT_GIVEN_AREA, 1.0, loop.now_s, area="left"), view())
    stopped = released = False
    for n in range(12_000):
        loop.tick()
        loop.after_tick()
        v = view()
        for e in events:
            task.on_loop_event(e, v)
        events.clear()
        if n % 5 == 0:
            task.update(v)
        if task.phase == Phase.CARRY and task.step_index == 0 and not stopped and loop.loop_state.name == "MOVING":
            task.on_fused(FusedCommand(FusedId.STOP, 1.0, v.now_s), v)
            stopped, stop_at = True, n
        if stopped and not released and n > stop_at + 100:
            assert loop.loop_state.name == "IDLE" and task.hold == Hold.STOP
            task.on_fused(FusedCommand(FusedId.CAN_GO, 1.0, v.now_s), v)
            released = True
        if task.phase == Phase.WAIT_AREA:
            task.on_fused(FusedCommand(FusedId.PLACE_OBJECT_GIVEN_AREA, 1.0, v.now_s, area="right"), v)
        if task.done:
            break
    assert task.done, task.describe()
    assert inventory.on_table == {"left": ["base_plate"], "right": ["blue_brick"]}
    np.testing.assert_allclose(loop.state.q_rad, home, atol=0.01)
    assert stopped and released
    assert dataclasses.asdict(cfg.task)["dialogue"] is True and not [e for e in said if e.get("type") == "prompt"]


def test_without_dialogue_the_robot_neither_asks_nor_announces():
    h = Harness(dialogue=False)
    h.fused(FusedId.START_EXPERIMENT)
    h.fused(FusedId.PLACE_OBJECT_GIVEN_AREA, area="box")
    h.fused(FusedId.PLACE_OBJECT_POINT_AT, area=None)
    h.take()
    h.fused(FusedId.WAIT_TIME, wait_time_s=None)
    assert h.robot_events == []
    assert any(e.kind == "say" and "not said" in e.text for e in h.task.log)
