"""The coordinator: operator requests in, the fleet driven, every decision audited.

``Coordinator`` holds one Zenoh session's queryable on ``coordinator_request_key(site)``: each
``OperatorRequest`` goes to its handler by type (``_handlers``) and gets an ``OperatorReply`` (``ok``, or a
code and a message naming what and where). Requests run one at a time on a worker thread (an e-stop at
once, on the Zenoh thread). A supervisor thread keeps the running move's streaming and authority going
(``coordinator.motion.path_runner``) and pulls authority in on the first problem its ``Preconditions``
find. ``coordinator.service.main`` is the process around it.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh

from coordinator.errors import ClockNotSynchronised, InputError, RdcrError, Refusal, UnknownTruck
from coordinator.model import validate
from coordinator.model.kinematics import cable_rates
from coordinator.model.robot import Robot, parse_robot
from coordinator.model.site import Site
from coordinator.motion.path_runner import JogLeases, Move, MoveRunner
from coordinator.motion.planner import MotionLimits, PathRefusal, plan_path
from coordinator.service.audit import AuditLog
from coordinator.service.config import ServiceConfig, default_state_dir
from coordinator.service.coverage_recorder import CoverageRecorder, check_capture
from coordinator.service.daughter import DaughterLink
from coordinator.service.estimator import Estimator, PairReading
from coordinator.service.fleet_link import SENDER, FleetLink
from coordinator.service.installed_model import InstalledModelStore
from coordinator.service.preconditions import Preconditions
from coordinator.service.tether import TetherControl
from coordinator.sitemap.store import SiteMap, map_file_name
from firmware_host import wire as p
from firmware_host.runtime.epoch_file import EpochFile, EpochFileError
from firmware_host.runtime.estop_latch import EStopLatch
from firmware_host.wire.key_file import Keyring
from firmware_host.wire.transport import undeclare_all

log = logging.getLogger(__name__)

REPLY_SENDER = "coordinator"
# A Cartesian jog must stay inside the workspace this long past its lease (the winches' stopping time).
CARTESIAN_JOG_LOOKAHEAD_S = 0.5
_MAX_QUEUED_REQUESTS = 64
CLOSE_POLL_S = 0.005  # close() checks this often whether the pulled-in authority has taken effect
THREAD_JOIN_LIMIT_S = 2.0  # close() waits this long for each of the request and supervisor threads
REQUEST_POLL_S = 0.1  # the request worker notices close() within this
HEALTHY_MAX_STALL_S = 1.0  # healthy(): the supervisor's last cycle at most this old


class Coordinator:
    """The coordinator: request handling, move preconditions and orchestration, status; one Zenoh session.

    ``start()`` declares everything and starts the threads; ``close()`` pulls authority in and undeclares
    (the session is the caller's). ``handle(payload)`` answers one raw request (also usable in-process).
    """

    def __init__(
        self,
        session: zenoh.Session,
        site: Site,
        robot: Robot,
        keyring: Keyring,
        *,
        audit_log: str | Path | None = None,
        state_dir: str | Path | None = None,
        config: ServiceConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        tether_agent: str | None = None,
        installed: InstalledModelStore | None = None,
        site_map: str | Path | None = None,
    ) -> None:
        """``site_map``: the site map file the daughter robots' reports go to (default
        ``STATE_DIR/sitemap-<site>.sqlite``, made when missing)."""
        self.session = session
        self.installed = installed  # keeps an installed calibration across restarts (None: not kept)
        self.site = site
        self.robot = robot
        self.robot_hash = robot.model_hash()
        self.config = config or ServiceConfig()
        self.clock = clock
        unknown = [pair.key for pair in robot.pairs if pair.truck not in site.truck_names]
        if unknown:
            raise InputError(f"{robot.source}: pair(s) {', '.join(unknown)} "
                             f"use trucks not in the site file {site.source} ({', '.join(site.truck_names)})")
        if tether_agent is not None and tether_agent in site.truck_names:
            raise InputError(f"tether agent {tether_agent!r} is a truck of the site file {site.source}; "
                             "the end-effector's agent needs a name of its own")
        self.state_dir = Path(state_dir) if state_dir is not None else default_state_dir()
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot create state directory {self.state_dir}: {error.strerror or error}") from None
        self.audit = AuditLog(audit_log if audit_log is not None else self.state_dir / "audit.jsonl")
        self.estop = EStopLatch(self.state_dir / "estop.json")
        try:  # a restarted coordinator's commands and its operators' requests: epochs only grow
            command_epoch = p.next_epoch(SENDER, EpochFile(self.state_dir / "epoch.json"))
            self._operators = p.CommandVerifier(keyring, window_s=p.OPERATOR_WINDOW_S, expected=p.OperatorRequest,
                                                epochs=EpochFile(self.state_dir / "operator-epochs.json"))
        except EpochFileError as error:
            raise InputError(str(error)) from None
        self.request_key = p.coordinator_request_key(site.name)
        self.fleet = FleetLink(session, site.name, site.truck_names + ([tether_agent] if tether_agent else []),
                               keyring, self.robot_hash,
                               config=self.config.fleet, clock=clock, on_truck_lost=self._on_truck_lost,
                               on_fault=lambda record: self._stop_for(record.truck, f"fault {record.describe()}",
                                                                      any_move=self.tether.is_agent(record.truck),
                                                                      quick=True),
                               epoch=command_epoch)
        self.runner = MoveRunner(self.fleet, self.config.motion, clock)
        self.jogs = JogLeases(self.fleet, clock=clock)
        self._replies = p.Outbox(REPLY_SENDER, clock=time.time)
        self.estimator = Estimator(robot, self._pair_readings, self._publish_estimate,
                                   config=self.config.estimator, clock=clock)
        self.tether = TetherControl(self.fleet, tether_agent, lambda: self.robot, self.estimator, self.config.tether,
                                    clock)
        self.site_map = SiteMap(site_map if site_map is not None else self.state_dir / map_file_name(site.name), site)
        try:
            self.daughters = DaughterLink(session, site.name, keyring, self.site_map, self.estimator.position_at,
                                          tether_offset_m=self.config.tether.tether_point_offset_m,
                                          epochs=EpochFile(self.state_dir / "daughter-epochs.json"), clock=clock)
        except EpochFileError as error:
            self.site_map.close()
            raise InputError(str(error)) from None
        self.coverage = CoverageRecorder(self.site_map, self.estimator.latest,
                                         lambda: (move.move_id if (move := self.runner.active()) else None))
        self.preconditions = Preconditions(lambda: (self.robot, self.robot_hash), self.fleet, self.estimator,
                                           self.estop, self.runner, self.jogs, self.tether, self.config)
        self._handlers: dict[type, Callable[[Any], p.OperatorReply]] = {
            p.StatusRequest: lambda body: p.OperatorReply(ok=True, data=self.status()),
            p.MoveRequest: lambda body: self._move([body.target_m], body),
            p.PathRequest: self._path,
            p.StopRequest: self._stop,
            p.EStopRequest: lambda body: self._estop(body.reason),
            p.ResetRequest: lambda body: self._reset(body.truck, body.winch),
            p.TetherRequest: lambda body: self.tether.handle(body, self.preconditions.manual,
                                                             [jog["pair"] for jog in self.jogs.active()]),
            p.JogRequest: self._jog,
            p.HomeRequest: self._home,
            p.InstallRobotRequest: self._install_robot,
            p.CartesianJogRequest: self._cartesian_jog,
        }
        self._requests: queue.Queue[zenoh.Query] = queue.Queue(_MAX_QUEUED_REQUESTS)
        self._stopping = threading.Event()
        self._threads = [threading.Thread(target=self._serve, name="coordinator-requests", daemon=True),
                         threading.Thread(target=self._supervise, name="coordinator-supervisor", daemon=True)]
        self._declared: list[Any] = []
        self._estimate_publisher: zenoh.Publisher | None = None
        self._supervised_s = clock()  # last supervisor cycle, for the systemd watchdog

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Join the fleet, start the estimator and threads, then answer requests and show presence."""
        self.fleet.start()
        self._estimate_publisher = self.session.declare_publisher(p.estimate_key(self.site.name))
        self.estimator.start()
        self.daughters.start()
        self.coverage.start()
        for thread in self._threads:
            thread.start()
        self._declared.append(self.session.declare_queryable(self.request_key, self._enqueue))
        self._declared.append(self.session.liveliness().declare_token(p.coordinator_presence_key(self.site.name)))
        log.info("coordinator of site %s (robot %s, %s) answering on %s", self.site.name, self.robot.name,
                 self.robot_hash[:12], self.request_key)

    def close(self, reason: str = "coordinator shutting down") -> None:
        """Stop motion on its path (authority pulled in), wait for the pull-in to take effect, undeclare.

        Idempotent: a second call does nothing."""
        if self._stopping.is_set():
            return
        move = self.runner.active()
        self.runner.pull_in(reason)
        self.jogs.stop_all()
        self.tether.halt()
        if move is not None and move.authority_s is not None:
            deadline = move.authority_s
            while self.clock() < deadline:
                time.sleep(CLOSE_POLL_S)
        self._stopping.set()
        undeclare_all(self._declared)
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=THREAD_JOIN_LIMIT_S)
        self.estimator.close()
        self.daughters.close()
        self.coverage.close()
        self.site_map.close()
        if self._estimate_publisher is not None:
            self._estimate_publisher.undeclare()
        self.fleet.close()
        self.audit.close()

    def healthy(self, max_stall_s: float = HEALTHY_MAX_STALL_S) -> bool:
        """True while the request and supervisor threads run and the supervisor cycled within ``max_stall_s``."""
        return all(t.is_alive() for t in self._threads) and self.clock() - self._supervised_s < max_stall_s

    # --- fleet data ----------------------------------------------------------------------------
    def _pair_readings(self) -> dict[str, PairReading]:
        """Fresh telemetry of the robot's homed pairs (stale, unhomed or missing ones left out)."""
        readings = {}
        views = {view.name: view for view in self.fleet.views()}
        for pair in self.robot.pairs:
            view = views[pair.truck]
            winch = view.winch(pair.winch)
            age_s = view.telemetry_age_s
            if winch is None or not winch.homed or age_s is None or age_s > self.config.fleet.telemetry_max_age_s:
                continue
            readings[pair.key] = PairReading(winch.length_m, winch.rate_mps, winch.tension_n)
        return readings

    def _publish_estimate(self, estimate: p.Estimate) -> None:
        if self._estimate_publisher is not None:
            self._estimate_publisher.put(self._replies.pack(p.estimate_key(self.site.name), estimate))

    # --- supervision ---------------------------------------------------------------------------
    def _stop_for(self, truck: str, reason: str, *, any_move: bool = False, quick: bool = False) -> None:
        """Pull authority in at once (from a fleet callback) if the running move involves ``truck``."""
        move = self.runner.active()
        if move is not None and (any_move or truck in move.trucks):
            self.runner.pull_in(reason, quick=quick)

    def _on_truck_lost(self, truck: str, why: str) -> None:
        self._stop_for(truck, f"truck {truck} lost: {why}")

    def _unheard_authority_s(self, move: Move) -> float | None:
        """The earliest authority (coordinator clock) last reported by a truck of ``move`` that can no longer
        be heard (absent or telemetry stale): it plays on to that T_a and ramps by itself. None if every
        truck is heard or none reported one for this move."""
        reported = []
        for view in self.fleet.views():
            heard = view.present and view.telemetry_age_s is not None \
                and view.telemetry_age_s <= self.config.fleet.telemetry_max_age_s
            if not heard and view.name in move.trucks:
                reported.append(self.fleet.reported_authority_s(view.name, move.move_id))
        return min((t for t in reported if t is not None), default=None)

    def _supervise(self) -> None:
        while not self._stopping.wait(self.config.supervise_period_s):
            self._supervised_s = self.clock()
            try:
                self.jogs.tick()
                self.tether.tick()
                move = self.runner.active()
                if move is None:
                    continue
                state = self.estimator.latest()
                problems = self.preconditions.fleet_problems(running=True)
                faulted = bool(self.preconditions.faults({view.name: view for view in self.fleet.views()}))
                if state is None:  # e.g. lengths the model cannot explain: a sensing fault or a slipped cable
                    problems.append(f"position estimate lost: {self.estimator.error}")
                    faulted = True
                self.runner.tick(problems, not_before_s=self._unheard_authority_s(move) if problems else None,
                                 quick=faulted)
                self.runner.check_arrival(None if state is None else state.position_m)
            except Exception:  # the supervisor must keep running; a failure here is a bug to see in the log
                log.exception("supervisor cycle failed")

    # --- requests ------------------------------------------------------------------------------
    def _enqueue(self, query: zenoh.Query) -> None:
        """Queue a request for the worker; an e-stop is handled at once, here (its latch refuses what is queued)."""
        try:
            if isinstance(p.unpack(query.payload, self.request_key, p.OperatorRequest).body, p.EStopRequest):
                self._reply(query, self.handle(query.payload, str(query.key_expr)))
                return
        except p.ProtocolError:
            pass  # the worker answers it with the reason
        try:
            self._requests.put_nowait(query)
        except queue.Full:
            self._reply(query, p.OperatorReply(ok=False, code="busy", message="coordinator busy: too many requests"))

    def _serve(self) -> None:
        while not self._stopping.is_set():
            try:
                query = self._requests.get(timeout=REQUEST_POLL_S)
            except queue.Empty:
                continue
            try:
                self._reply(query, self.handle(query.payload, str(query.key_expr)))
            except Exception:
                log.exception("request handling failed")

    def _reply(self, query: zenoh.Query, reply: p.OperatorReply) -> None:
        try:
            query.reply(query.key_expr, self._replies.pack(self.request_key, reply))
        finally:
            query.drop()

    def handle(self, payload: Any, key_expr: str | None = None) -> p.OperatorReply:
        """Answer one raw request payload; never raises. Every command (not status) is audited."""
        key_expr = key_expr or self.request_key
        try:
            message = p.unpack(payload, key_expr, p.OperatorRequest)
        except p.ProtocolError as error:
            reply = p.OperatorReply(ok=False, code="invalid_input", message=f"bad request: {error.detail}")
            self._audit(_requester(payload), {"type": "malformed", "bytes": _length(payload)}, reply)
            return reply
        except Exception as error:  # e.g. a payload type zenoh should never hand us
            return p.OperatorReply(ok=False, code="invalid_input", message=f"bad request: {error}")
        body = message.body
        if body.signed:
            verdict = self._operators.verify(payload, key_expr)
            if not verdict.accepted:
                reply = p.OperatorReply(
                    ok=False, code="unauthenticated",
                    message=f"{type(body).__name__} refused: {verdict.reason}: {verdict.detail}. Requests that act "
                            "must be signed with a key of the site key file (rdcr --keys FILE or RDCR_KEYS)")
                self._audit(message.header.sender, p.to_builtins(body), reply)
                return reply
        try:
            reply = self._dispatch(body)
        except PathRefusal as error:
            reply = p.OperatorReply(ok=False, code=error.code, message=str(error),
                                    data={"path_m": error.path_m, "point_m": list(error.point_m),
                                          "pair": error.pair or "", "cause": error.cause})
        except RdcrError as error:
            reply = p.OperatorReply(ok=False, code=error.code, message=str(error))
        except Exception as error:
            log.exception("request %s failed", type(body).__name__)
            reply = p.OperatorReply(ok=False, code="internal",
                                    message=f"internal error: {type(error).__name__}: {error}")
        if not isinstance(body, p.StatusRequest):
            self._audit(message.header.sender, p.to_builtins(body), reply)
        return reply

    def _audit(self, requester: str, request: dict[str, Any], reply: p.OperatorReply) -> None:
        try:
            self.audit.record(requester, request, reply.ok, code=reply.code, reason=reply.message,
                              move_id=reply.move_id)
        except (OSError, ValueError) as error:
            log.error("audit log write failed: %s", error)

    def _dispatch(self, body: Any) -> p.OperatorReply:
        handler = self._handlers.get(type(body))
        if handler is None:
            raise InputError(f"unsupported request {type(body).__name__}")
        return handler(body)

    def _path(self, request: p.PathRequest) -> p.OperatorReply:
        if not request.waypoints_m:
            raise InputError("path request: no waypoints")
        if request.capture is None:
            return self._move(request.waypoints_m, request)
        camera = check_capture(request.capture, self.robot.cameras, np.asarray(request.waypoints_m))
        reply = self._move(request.waypoints_m, request)
        self.coverage.begin(reply.move_id, camera, request.capture)
        reply.data["capture"] = {"camera": camera.name, "frame_spacing_m": request.capture.frame_spacing_m}
        return reply

    def _stop(self, request: p.StopRequest) -> p.OperatorReply:
        text = self.runner.pull_in(f"operator stop{': ' + request.reason if request.reason else ''}")
        jogs = self.jogs.stop_all()
        text += (f"; jog of {', '.join(jogs)} stopped" if jogs else "") + self.tether.halt()
        return p.OperatorReply(ok=True, message=text)

    def _limits(self, request: p.MoveRequest | p.PathRequest) -> MotionLimits:
        """The configured limits, lowered (never raised) by the request's non-zero ones."""
        base = self.config.planner.limits
        asked = (request.speed_mps, request.accel_mps2, request.jerk_mps3)
        values = [min(b, a) if a > 0 else b for a, b in zip(asked, (base.speed_mps, base.accel_mps2, base.jerk_mps3),
                                                            strict=True)]
        return MotionLimits(*values)

    def _move(self, targets: list[tuple[float, float, float]],
              request: p.MoveRequest | p.PathRequest) -> p.OperatorReply:
        problems = self.preconditions.move_problems()
        if problems:
            raise Refusal("move refused: " + "; ".join(problems))
        state = self.estimator.latest()
        assert state is not None
        speed = float(np.linalg.norm(state.velocity_mps))
        if speed > self.config.max_start_speed_mps:
            raise Refusal(f"move refused: the end-effector is moving at {speed:.3f} m/s; wait for it to settle")
        views = {view.name: view for view in self.fleet.views()}
        truck_limits = {pair.key: limits for pair in self.robot.pairs
                        if (limits := views[pair.truck].limits(pair.winch)) is not None}
        config = dataclasses.replace(self.config.planner, limits=self._limits(request))
        started = time.perf_counter()
        points = np.vstack([state.position_m[None], np.asarray(targets, dtype=float)])
        plan = plan_path(self.tether.planning_robot(), points, config, truck_limits=truck_limits)
        plan_s = time.perf_counter() - started
        plan = dataclasses.replace(plan, robot_hash=self.robot_hash)  # a payload changes statics, not the geometry
        move = self.runner.start(plan, targets[-1])
        return p.OperatorReply(
            ok=True, move_id=move.move_id,
            message=f"move {move.move_id} started: {plan.duration_s:.2f} s to "
                    f"({', '.join(f'{v:.3f}' for v in targets[-1])}) m, peak {plan.peak_speed_mps:.2f} m/s",
            data={"move_id": move.move_id, "duration_s": plan.duration_s, "ramp_s": plan.ramp_s,
                  "quick_ramp_s": plan.quick_ramp_s,
                  "start_m": state.position_m.tolist(), "target_m": list(targets[-1]),
                  "peak_speed_mps": plan.peak_speed_mps, "plan_s": plan_s,
                  "limits": {"speed_mps": plan.limits.speed_mps, "accel_mps2": plan.limits.accel_mps2,
                             "jerk_mps3": plan.limits.jerk_mps3}})

    def _send_all(self, body: msgspec.Struct, trucks: list[str]) -> list[str]:
        """Send one command to each truck; the ones that could not be reached, with why."""
        failed = []
        for truck in trucks:
            try:
                self.fleet.send(truck, body)
            except (ClockNotSynchronised, UnknownTruck, zenoh.ZError) as error:
                failed.append(f"{truck} ({error})")
        return failed

    def _estop(self, reason: str) -> p.OperatorReply:
        text = self.runner.pull_in(f"e-stop: {reason or 'operator'}", quick=True)
        self.jogs.stop_all()
        failed = self._send_all(p.EStop(reason), self.fleet.truck_names)
        message = f"e-stop latched; {text}"
        try:
            self.estop.set(True, reason or "operator e-stop")
        except OSError as error:  # latched in memory all the same
            message += f"; the latch could not be persisted to {self.estop.path}: {error.strerror or error}"
        if failed:
            message += f"; EStop not delivered to {', '.join(failed)}"
        return p.OperatorReply(ok=True, message=message, data={"unreached": failed})

    def _check_truck(self, truck: str) -> None:
        if truck not in self.fleet.truck_names:
            raise InputError(f"unknown truck {truck!r} (site {self.site.name} has {', '.join(self.fleet.truck_names)})")

    def _check_winch(self, truck: str, winch: str) -> None:
        self._check_truck(truck)
        view = self.fleet.view(truck)
        known = [w.winch for w in view.presence.winches] if view.presence else [
            pair.winch for pair in self.robot.pairs if pair.truck == truck]
        if winch not in known:
            raise InputError(f"unknown winch {winch!r} on truck {truck} (it has {', '.join(known) or 'none known'})")

    def _reset(self, truck: str, winch: str) -> p.OperatorReply:
        if truck:
            self._check_truck(truck)
            if winch:
                self._check_winch(truck, winch)
        elif winch:
            raise InputError("reset: a winch needs its truck")
        if (move := self.runner.active()) is not None:
            raise Refusal(f"reset refused: move {move.move_id} is still {move.state}; stop it first")
        trucks = [truck] if truck else self.fleet.truck_names
        failed = self._send_all(p.Reset(winch), trucks)
        self.fleet.clear_faults(truck, winch)
        parts = []
        if not truck and self.estop.latched:
            self.estop.set(False)
            parts.append("e-stop latch cleared")
        reached = [name for name in trucks if not any(text.startswith(f"{name} ") for text in failed)]
        if reached:
            parts.append(f"Reset sent to {', '.join(reached)}")
        if failed:
            parts.append(f"not delivered to {', '.join(failed)}")
        return p.OperatorReply(ok=not failed, code="ok" if not failed else "refused", message="; ".join(parts))

    def _jog(self, request: p.JogRequest) -> p.OperatorReply:
        self._check_winch(request.truck, request.winch)
        what = f"jog {request.truck}/{request.winch}"
        self.preconditions.manual(request.truck, what)
        limits = self.fleet.view(request.truck).limits(request.winch)
        if limits is not None and abs(request.rate_mps) > limits.max_speed_mps:
            raise Refusal(f"{what} refused: {abs(request.rate_mps)} m/s exceeds the winch's {limits.max_speed_mps} m/s")
        self.jogs.start(request.truck, request.winch, request.rate_mps, request.duration_s)
        return p.OperatorReply(ok=True, message=f"{what} at {request.rate_mps:+.3f} m/s for {request.duration_s} s")

    def _home(self, request: p.HomeRequest) -> p.OperatorReply:
        self._check_winch(request.truck, request.winch)
        what = f"home {request.truck}/{request.winch}"
        self.preconditions.manual(request.truck, what)
        self.fleet.send(request.truck, p.Home(request.winch, request.length_m))
        return p.OperatorReply(ok=True, message=f"{what} at {request.length_m:.3f} m sent (watch status for homed)")

    def _install_robot(self, request: p.InstallRobotRequest) -> p.OperatorReply:
        """Switch to another model of the same pairs (a calibration): validated, then SetModel to every truck."""
        source = "install_robot request"
        robot = parse_robot(validate.parse_toml(request.robot_toml, source), source=source)
        if robot.keys != self.robot.keys:
            raise InputError(f"{source}: its pairs ({', '.join(robot.keys)}) differ from the running model's "
                             f"({', '.join(self.robot.keys)}); a new pair layout needs a coordinator restart")
        problems = [f"move {move.move_id} is {move.state}"] if (move := self.runner.active()) is not None else []
        problems += [f"jog of {jog['pair']} running" for jog in self.jogs.active()]
        if problems:
            raise Refusal("install refused: " + "; ".join(problems))
        previous, model_hash = self.robot_hash, robot.model_hash()
        self.robot, self.robot_hash = robot, model_hash
        self.estimator.robot, self.estimator.robot_hash = robot, model_hash
        self.fleet.robot_hash = model_hash
        deferred = [truck for truck in dict.fromkeys(pair.truck for pair in robot.pairs)
                    if not self.fleet.send_model(truck)]
        log.info("robot model %s (%s) installed, replacing %s", robot.name, model_hash[:12], previous[:12])
        kept = ""
        if self.installed is not None:
            try:
                self.installed.save(request.robot_toml, robot)
                kept = f"; kept in {self.installed.state_dir} for the next start"
            except OSError as error:
                log.error("installed model not kept: %s", error)
                kept = f"; NOT kept across a restart ({error}): restart with --robot set to the calibrated file"
        return p.OperatorReply(
            ok=True, message=f"robot {robot.name} ({model_hash[:12]}) installed, replacing {previous[:12]}; "
                             f"SetModel sent{' (deferred: ' + ', '.join(deferred) + ')' if deferred else ''}; "
                             f"moves wait until every truck confirms it{kept}",
            data={"robot_hash": model_hash, "previous_hash": previous, "deferred": deferred})

    def _cartesian_jog(self, request: p.CartesianJogRequest) -> p.OperatorReply:
        """Jog the control point: every pair's winch at its cable rate for the velocity here, for the duration.

        The move preconditions hold (a running jog aside) and the straight line to where the velocity leads
        within the duration plus ``CARTESIAN_JOG_LOOKAHEAD_S`` must pass the planner's workspace checks. The
        rates are those at the current estimate: each renewal (every ~0.1 s while a key is held) re-aims them.
        """
        velocity = np.asarray(request.velocity_mps, dtype=float)
        speed, limit = float(np.linalg.norm(velocity)), self.config.planner.limits.speed_mps
        what = f"cartesian jog at ({', '.join(f'{v:+.3f}' for v in velocity)}) m/s"
        if speed > limit:
            raise Refusal(f"{what} refused: {speed:.3f} m/s exceeds the speed limit {limit} m/s")
        problems = [text for text in self.preconditions.move_problems() if not text.startswith("jog of ")]
        state = self.estimator.latest()
        if problems or state is None:
            raise Refusal(f"{what} refused: " + "; ".join(problems or ["no position estimate"]))
        position = state.position_m
        if speed > 0:
            ahead = position + velocity * (request.duration_s + CARTESIAN_JOG_LOOKAHEAD_S)
            plan_path(self.tether.planning_robot(), np.vstack([position, ahead]), self.config.planner)
        rates = cable_rates(self.robot, position, velocity)[0]
        for pair, rate in zip(self.robot.pairs, rates, strict=True):
            limits = self.fleet.view(pair.truck).limits(pair.winch)
            if limits is not None and abs(rate) > limits.max_speed_mps:
                raise Refusal(f"{what} refused: pair {pair.key} would reel at {abs(rate):.3f} m/s, over its "
                              f"winch's {limits.max_speed_mps} m/s")
        for pair, rate in zip(self.robot.pairs, rates, strict=True):
            self.jogs.start(pair.truck, pair.winch, float(rate), request.duration_s)
        return p.OperatorReply(ok=True, message=f"{what} for {request.duration_s} s from "
                                                f"({', '.join(f'{v:.3f}' for v in position)}) m")

    # --- status --------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """The coordinator's state as plain data (trucks, clocks, telemetry, move, estimate, faults)."""
        now = self.clock()
        trucks = []
        for view in self.fleet.views():
            try:
                truck_now = self.fleet.to_truck_s(view.name, now)
            except ClockNotSynchronised:
                truck_now = None
            winches = []
            for winch in view.telemetry.winches if view.telemetry else []:
                left = None
                if winch.authority_until_s is not None and truck_now is not None:
                    left = winch.authority_until_s - truck_now
                winches.append({"winch": winch.winch, "length_m": winch.length_m, "rate_mps": winch.rate_mps,
                                "tension_n": winch.tension_n, "drive_state": winch.drive_state, "mode": winch.mode,
                                "homed": winch.homed, "fault": winch.fault, "authority_left_s": left})
            trucks.append({
                "name": view.name, "present": view.present, "absent_reason": view.absent_reason,
                "clock_offset_s": view.clock_offset_s, "clock_uncertainty_s": view.clock_uncertainty_s,
                "telemetry_age_s": view.telemetry_age_s,
                "robot_hash": view.presence.robot_hash if view.presence else "",
                "limits": {limits.winch: p.to_builtins(limits) for limits in view.presence.winches}
                if view.presence else {},
                "model_ok": bool(view.presence) and view.presence.robot_hash == self.robot_hash,
                "winches": winches, "faults": [record.describe() for record in view.faults],
            })
        move = self.runner.current()
        state = self.estimator.latest()
        # Faults first: whatever fault the reply lists, the readiness computed after it has seen too.
        faults = self.preconditions.faults({view.name: view for view in self.fleet.views()})
        not_ready = self.preconditions.move_problems()
        return {
            "site": self.site.name,
            "robot": self.robot.name,
            "robot_hash": self.robot_hash,
            "estop_latched": self.estop.latched,
            "estop_reason": self.estop.reason,
            "trucks": trucks,
            "move": None if move is None else move.as_dict(now),
            "jogs": self.jogs.active(),
            "tether": self.tether.status(),
            "daughters": self.daughters.status(),
            "coverage": self.coverage.status(),
            "estimate": None if state is None else {**state.as_dict(), "age_s": now - state.time_s},
            "estimate_error": self.estimator.error,
            "faults": faults,
            "ready": not not_ready,
            "not_ready": not_ready,
        }


def _length(payload: Any) -> int:
    try:
        return len(bytes(payload)) if not hasattr(payload, "to_bytes") else len(payload.to_bytes())
    except (TypeError, ValueError):
        return -1


def _requester(payload: Any) -> str:
    """The sender named in a payload's header, if the header at least decodes; else "?"."""
    try:
        raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
        envelope = msgspec.msgpack.decode(raw, type=p.Envelope)
        return msgspec.msgpack.decode(bytes(envelope.header), type=p.Header).sender
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError):
        return "?"
