"""`intap tool-estimator`: knowing the tool without being told, as a Zenoh service around `LiveToolEstimator`.

Listens to `robot/ft`, `robot/pose`, `robot/gripper` (judged by their times, `shared.clock`: an outlier is
rejected and counted, a restart of the robot's clock starts the estimate afresh) and `teach/state`; publishes
the estimated tool on `robot/tool` (`source: "estimated"`, with `mass_std`, `com_std` and `t`, the time from
which the payload holds) whenever a payload is known well enough or changed, and again every second for late
joiners.

Two publishers on `robot/tool`: with `--publish auto` (default) the service publishes only while nobody
else announces a tool; when the cell announces its own (any `robot/tool` without `source: "estimated"`
within the last `ANNOUNCED_GRACE_S`), it only cross-checks: its health reports the announced tool, the
estimate and their recognition distance, and a disagreement is logged. For its first `ANNOUNCED_GRACE_S`
it only listens (a cell re-announces its tool at least that often). `--publish always|never` force it.

Queryables (namespace-relative):
- `tool/current` `{}` -> the current estimate, its recognition, the calibration state, the mode;
- `tool/calibrate` `{timeout_s?: 60 (0.1..600)}` -> answered when the calibration motion has determined the tool and
  the sensor bias from still poses alone (`{name, mass, com, mass_std, com_std, bias, bias_std, ...}`),
  or an error `not_identifiable` saying what is missing; the person (or the simulated one, scenario
  `calibrate`) holds the tool still in a few orientations tilted in two directions meanwhile;
- `tool/name` `{name}` -> the unknown tool in use is added to the registry under that name and published
  with it (`{ok: true, tool}`); an error if there is no estimate, it is known already, or the name is taken.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from services.tool_estimator.core import EstimatorConfig, LiveToolEstimator
from services.tool_estimator.registry import MAX_DISTANCE, UNKNOWN, default_path, load_registry
from shared import keys
from shared.service import QueryError, Responder, Service
from shared.session import SessionSettings, settings_from_args

#: the cell counts as announcing its tool while its last announcement is younger than this (s, wall time)
ANNOUNCED_GRACE_S = 3.0
#: the estimate is announced again this often (s, wall time), for late joiners
REANNOUNCE_S = 1.0


class ToolEstimatorService(Service):
    """Estimates the tool below the FT sensor from the wrench and publishes it on robot/tool."""

    name = "tool-estimator"
    tick_period = 0.1

    def __init__(self, settings: SessionSettings | None = None, registry: Path | None = None,
                 publish: str = "auto", config: EstimatorConfig | None = None) -> None:
        super().__init__(settings)
        if publish not in ("auto", "always", "never"):
            raise ValueError(f"--publish must be auto, always or never, got {publish!r}")
        self.publish_mode = publish
        self.registry_path = default_path() if registry is None else Path(registry)
        self.estimator = LiveToolEstimator(load_registry(self.registry_path), self.registry_path, config)
        self._announced: dict[str, Any] | None = None
        self._announced_at = -1e9
        self._disagree_logged: str | None = None
        self._last_msg: dict[str, Any] | None = None
        self._last_sent = -1e9
        self._calibrating: tuple[Responder, float] | None = None
        self._up_since = time.monotonic()

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--registry", type=Path, help="tool registry JSON (default $INTAP_DATA/tools.json)")
        parser.add_argument("--publish", choices=("auto", "always", "never"), default="auto",
                            help="publish robot/tool: auto (only while the cell announces none), always, never")
        parser.add_argument("--no-gripper", action="store_true", help="the robot has no gripper stream")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ToolEstimatorService:
        return cls(settings_from_args(args), args.registry, args.publish, EstimatorConfig(gripper=not args.no_gripper))

    def setup(self) -> None:
        self._up_since = time.monotonic()
        self.subscribe(keys.ROBOT_FT, self._on_ft, time_checked=True)
        self.subscribe(keys.ROBOT_POSE, self._on_pose, time_checked=True)
        if self.estimator.config.gripper:
            self.subscribe(keys.ROBOT_GRIPPER, self._on_gripper, time_checked=True)
        self.subscribe(keys.TEACH_STATE, self._on_state)
        self.subscribe(keys.ROBOT_TOOL, self._on_tool, remote_only=True)
        self.queryable(keys.TOOL_CURRENT, lambda args, key: self._state())
        self.queryable(keys.TOOL_CALIBRATE, self._on_calibrate, deferred=True, acts=True)
        self.queryable(keys.TOOL_NAME, self._on_name, acts=True)

    # ---- inputs ------------------------------------------------------------------------------------------
    def _on_ft(self, msg: dict[str, Any]) -> None:
        self.estimator.push_ft(msg["t"], msg["f"], msg["tau"])

    def _on_pose(self, msg: dict[str, Any]) -> None:
        self.estimator.push_pose(msg["t"], msg["p"], msg["q"])

    def _on_gripper(self, msg: dict[str, Any]) -> None:
        self.estimator.push_gripper(msg["t"], msg["width"], msg["status"])

    def on_clock_restart(self) -> None:
        """The estimate and its windows are of the old time line: start afresh (the registry stays)."""
        old = self.estimator
        self.estimator = LiveToolEstimator(old.registry, old.registry_path, old.config, old.bias_prior)
        if self._calibrating is not None:
            self._calibrating[0].fail("restarted", "the robot's clock restarted during the calibration: start it again")
            self._calibrating = None

    def _on_state(self, msg: dict[str, Any]) -> None:
        self.estimator.set_recording(bool(msg["recording"]), float(msg["t"]))

    def _on_tool(self, msg: dict[str, Any]) -> None:
        if msg.get("source") == "estimated":
            return  # another estimator: not the cell's own announcement
        msg.pop("_key", None)
        self._announced, self._announced_at = msg, time.monotonic()

    # ---- queries -----------------------------------------------------------------------------------------
    def _on_calibrate(self, args: dict[str, Any], key: str, responder: Responder) -> None:
        if self._calibrating is not None:
            raise QueryError("busy", "a calibration is already under way")
        timeout = args.get("timeout_s", 60.0)  # in [0.1, 600] s (schema.QUERY_ARGS)
        self.estimator.start_calibration()
        self._calibrating = (responder, time.monotonic() + timeout)
        self.log.info("calibration started: hold the tool still in a few orientations, tilted in two directions")

    def _on_name(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        name = args["name"]
        if not name.strip():
            raise QueryError("bad_request", "tool/name needs a name that is not blank")
        try:
            msg = self.estimator.name_current(name)
        except ValueError as e:
            raise QueryError("bad_request", str(e)) from None
        self._send(msg, force=True)
        return {"ok": True, "tool": msg}

    def _state(self) -> dict[str, Any]:
        out = {**self.estimator.summary(), "mode": self._mode()}
        if self._announced is not None and self._mode() == "cross-check":
            out["announced"] = self._announced
            d = self.estimator.agreement(self._announced)
            out["agreement"] = None if d is None else round(d, 2)
        return out

    def health_details(self) -> dict[str, Any]:
        return self._state()

    # ---- the loop ------------------------------------------------------------------------------------------
    def _mode(self) -> str:
        """publish; cross-check (the cell announces its tool, or --publish never); listening (auto, just
        started: whether the cell announces is not known yet)."""
        if self.publish_mode == "never":
            return "cross-check"
        if self.publish_mode == "always":
            return "publish"
        now = time.monotonic()
        if now - self._announced_at < ANNOUNCED_GRACE_S:
            return "cross-check"
        return "listening" if now - self._up_since < ANNOUNCED_GRACE_S else "publish"

    def on_tick(self) -> None:
        self.drain()
        for msg in self.estimator.update():
            self.log.info("tool from t=%.2f: %s %.3f +- %.3f kg", msg["t"], msg["name"], msg["mass"], msg["mass_std"])
            if msg["name"] == UNKNOWN:
                self.log.info("an unknown tool: name it with `intap tool name NAME` to add it to the registry")
            self._send(msg, force=True)
        if self._last_msg is not None and time.monotonic() - self._last_sent >= REANNOUNCE_S:
            self._send(self._last_msg)
        self._check_announced()
        self._calibration_tick()

    def _send(self, msg: dict[str, Any], force: bool = False) -> None:
        self._last_msg = msg
        if self._mode() != "publish":
            return
        if force or time.monotonic() - self._last_sent >= REANNOUNCE_S:
            self.publish(keys.ROBOT_TOOL, msg)
            self._last_sent = time.monotonic()

    def _check_announced(self) -> None:
        if self._announced is None or self._mode() != "cross-check":
            return
        d = self.estimator.agreement(self._announced)
        span = self.estimator.estimate()
        if d is None or span is None:
            return
        tag = f"{self._announced.get('name')}/{span.t_start}"
        if d > MAX_DISTANCE and self._disagree_logged != tag:
            self._disagree_logged = tag
            self.counters["crosscheck.disagree"] += 1
            self.log.warning("the cell announces %s (%.3f kg) but the wrench says %.3f +- %.3f kg (distance %.1f)",
                             self._announced.get("name"), self._announced["mass"], span.load.mass,
                             span.load.mass_std, d)

    def _calibration_tick(self) -> None:
        if self._calibrating is None:
            return
        responder, deadline = self._calibrating
        cal = self.estimator.calibration
        if cal is not None and cal.fit is not None:
            self._calibrating = None
            result = self.estimator.calibration_result()
            responder.reply(result)
            span = self.estimator.estimate()
            if span is not None:
                msg = self.estimator.message(span)
                span.published = msg
                self._send(msg, force=True)
            self.counters["calibrations"] += 1
        elif time.monotonic() > deadline:
            self._calibrating = None
            self.estimator.calibration = None
            responder.fail("not_identifiable", f"the calibration did not determine the tool: "
                           f"{cal.last_error if cal else 'no data'}")
            self.counters["calibrations_failed"] += 1

    def teardown(self) -> None:
        if self._calibrating is not None:
            self._calibrating[0].fail("stopped", "the tool estimator stopped during the calibration")
