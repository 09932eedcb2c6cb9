"""The Operate tab of one browser: take control, pick-and-place, disturbance, stop, controller, tuning.

Every element here is per browser (`client.gui`, nested in the shared tab), because what differs between
browsers is exactly this: the typed token, the lock state, the half-typed tuning. A browser that does not
hold the control lease sees every control disabled (viser refuses events from disabled elements, and every
command checks the lease again). Commands call the same `Service` methods as the REST routes, with the
REST request models (server.schemas) checking the values, so the same refusals apply with the same words.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import viser
from pydantic import ValidationError

from server.errors import ServiceError
from server.schemas import ControllerIn, DisturbanceIn, JobIn, TuningIn
from server.security import Security
from server.service import Service
from umm_engine.control.presets import CONTROLLER_NAMES, available
from web.lease import Locked, OperatorSession

#: Every field any controller can tune (the running controller shows its own; the others are hidden).
TUNABLE = ("Q", "R", "P", "Np", "Nc", "K_fbi", "K_pi", "u_max", "Qz")
_INTS = ("Np", "Nc")


def fmt_value(v: object) -> str:
    """A tuning value as typed in its field: vectors comma-separated, 6 significant digits."""
    if v is None:
        return ""
    if isinstance(v, (list, tuple)):
        return ", ".join(f"{float(x):.6g}" for x in v)
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def parse_value(field: str, text: str) -> object:
    """The typed text of a tuning field -> the REST body's value (ValueError naming the field)."""
    parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
    try:
        if field in _INTS:
            if len(parts) != 1:
                raise ValueError
            return int(parts[0])
        return [float(p) for p in parts]
    except ValueError:
        kind = "one integer" if field in _INTS else "numbers separated by commas"
        raise ValueError(f"{field} = {text!r}: must be {kind}") from None


def _presets(controller: str, running: str | None = None) -> tuple[str, ...]:
    """The presets a controller accepts, and the running one (a retuned preset is named e.g. 'ours+tuned')."""
    names = tuple(available().get(controller, ()))
    return names + ((running,) if running and running not in names else ()) or ("ours",)


def invalid(exc: ValidationError) -> str:
    """The first error of a request model, worded as the REST API words it ('moves[0].p_s_target = 0.5: ...')."""
    e = exc.errors()[0]
    where = ""
    for part in e.get("loc", ()):
        where += f"[{part}]" if isinstance(part, int) else (f".{part}" if where else str(part))
    return f"{where or 'value'} = {e.get('input')!r}: {e.get('msg', 'invalid')}"


def describe_unstable(exc: ServiceError) -> str:
    """A 409 'unstable' refusal with its worst points and modes, as markdown."""
    lines = [f"**Refused** ({exc.status}): {exc.message}"]
    bad = exc.extra.get("unstable") or []
    worst = sorted(bad, key=lambda b: -(b.get("spectral_radius") or 0.0))[:3]
    for b in worst:
        modes = ", ".join(
            f"|z| {m['abs']:.4f}" + (f" at {m['frequency_hz']:.2f} Hz" if m.get("frequency_hz") else "")
            for m in (b.get("modes") or [])[:3]
        )
        lines.append(f"- p_s = {b['p_s_ref']:+.3f} m: rho = {b['spectral_radius']:.5f}; unstable modes {modes}")
    return "\n".join(lines)


class OperatePanel:
    """The Operate controls of one browser client, under the shared tab `tab` (a server container)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        tab,
        service: Service,
        security: Security,
        session: OperatorSession,
        on_lock_change: Callable[[], None],
    ) -> None:
        self.client, self.svc, self.session = client, service, session
        self._sec = security
        self._on_lock_change = on_lock_change
        self._busy = threading.Lock()
        self._checked: dict | None = None  #: the tuning changes last found stable (Apply enables for exactly these)
        self._shown_tuning: tuple | None = None
        gui = client.gui
        with tab:
            with gui.add_folder("Control", order=10):
                self.token = gui.add_text("token", "", hint="the service token: UMM_TOKEN, or the file DATA_DIR/token")
                self.holder = gui.add_text("your name", "console", hint="shown to everyone while you hold control")
                self.take = gui.add_button("Take control", icon=viser.Icon.LOCK_OPEN)
                self.release = gui.add_button("Release control", icon=viser.Icon.LOCK, disabled=True)
                self.lock_note = gui.add_markdown("*Locked: viewing only. Enter the token and take control.*")
                self._watch(service)
            with gui.add_folder("Pick and place", order=11):
                self.targets = gui.add_text(
                    "targets p_s (m)",
                    "0.2, -0.15",
                    disabled=True,
                    hint="one or more slider targets, comma-separated, within +-0.295 m",
                )
                self.dwell = gui.add_number("dwell (s)", 0.5, min=0.0, max=3600.0, step=0.1, disabled=True)
                self.speed = gui.add_number("max speed (m/s)", 0.3, min=0.01, max=0.3, step=0.01, disabled=True)
                self.go = gui.add_button("Go", icon=viser.Icon.PLAYER_PLAY, color="green", disabled=True)
                self.stop = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, color="red", disabled=True)
                self.ack = gui.add_button(
                    "Acknowledge alarm",
                    icon=viser.Icon.ALERT_TRIANGLE,
                    disabled=True,
                    hint="once the alarm's cause is gone: jobs are accepted again",
                )
            with gui.add_folder("Disturbance", order=12):
                self.pendulum = gui.add_dropdown("pendulum", ("1", "2"), initial_value="1", disabled=True)
                self.torque = gui.add_number("torque (N m)", 0.5, min=-3.0, max=3.0, step=0.05, disabled=True)
                self.duration = gui.add_number("duration (s)", 0.1, min=0.01, max=5.0, step=0.01, disabled=True)
                self.pulse = gui.add_button("Pulse", icon=viser.Icon.BOLT, disabled=True)
            with gui.add_folder("Controller", order=13):
                info = service.controller()
                self.ctrl = gui.add_dropdown(
                    "controller", CONTROLLER_NAMES, initial_value=str(info["name"]), disabled=True
                )
                self.preset = gui.add_dropdown(
                    "preset",
                    _presets(str(info["name"]), str(info["preset"])),
                    initial_value=str(info["preset"]),
                    disabled=True,
                )
                self.switch = gui.add_button("Switch controller", icon=viser.Icon.SWITCH_HORIZONTAL, disabled=True)
            with gui.add_folder("Tuning", order=14):
                self.tuning_note = gui.add_markdown("")
                self.fields = {f: gui.add_text(f, "", visible=False, disabled=True) for f in TUNABLE}
                self.check = gui.add_button("Check stability", icon=viser.Icon.CHECKLIST, disabled=True)
                self.apply = gui.add_button("Apply", icon=viser.Icon.CHECK, disabled=True)
                self.check_note = gui.add_markdown("")
            self.result = gui.add_markdown("", order=15)
        self.controls = [
            self.targets,
            self.dwell,
            self.speed,
            self.go,
            self.stop,
            self.ack,
            self.pendulum,
            self.torque,
            self.duration,
            self.pulse,
            self.ctrl,
            self.preset,
            self.switch,
            self.check,
            *self.fields.values(),
        ]
        self._wire()
        self.sync_tuning(service.tuning())
        self.refresh_lock()

    # ------------------------------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        self.take.on_click(lambda _: self._take())
        self.release.on_click(lambda _: self._release())
        self.go.on_click(lambda _: self._command("pick-and-place", self._go))
        self.stop.on_click(lambda _: self._command("stop", self._stop))
        self.ack.on_click(lambda _: self._command("acknowledge alarm", self._ack))
        self.pulse.on_click(lambda _: self._command("disturbance", self._pulse))
        self.switch.on_click(lambda _: self._command("switch controller", self._switch))
        self.check.on_click(lambda _: self._command("stability check", self._check))
        self.apply.on_click(lambda _: self._command("apply tuning", self._apply))
        self.ctrl.on_update(lambda _: self._presets_for(self.ctrl.value))
        for field in self.fields.values():
            field.on_update(lambda _: self._invalidate())

    def _watch(self, service: Service) -> None:
        """Lock the controls for good on a watcher (umm serve --read-only: another engine drives the robot)."""
        self.watch_only = bool(getattr(service.config, "read_only", False))
        if self.watch_only:
            self.take.disabled = True
            self.lock_note.content = (
                f"**Watching only:** this engine follows robot "
                f"*{service.config.robot}*, driven by another engine; no control here."
            )

    def rebind(self, service: Service, security: Security) -> None:
        """Operate another robot of the fleet (the console's robot selector): its lease must be taken anew."""
        self.session.rebind(security)
        self.svc, self._sec = service, security
        self._checked = self._shown_tuning = None
        self.lock_note.content = f"*Robot {service.robot}: viewing only. Enter the token and take control.*"
        self._watch(service)
        self.refresh_lock()
        self.sync_tuning(service.tuning())

    def _say(self, text: str) -> None:
        self.result.content = text

    # ------------------------------------------------------------------------------------------ lease
    def _take(self) -> None:
        if self.watch_only:
            return  # the button is disabled; a scripted client pressing it anyway gets nothing
        try:
            lease = self.session.take(self.token.value, self.holder.value)
        except ServiceError as exc:
            self.lock_note.content = f"**Not unlocked:** {exc.message}"
            return
        self.token.value = ""  # do not leave it on screen
        self.lock_note.content = f"**You hold control** as *{lease.holder}* (renewed while this page is open)."
        self.refresh_lock()
        self._on_lock_change()

    def _release(self) -> None:
        self.session.release()
        self.lock_note.content = "*Released: viewing only.*"
        self.refresh_lock()
        self._on_lock_change()

    def refresh_lock(self) -> None:
        """Enable the controls iff this browser holds the lease."""
        holding = self.session.holding and not self.watch_only
        with self.client.atomic():
            for h in self.controls:
                h.disabled = not holding
            self.apply.disabled = not holding or self._checked is None
            self.take.disabled = holding or self.watch_only
            self.token.disabled = holding
            self.holder.disabled = holding
            self.release.disabled = not holding
            if not holding and self.lock_note.content.startswith("**You hold"):
                self.lock_note.content = "*Control lost (the lease expired or was released): viewing only.*"

    # ------------------------------------------------------------------------------------------ commands
    def _command(self, what: str, action: Callable[[], str]) -> None:
        """Run one command: lease check, then the service; the outcome (or the refusal) shown to this browser."""
        if not self._busy.acquire(blocking=False):
            self._say(f"*{what}: still busy with the previous command*")
            return
        try:
            self.session.authorize()
            self._say(f"*{what}...*")
            self._say(action())  # this thread runs SCHED_FIFO below the loop (server.realtime.service_priority)
        except Locked as exc:
            self._say(f"**{what} refused:** {exc}")
            self.refresh_lock()
        except ValidationError as exc:
            self._say(f"**{what} refused (422):** {invalid(exc)}")
        except ValueError as exc:
            self._say(f"**{what} refused (422):** {exc}")
        except ServiceError as exc:
            self._say(
                describe_unstable(exc)
                if exc.extra.get("unstable")
                else f"**{what} refused ({exc.status}, {exc.field}):** {exc.message}"
            )
        finally:
            self._busy.release()

    def _lease_id(self) -> str | None:
        """This browser's lease id: the engine loop checks it again when it applies the change."""
        lease = self.session.lease
        return None if lease is None else lease.lease_id

    def _go(self) -> str:
        targets = [t for t in self.targets.value.replace(";", ",").split(",") if t.strip()]
        if not targets:
            raise ValueError("targets: give at least one slider target in m, e.g. 0.2, -0.15")
        try:
            values = [float(t) for t in targets]
        except ValueError:
            raise ValueError(f"targets = {self.targets.value!r}: must be numbers in m, comma-separated") from None
        body = JobIn(
            name=f"console ({self.session.lease.holder if self.session.lease else 'console'})",
            moves=[
                {"p_s_target": v, "dwell_s": float(self.dwell.value), "max_speed": float(self.speed.value)}
                for v in values
            ],
        )
        job = self.svc.submit_job([m.model_dump() for m in body.moves], body.name, self._lease_id())
        return f"Job **{job['id']}** queued: {len(values)} move(s) to " + ", ".join(f"{v:+.3f} m" for v in values)

    def _stop(self) -> str:
        out = self.svc.stop()
        return f"**Stopped**: jobs cancelled, slider holding at {out['hold_p_s']:+.4f} m"

    def _ack(self) -> str:
        out = self.svc.ack_alarm(self._lease_id())
        return f"**Alarm acknowledged:** {out['acknowledged']}; jobs are accepted again"

    def _pulse(self) -> str:
        body = DisturbanceIn(
            pendulum=int(self.pendulum.value), torque=float(self.torque.value), duration_s=float(self.duration.value)
        )
        out = self.svc.disturb(body.pendulum, body.torque, body.duration_s, self._lease_id())
        return f"Pulse of {out['torque']:+.3g} N m for {out['duration_s']:.3g} s on pendulum {out['pendulum']}"

    def _switch(self) -> str:
        body = ControllerIn(name=self.ctrl.value, preset=self.preset.value)
        t0 = time.perf_counter()
        info = self.svc.set_controller(body.name, body.preset, body.policy, self._lease_id())
        self.sync_tuning(self.svc.tuning())
        return (
            f"Running **{info['name']} / {info['preset']}**: max spectral radius "
            f"{info['max_spectral_radius']:.6f} over {info['grid_points']} slider positions "
            f"(designed and checked in {time.perf_counter() - t0:.2f} s)"
        )

    # ------------------------------------------------------------------------------------------ tuning
    def _changes(self) -> dict[str, object]:
        """The fields whose text differs from the running values, parsed and checked by the REST model."""
        current = self.svc.tuning()
        changes: dict[str, object] = {}
        for f in current["fields"]:
            text = self.fields[f].value.strip()
            if text and text != fmt_value(current["values"].get(f)):
                changes[f] = parse_value(f, text)
        if not changes:
            raise ValueError("no tuning field differs from the running values; edit one first")
        return TuningIn(**changes).model_dump(exclude_unset=True)

    def _check(self) -> str:
        changes = self._changes()
        self._checked = None
        self.check_note.content = f"*Checking {', '.join(changes)} at every slider position (a design each)…*"
        try:
            report = self.svc.tune(changes, dry_run=True)
        except ServiceError as exc:
            self.check_note.content = describe_unstable(exc) if exc.extra.get("unstable") else exc.message
            self.refresh_lock()
            raise
        rho = report["check"]["max_spectral_radius"]
        self._checked = changes
        self.check_note.content = (
            f"**Stable** with {', '.join(changes)} changed: max closed-loop spectral radius "
            f"**{rho:.6f}** < 1 at all {len(report['check']['p_s_ref'])} slider positions. "
            "Apply to switch it in (bumplessly)."
        )
        self.refresh_lock()
        return f"Checked: max spectral radius {rho:.6f} (not applied yet)"

    def _apply(self) -> str:
        changes = self._changes()
        if changes != self._checked:
            self._checked = None
            self.refresh_lock()
            raise ValueError("the fields changed since the last check: check them again first")
        report = self.svc.tune(changes, dry_run=False, lease_id=self._lease_id())
        self._checked = None
        self.sync_tuning(self.svc.tuning())
        self.check_note.content = ""
        return f"Applied {', '.join(changes)}: max spectral radius {report['check']['max_spectral_radius']:.6f}"

    def _invalidate(self) -> None:
        if self._checked is not None:
            self._checked = None
            self.apply.disabled = True
            self.check_note.content = "*Values changed: check them before applying.*"

    def _presets_for(self, controller: str, running: str | None = None) -> None:
        self.preset.options = _presets(controller, running)

    def sync_tuning(self, tuning: dict) -> None:
        """Show the running controller's tunable fields and values (when they changed)."""
        key = (tuning["controller"], tuning["preset"], repr(tuning["values"]))
        if key == self._shown_tuning:
            return
        self._shown_tuning = key
        self._checked = None
        with self.client.atomic():
            for f, handle in self.fields.items():
                handle.visible = f in tuning["fields"]
                handle.value = fmt_value(tuning["values"].get(f))
            rho = tuning["max_spectral_radius"]
            self.tuning_note.content = (
                f"Running **{tuning['controller']} / {tuning['preset']}**, max spectral radius {rho:.6f}"
                if rho is not None and math.isfinite(rho)
                else f"Running **{tuning['controller']} / {tuning['preset']}**"
            )
            self.ctrl.value = tuning["controller"]
            self._presets_for(tuning["controller"], tuning["preset"])
            self.preset.value = tuning["preset"]
        self.refresh_lock()
