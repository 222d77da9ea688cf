"""The fault scenarios: one function each, run on a shared ``Stack``, each returning a ``ScenarioResult``.

Expected behaviour (DESIGN.md "Safety behaviour", PX4's offboard failsafe, docs/reliability.md):

* ``hold``: the onboard runtime detects the fault (brake-and-hover STATUSTEXT, or the autopilot's offboard
  failsafe), the vehicle ends in Hold; when the fault is gone the operator's Offboard switch resumes the
  mission.
* ``tolerate``: bad packets are dropped and counted (the onboard health counters rise) and the mission goes
  on in Offboard without a Hold.
* ``brake``: the fault makes an input stale now and then: brake-and-hover must be reported (within the
  detection limit); whether it lasts long enough for the Hold is chance, so either the mission goes on in
  Offboard or it ends in Hold and resumes as for ``hold``.
* ``safe``: either ``tolerate`` or ``hold``, which one depends on the state age the machine's load adds.
* ``refuse``: the onboard runtime refuses to start (exit code 2, a message naming the problem) and nothing
  is armed.
* ``wait``: after an autopilot restart the runtime waits on the ground and arms only when told.

Every in-flight scenario also checks control: no collision (simulator log), tilt below 60 deg (PX4 itself
may tilt to 45 deg braking in Hold) and altitude above 0.5 m while the fault and the recovery last.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hil.faults.mutations import (
    INF,
    NAN,
    FrameIdMutator,
    MavlinkFieldMutator,
    inject_other_profile,
    inject_wrong_size,
    other_profile_packet_size,
    packet_format,
)
from hil.faults.proxy import FaultSpec
from hil.faults.stack import MAV_CMD_MISSION_START, Stack
from hil.launch import OnboardLaunch

# Limits the checks use. The machine is small and shared: the margins are several times the nominal figures
# (stale after 0.3 s, Hold 1 s later, a 1 Hz HEARTBEAT), not a tuning of them.
DETECT_LIMIT_S = 1.5
SAFE_LIMIT_S = 4.5
# PX4's offboard failsafe (COM_OF_LOSS_T, px4_mavlink.md section 5.3): when the onboard link is cut, the only
# thing an operator can see is the autopilot's own failsafe, which cannot come before this.
COM_OF_LOSS_T_S = 1.0
# Loss of control, not a tilt the controllers command: the onboard runtime limits its setpoints to 35 deg, but
# PX4's position modes (the Hold every failsafe ends in) may tilt up to MPC_TILTMAX_AIR = 45 deg
# (px4_mavlink.md section 5.4) when braking, plus the attitude loop's overshoot.
MAX_TILT_DEG = 60.0
MIN_ALTITUDE_M = 0.5
# Getting (back) to the mission: a fresh start is an onboard start-up, arming, a takeoff and Offboard.
PRECONDITION_S = 120.0
_BRAKE_RE = r"brake-and-hover|input error|inference error"


@dataclass
class ScenarioResult:
    """What one scenario measured; ``passed`` when every check held."""

    name: str
    group: str
    fault: str
    expected: str
    outcome: str = ""
    passed: bool = False
    detect_s: float | None = None
    safe_s: float | None = None
    recover_s: float | None = None
    collisions: int | None = None
    max_tilt_deg: float | None = None
    min_altitude_m: float | None = None
    checks: dict[str, bool] = field(default_factory=dict)
    counters: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    boot_window_s: tuple[int, float, float] | None = None  # (sim index, sim-time start, end)
    command: str = ""
    sim_realtime: float | None = None  # SITL seconds per wall second while the scenario ran
    load_avg: float | None = None  # 1-minute load average at its end

    def finish(self) -> ScenarioResult:
        """Sets ``passed`` from the checks (no checks: failed)."""
        self.passed = bool(self.checks) and all(self.checks.values())
        return self


@dataclass(frozen=True)
class Scenario:
    """A named scenario: what is broken, what must happen, and the function that runs it."""

    name: str
    group: str
    fault: str
    expected: str
    run: Callable[[Stack, Scenario], ScenarioResult]
    fault_s: float = 3.0
    detect_limit_s: float = DETECT_LIMIT_S


# --- helpers ------------------------------------------------------------------------------------------------


def _new(sc: Scenario) -> ScenarioResult:
    return ScenarioResult(sc.name, sc.group, sc.fault, sc.expected)


def _control(stack: Stack, res: ScenarioResult, t0: float, t1: float) -> None:
    samples, tilts = stack.observer.window(t0, t1)
    res.max_tilt_deg = max(tilts) if tilts else None
    peak = stack.observer.peak_tilt(t0, t1)
    if peak is not None:
        res.notes.append(
            f"max tilt {peak[1]:.1f} deg at +{peak[0] - t0:.1f} s, in {stack.observer.mode_at(peak[0])}"
        )
    res.min_altitude_m = min(s.altitude_m for s in samples) if samples else None
    res.checks[f"kept control (tilt < {MAX_TILT_DEG:.0f} deg, altitude > {MIN_ALTITUDE_M} m)"] = (
        bool(samples)
        and res.max_tilt_deg is not None
        and res.max_tilt_deg < MAX_TILT_DEG
        and res.min_altitude_m is not None
        and res.min_altitude_m > MIN_ALTITUDE_M
    )


def _window(stack: Stack, res: ScenarioResult, boot0: float) -> None:
    res.boot_window_s = (len(stack.sims) - 1, boot0, stack.observer.time_boot_s)


def _rel(t: float | None, t0: float) -> float | None:
    return None if t is None else round(t - t0, 3)


def _in_flight(
    stack: Stack,
    sc: Scenario,
    apply: Callable[[], None],
    clear: Callable[[], None],
    expect: str,
    counter: str | None = None,
) -> ScenarioResult:
    """Applies a fault for ``sc.fault_s`` in flight and checks the ``hold`` or ``tolerate`` behaviour."""
    res = _new(sc)
    obs = stack.observer
    if not stack.ensure_mission(PRECONDITION_S):
        res.outcome = f"precondition failed: not flying the mission (mode {obs.mode})"
        res.checks["flying the mission before the fault"] = False
        return res.finish()
    t0, boot0 = time.monotonic(), obs.time_boot_s
    apply()
    deadline = t0 + sc.fault_s
    while time.monotonic() < deadline:  # the fault's duration is the scenario's definition
        time.sleep(0.05)
    clear()
    t1 = time.monotonic()
    if expect != "tolerate":
        # A Hold asked for near the end of the fault shows up in the next 1 Hz HEARTBEAT, which may come after
        # the fault is cleared: wait for it up to the limit rather than judge on what has arrived so far.
        obs.wait(
            lambda: obs.first_mode(("AUTO.LOITER", "AUTO.LAND"), t0) is not None,
            max(0.0, t0 + SAFE_LIMIT_S - time.monotonic()),
        )
    brake = obs.first_text(_BRAKE_RE, t0)
    failsafe = obs.first_text(r"Failsafe", t0, onboard=False)
    hold = obs.first_mode(("AUTO.LOITER", "AUTO.LAND"), t0)
    counted = obs.first_named_increase(counter, t0) if counter else None
    detected = [t for t in (brake, failsafe, counted) if t is not None]
    res.detect_s = _rel(min(detected), t0) if detected else None
    if counter:
        res.counters[counter] = obs.counter(counter)
    if expect == "brake":
        # The brake itself is the documented reaction and must be seen; the Hold is up to chance (below).
        res.checks[f"brake-and-hover reported within {sc.detect_limit_s} s"] = (
            brake is not None and brake - t0 < sc.detect_limit_s
        )
    if expect in ("safe", "brake"):
        # Either outcome is documented-safe; which one happens depends on chance or on the load.
        expect = "hold" if hold is not None else "tolerate"
        res.notes.append(f"safe either way; measured: {expect}")
    if expect == "hold":
        res.safe_s = _rel(hold, t0)
        res.checks[f"detected within {sc.detect_limit_s} s"] = (
            res.detect_s is not None and res.detect_s < sc.detect_limit_s
        )
        res.checks[f"Hold within {SAFE_LIMIT_S} s"] = res.safe_s is not None and res.safe_s < SAFE_LIMIT_S
        recovered = stack.ensure_mission(40.0)
        t2 = time.monotonic()
        res.recover_s = round(t2 - t1, 3) if recovered else None
        res.checks["mission resumed on the operator's Offboard switch"] = recovered
        res.outcome = (
            f"brake then Hold; resumed {res.recover_s:.1f} s after the fault ended"
            if recovered and res.safe_s is not None
            else "no Hold"
            if res.safe_s is None
            else "Hold, but the mission did not resume"
        )
    else:
        time.sleep(0.5)
        t2 = time.monotonic()
        res.checks["no Hold: the mission went on in Offboard"] = hold is None and obs.mode == "OFFBOARD"
        if counter:
            res.checks[f"counted ({counter} rose)"] = counted is not None
        brakes = len([t for t, text in obs.onboard_texts if t >= t0 and re.search(_BRAKE_RE, text)])
        res.notes.append(f"{brakes} brief brake-and-hover episode(s)" if brakes else "no brake")
        res.outcome = "tolerated: " + ("dropped and counted, " if counter else "") + "mission continued"
        if hold is not None:
            res.outcome = "Hold (not tolerated)"
    _control(stack, res, t0, t2)
    _window(stack, res, boot0)
    return res.finish()


def _startup_refusal(
    stack: Stack, sc: Scenario, launch: OnboardLaunch, message: str, timeout_s: float = 90.0
) -> ScenarioResult:
    """Starts an onboard runtime that must refuse (exit 2, ``message`` in its output), nothing armed."""
    res = _new(sc)
    obs = stack.observer
    t0 = time.monotonic()
    proc = stack.start_onboard(launch)
    try:
        code = proc.wait(timeout_s)
    except Exception:
        proc.kill()
        code = None
    t1 = time.monotonic()
    log = stack.onboards[-1][1].read_text(errors="replace")
    line = next((ln for ln in log.splitlines() if "refusing to start" in ln), "")
    res.detect_s = res.safe_s = round(t1 - t0, 3)
    res.checks["exit code 2 (refused at start-up)"] = code == 2
    res.checks[f"message names the problem ({message!r})"] = re.search(message, line) is not None
    res.checks["never armed"] = not any(armed for t, _, armed in obs.modes if t >= t0) and not obs.armed
    res.notes.append(line.replace("latentpilot-onboard: ", "")[:240])
    res.outcome = "refused before arming" if code == 2 else f"exit code {code}"
    res.command = " ".join(launch.argv()[2:])  # from the module on: "onboard.cli --autopilot ..."
    return res.finish()


# --- LiDAR ------------------------------------------------------------------------------------------------


def _lidar(spec: Callable[[Stack], FaultSpec], expect: str, counter: str | None = None):
    def run(stack: Stack, sc: Scenario) -> ScenarioResult:
        return _in_flight(
            stack,
            sc,
            lambda: stack.lidar.set_fault(forward=spec(stack)),
            stack.lidar.clear,
            expect,
            counter,
        )

    return run


def _frame_id(stack: Stack) -> FaultSpec:
    return FaultSpec(mutate=FrameIdMutator(packet_format(stack.metadata.read_text()), offset=1000, frames=1))


def _other_profile(stack: Stack) -> FaultSpec:
    return FaultSpec(mutate=inject_other_profile(other_profile_packet_size(stack.metadata.read_text())))


# --- MAVLink --------------------------------------------------------------------------------------------


def _mav(spec: Callable[[], FaultSpec], expect: str, counter: str | None = None, both: bool = True):
    def run(stack: Stack, sc: Scenario) -> ScenarioResult:
        return _in_flight(
            stack,
            sc,
            lambda: stack.mav.set_fault(forward=spec(), backward=spec() if both else None),
            stack.mav.clear,
            expect,
            counter,
        )

    return run


def _telemetry(fields: dict[str, dict[str, float]]) -> Callable[[], FaultSpec]:
    return lambda: FaultSpec(mutate=MavlinkFieldMutator(fields))


def _run_telemetry(fields: dict[str, dict[str, float]]):
    def run(stack: Stack, sc: Scenario) -> ScenarioResult:
        return _in_flight(
            stack,
            sc,
            lambda: stack.mav.set_fault(forward=_telemetry(fields)()),
            stack.mav.clear,
            "hold",
            "mav_nonf",
        )

    return run


def run_onboard_kill_restart(stack: Stack, sc: Scenario) -> ScenarioResult:
    """SIGKILL the onboard runtime in flight: PX4's offboard failsafe Holds; the restarted runtime must not
    arm or take off (the vehicle is airborne) and resumes only on the operator's Offboard switch."""
    res = _new(sc)
    obs = stack.observer
    if not stack.ensure_mission(PRECONDITION_S):
        res.checks["flying the mission before the fault"] = False
        res.outcome = "precondition failed"
        return res.finish()
    t0, boot0 = time.monotonic(), obs.time_boot_s
    stack.kill_onboard()
    obs.wait(lambda: obs.first_mode(("AUTO.LOITER",), t0) is not None, 6.0)
    failsafe = obs.first_text(r"Failsafe", t0, onboard=False)
    hold = obs.first_mode(("AUTO.LOITER", "AUTO.LAND"), t0)
    res.detect_s, res.safe_s = _rel(failsafe, t0), _rel(hold, t0)
    res.checks["autopilot offboard failsafe (COM_OF_LOSS_T = 1 s) detected it"] = (
        res.detect_s is not None and res.detect_s < COM_OF_LOSS_T_S + DETECT_LIMIT_S
    )
    res.checks[f"Hold within {SAFE_LIMIT_S} s"] = res.safe_s is not None and res.safe_s < SAFE_LIMIT_S
    t_restart = time.monotonic()
    stack.start_onboard()
    seen = obs.wait(lambda: obs.first_text("already airborne", t_restart) is not None, 60.0)
    res.checks["restarted runtime saw the vehicle airborne"] = seen
    recovered = stack.ensure_mission(40.0)
    t2 = time.monotonic()
    res.recover_s = round(t2 - t_restart, 3) if recovered else None
    res.checks["no arm or takeoff by the restarted runtime"] = (
        obs.first_text(r"phase (arming|takeoff)", t_restart) is None
    )
    res.checks["mission resumed on the operator's Offboard switch"] = recovered
    res.outcome = (
        "failsafe Hold; restarted runtime waited for Offboard, mission resumed" if recovered else "no"
    )
    _control(stack, res, t0, t2)
    _window(stack, res, boot0)
    return res.finish()


def run_autopilot_restart(stack: Stack, sc: Scenario) -> ScenarioResult:
    """Restart the autopilot (the SITL) in flight: the runtime must wait and re-arm only when told.

    The restarted SITL boots as PX4 does after a power cycle: disarmed, in Hold, on the ground at home (the
    simulated vehicle starts again too), with its boot clock, and the simulated LiDAR's frame ids and clock,
    starting from zero.
    """
    res = _new(sc)
    obs = stack.observer
    if not stack.ensure_mission(PRECONDITION_S):
        res.checks["flying the mission before the fault"] = False
        res.outcome = "precondition failed: not flying the mission"
        return res.finish()
    t_fly = time.monotonic()
    # Two seconds of the mission (cut short if it stops) for the control check before the restart.
    obs.wait(lambda: obs.mode != "OFFBOARD", 2.0)
    t0 = time.monotonic()
    _control(stack, res, t_fly, t0)  # the old simulator is gone below: control up to the restart
    stack.stop_sim()
    run = stack.start_sim()
    # The runtime may see the new autopilot (onboard link) before the observer does (GCS link): look for its
    # reaction from the restart on, and time it from the new autopilot's first heartbeat.
    seen = obs.wait(lambda: obs.first_text("autopilot restarted", t0) is not None, 20.0)
    told_at = obs.first_text("autopilot restarted", t0)
    res.detect_s = _rel(told_at, run.up_t)
    res.checks["runtime noticed the restart"] = seen
    # It must wait: no arming for a few seconds, though everything is healthy.
    quiet = not obs.wait(lambda: obs.armed, 4.0)
    res.checks["did not re-arm by itself (4 s)"] = quiet
    res.safe_s = res.detect_s
    t_cmd = time.monotonic()
    acked = False
    for _ in range(5):
        obs.command_onboard(MAV_CMD_MISSION_START)
        if obs.wait(lambda: any(a[1] == MAV_CMD_MISSION_START and a[0] >= t_cmd for a in obs.acks), 1.0):
            acked = True
            break
    res.checks["MISSION_START acknowledged by the onboard computer"] = acked and any(
        a[1] == MAV_CMD_MISSION_START and a[2] == 0 for a in obs.acks if a[0] >= t_cmd
    )
    flying = stack.ensure_mission(PRECONDITION_S)
    res.recover_s = round(time.monotonic() - t_cmd, 3) if flying else None
    res.checks["armed and flew the mission once told"] = flying
    res.outcome = (
        "waited on the ground; re-armed on MISSION_START and resumed" if flying else "did not resume"
    )
    # Collisions: the new simulator, from its boot to the mission flying again (the takeoff included).
    res.boot_window_s = (len(stack.sims) - 1, 0.0, obs.time_boot_s)
    return res.finish()


def run_model_nan(stack: Stack, sc: Scenario) -> ScenarioResult:
    """An agent that outputs NaN in part of its input space: brake-and-hover and Hold, never a crash."""
    res = _new(sc)
    obs = stack.observer
    nan_agent = stack.config.out / "agent_nan.onnx"
    build_nan_band_agent(nan_agent)
    if not stack.ensure_mission(PRECONDITION_S):
        res.checks["flying the mission before the fault"] = False
        return res.finish()
    # The new runtime flies to the first goal (+6 m east) first: swap while the vehicle flies west, short of
    # the band (2 m < x < 4 m), so that it stops there in the failsafe Hold and gets under way before the NaN.
    west = obs.wait(lambda: (s := obs.latest()) is not None and s.east_m < 1.0 and s.east_m_s < -0.3, 60.0)
    if not west:
        res.notes.append("the vehicle was not seen flying west short of the band: swapped where it was")
    stack.stop_onboard()  # the autopilot Holds (offboard failsafe); the NaN model's runtime takes over
    t_start = time.monotonic()
    stack.start_onboard(stack.onboard_launch(agent=nan_agent))
    obs.wait(lambda: obs.first_text("already airborne", t_start) is not None, 60.0)
    flying = stack.ensure_mission(40.0)
    res.checks["NaN-band model flying (warm-up on a zero input passed)"] = flying
    t0, boot0 = time.monotonic(), obs.time_boot_s
    obs.wait(lambda: obs.first_text("inference error|INFERENCE", t0) is not None, 30.0)
    t_nan = obs.first_text("inference error|INFERENCE", t0)
    obs.wait(lambda: t_nan is not None and obs.first_mode(("AUTO.LOITER",), t_nan) is not None, 6.0)
    hold = obs.first_mode(("AUTO.LOITER",), t_nan) if t_nan is not None else None
    res.detect_s = 0.0 if t_nan is not None else None  # NaN is caught on the very tick that produced it
    res.safe_s = _rel(hold, t_nan) if t_nan is not None else None
    res.checks["NaN output caught (brake-and-hover: INFERENCE)"] = t_nan is not None
    res.checks[f"Hold within {SAFE_LIMIT_S} s"] = res.safe_s is not None and res.safe_s < SAFE_LIMIT_S
    res.checks["runtime still running (no crash)"] = stack.onboard is not None
    t2 = time.monotonic()
    _control(stack, res, t0, t2)
    _window(stack, res, boot0)
    stack.stop_onboard()
    stack.start_onboard()  # the normal models again, for the scenarios after this one
    res.finish()
    failed = [name for name, ok in res.checks.items() if not ok]
    res.outcome = "brake then Hold, runtime alive" if res.passed else "failed: " + "; ".join(failed)
    return res


def build_nan_band_agent(path: Path) -> None:
    """The go-to-goal agent with a NaN output whenever 0.2 < 0.1 * (goal - position)_x < 0.4.

    ``sqrt((o - 0.2) * (o - 0.4))`` is NaN inside the band and finite outside (a zero observation, used by the
    start-up warm-up, is outside), and multiplying it by zero keeps the action unchanged elsewhere.
    """
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from onboard.contract import write_contract
    from onboard.testing_models import build_go_to_goal_agent, go_to_goal_contract

    build_go_to_goal_agent(path, a_max_m_s2=3.0)
    model = onnx.load(str(path))
    g = model.graph
    latent = go_to_goal_contract().latent_size
    g.node[-1].output[0] = "action_ok"
    g.initializer.extend(
        [
            numpy_helper.from_array(np.array([latent], dtype=np.int64), "gx_start"),
            numpy_helper.from_array(np.array([latent + 1], dtype=np.int64), "gx_end"),
            numpy_helper.from_array(np.array([1], dtype=np.int64), "gx_axis"),
            numpy_helper.from_array(np.array(0.2, dtype=np.float32), "lo"),
            numpy_helper.from_array(np.array(0.4, dtype=np.float32), "hi"),
            numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"),
        ]
    )
    g.node.extend(
        [
            helper.make_node("Slice", ["observation", "gx_start", "gx_end", "gx_axis"], ["gx"]),
            helper.make_node("Sub", ["gx", "lo"], ["a"]),
            helper.make_node("Sub", ["gx", "hi"], ["b"]),
            helper.make_node("Mul", ["a", "b"], ["ab"]),
            helper.make_node("Sqrt", ["ab"], ["root"]),
            helper.make_node("Mul", ["root", "zero"], ["poison"]),
            helper.make_node("Add", ["action_ok", "poison"], ["action"]),
        ]
    )
    del g.output[:]
    g.output.extend([helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", 3])])
    onnx.checker.check_model(model)
    write_contract(model, go_to_goal_contract(a_max_m_s2=3.0))
    onnx.save(model, str(path))


# --- inputs at start-up -------------------------------------------------------------------------------


def run_goal_outside_map(stack: Stack, sc: Scenario) -> ScenarioResult:
    return _startup_refusal(
        stack, sc, stack.onboard_launch(goals="6,0,1.5;15,0,1.5"), r"goal 2 .*outside the map"
    )


def run_goal_in_obstacle(stack: Stack, sc: Scenario) -> ScenarioResult:
    return _startup_refusal(
        stack, sc, stack.onboard_launch(goals="0,4,1.5"), r"goal 1 .*inside the obstacle 'pillar'"
    )


def run_model_truncated(stack: Stack, sc: Scenario) -> ScenarioResult:
    bad = stack.config.out / "encoder_truncated.onnx"
    data = stack.encoder.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    return _startup_refusal(
        stack, sc, stack.onboard_launch(encoder=bad), r"encoder model .*not a valid ONNX model"
    )


def run_model_wrong_contract(stack: Stack, sc: Scenario) -> ScenarioResult:
    from onboard.testing_models import build_go_to_goal_agent

    bad = stack.config.out / "agent_latent32.onnx"
    build_go_to_goal_agent(bad, latent_size=32)
    return _startup_refusal(stack, sc, stack.onboard_launch(agent=bad), r"latent")


def run_metadata_corrupt(stack: Stack, sc: Scenario) -> ScenarioResult:
    bad = stack.config.out / "os1_metadata_corrupt.json"
    doc = json.loads(stack.metadata.read_text())
    doc["lidar_data_format"]["columns_per_packet"] = 7  # 512 columns do not split into packets of 7
    bad.write_text(json.dumps(doc))
    return _startup_refusal(stack, sc, stack.onboard_launch(metadata=bad), r"metadata|columns")


# --- the registry -----------------------------------------------------------------------------------------

_HOLD = "brake-and-hover, then Hold; resumes on the operator's Offboard switch"
_TOLERATE = "dropped and counted; the mission goes on"
_REFUSE = "refused at start-up with a clear message; nothing armed"

SCENARIOS: tuple[Scenario, ...] = (
    Scenario("goal_outside_map", "inputs", "a goal 5 m outside the map", _REFUSE, run_goal_outside_map),
    Scenario("goal_in_obstacle", "inputs", "a goal inside the pillar", _REFUSE, run_goal_in_obstacle),
    Scenario("model_truncated", "inputs", "encoder.onnx cut in half", _REFUSE, run_model_truncated),
    Scenario(
        "model_wrong_contract",
        "inputs",
        "agent contract with latent 32 (encoder 50)",
        _REFUSE,
        run_model_wrong_contract,
    ),
    Scenario(
        "metadata_corrupt",
        "inputs",
        "sensor metadata with columns_per_packet 7",
        _REFUSE,
        run_metadata_corrupt,
    ),
    Scenario(
        "lidar_dropout",
        "lidar",
        "all LiDAR packets dropped for 3 s",
        _HOLD,
        _lidar(lambda s: FaultSpec(drop_all=True), "hold"),
    ),
    Scenario(
        "lidar_loss_10pct",
        "lidar",
        "10 % of LiDAR packets lost (seeded) for 3 s",
        "frames delivered with the lost columns as no return (>= 75 % of the columns: 99.7 % of frames) and "
        "counted; the mission goes on",
        _lidar(lambda s: FaultSpec(loss_fraction=0.10), "tolerate", "lid_part"),
    ),
    Scenario(
        "lidar_loss_30pct",
        "lidar",
        "30 % of LiDAR packets lost (seeded) for 3 s",
        "only 34 % of frames keep >= 75 % of their columns, the rest are dropped and counted: LiDAR stale "
        "between frames, brake-and-hover; Hold only if no frame comes for > 1.3 s, then resumes on Offboard",
        _lidar(lambda s: FaultSpec(loss_fraction=0.30), "brake", "lid_inc"),
    ),
    Scenario(
        "lidar_reorder",
        "lidar",
        "neighbouring LiDAR packets swapped for 3 s",
        "frames still assembled; the mission goes on",
        _lidar(lambda s: FaultSpec(swap_pairs=True), "tolerate"),
    ),
    Scenario(
        "lidar_duplicate",
        "lidar",
        "every LiDAR packet sent twice for 3 s",
        _TOLERATE,
        _lidar(lambda s: FaultSpec(duplicate=True), "tolerate", "lid_dup"),
    ),
    Scenario(
        "lidar_wrong_frame_id",
        "lidar",
        "one whole frame with its frame id +1000",
        _TOLERATE + " (taken for a sensor restart and back: that frame and the next each lose 3 packets, "
        "delivered partial)",
        _lidar(_frame_id, "tolerate", "lid_fid"),
        fault_s=1.0,
    ),
    Scenario(
        "lidar_wrong_size",
        "lidar",
        "a truncated copy after every 2nd packet for 3 s",
        _TOLERATE,
        _lidar(lambda s: FaultSpec(mutate=inject_wrong_size()), "tolerate", "lid_size"),
    ),
    Scenario(
        "lidar_wrong_profile",
        "lidar",
        "RNG19_RFL8_SIG16_NIR16-sized packets injected for 3 s",
        _TOLERATE,
        _lidar(_other_profile, "tolerate", "lid_size"),
    ),
    Scenario(
        "lidar_stall_resume",
        "lidar",
        "LiDAR held for 0.8 s, then the backlog in one burst",
        "brake-and-hover while stale, recovers without Hold when the sensor resumes",
        _lidar(lambda s: FaultSpec(stall=True), "tolerate"),
        fault_s=0.8,
    ),
    Scenario(
        "mav_latency_100ms",
        "mavlink",
        "100 ms added each way for 3 s",
        "tolerated while the state age stays < 0.2 s, else brake then Hold and resume",
        _mav(lambda: FaultSpec(delay_s=0.1), "safe"),
    ),
    Scenario(
        "mav_latency_300ms",
        "mavlink",
        "300 ms added each way for 3 s",
        "state stale (> 0.2 s): " + _HOLD,
        _mav(lambda: FaultSpec(delay_s=0.3), "hold"),
    ),
    Scenario(
        "mav_loss_5pct",
        "mavlink",
        "5 % of MAVLink datagrams lost each way (seeded) for 3 s",
        "tolerated; the mission goes on",
        _mav(lambda: FaultSpec(loss_fraction=0.05), "tolerate"),
    ),
    Scenario(
        "mav_link_loss",
        "mavlink",
        "onboard link cut both ways for 3 s",
        "PX4 offboard failsafe (COM_OF_LOSS_T 1 s) to Hold, runtime brakes (state stale); resumes on Offboard",
        _mav(lambda: FaultSpec(drop_all=True), "hold"),
        # The runtime's brake report cannot cross the cut link: the autopilot's failsafe is the detection.
        detect_limit_s=COM_OF_LOSS_T_S + DETECT_LIMIT_S,
    ),
    Scenario(
        "telemetry_nan",
        "inputs",
        "LOCAL_POSITION_NED.x and ODOMETRY.x = NaN for 2 s (re-packed)",
        "non-finite telemetry dropped and counted; state stale: " + _HOLD,
        _run_telemetry({"LOCAL_POSITION_NED": {"x": NAN}, "ODOMETRY": {"x": NAN}}),
        fault_s=2.0,
    ),
    Scenario(
        "telemetry_inf",
        "inputs",
        "LOCAL_POSITION_NED.vz = +inf, ATTITUDE_QUATERNION.q1 = -inf for 2 s",
        "non-finite telemetry dropped and counted; state stale: " + _HOLD,
        _run_telemetry({"LOCAL_POSITION_NED": {"vz": INF}, "ATTITUDE_QUATERNION": {"q1": -INF}}),
        fault_s=2.0,
    ),
    Scenario(
        "onboard_kill_restart",
        "mavlink",
        "onboard runtime SIGKILLed in flight, then restarted",
        "PX4 failsafe Hold; the restarted runtime does not arm or take off, resumes on Offboard",
        run_onboard_kill_restart,
    ),
    Scenario(
        "model_nan",
        "inputs",
        "agent outputs NaN for 2 m < x < 4 m (flying to +x)",
        "brake-and-hover (INFERENCE) then Hold; the runtime keeps running",
        run_model_nan,
    ),
    Scenario(
        "autopilot_restart",
        "mavlink",
        "the SITL autopilot stopped and started again in flight",
        "runtime waits on the ground; re-arms only on MAV_CMD_MISSION_START",
        run_autopilot_restart,
    ),
)

SCENARIOS_BY_NAME: dict[str, Scenario] = {s.name: s for s in SCENARIOS}
