"""The operator's views of :class:`groundstation.state.GcsState`: a plain line per second, and a rich live layout.

rich is imported only by the live view (``run_dashboard`` and its helpers), so ``--plain`` runs without it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
import numpy.typing as npt

from groundstation.px4 import SEVERITY_NAMES
from groundstation.state import GcsState, StatusText

if TYPE_CHECKING:
    from groundstation.latent_view import LatentDecoder
    from groundstation.monitor import Monitor

_COMPONENT_NAMES = {1: "autopilot", 191: "onboard"}


def _f(value: float, fmt: str = ".2f", unit: str = "") -> str:
    return f"{value:{fmt}}{unit}" if math.isfinite(value) else "-"


def _age(value: float) -> str:
    return f"{value:.1f}s" if math.isfinite(value) else "never"


class LatentCache:
    """Decodes the newest latent once (not on every redraw) and keeps its top view.

    Args:
        decoder: the decoder, or None (then only the latent's arrival is shown).
        mode: "max" (over z) or "slab" (the vehicle's slab).
    """

    def __init__(self, decoder: LatentDecoder | None, mode: str = "max") -> None:
        self.decoder = decoder
        self.mode = mode
        self.top: npt.NDArray[np.float32] | None = None
        self.error = ""
        self._decoded_time: float | None = None
        self._mode_decoded = mode

    def update(self, state: GcsState) -> npt.NDArray[np.float32] | None:
        """Returns the top view of the newest latent (decoding it if it is new), None without one."""
        from groundstation.latent_view import top_view

        if self.decoder is None or state.latent is None:
            return None
        if state.latent_time_s != self._decoded_time or self.mode != self._mode_decoded:
            self._decoded_time = state.latent_time_s
            self._mode_decoded = self.mode
            try:
                self.top = top_view(self.decoder.decode(state.latent), self.mode)
                self.error = ""
            except ValueError as exc:
                # A corrupted latent must not take the display down; say so instead.
                self.error = str(exc)
                self.top = None
        return self.top

    def toggle(self) -> None:
        """Switches between max-over-z and the vehicle's slab."""
        self.mode = "slab" if self.mode == "max" else "max"


def _link_word(heartbeats: int, connected: bool) -> str:
    return "ok" if connected else ("LOST" if heartbeats else "waiting")


def statustext_line(st: StatusText) -> str:
    """One STATUSTEXT as a log line: ``[onboard WARNING] brake-and-hover: LIDAR_STALE``."""
    who = _COMPONENT_NAMES.get(st.component, f"comp{st.component}")
    return f"[{who} {SEVERITY_NAMES.get(st.severity, str(st.severity))}] {st.text}"


def plain_line(
    state: GcsState, elapsed_s: float, latent: LatentCache | None = None, now: float | None = None
) -> str:
    """The ``--plain`` status line, printed once a second.

    Args:
        state: the state.
        elapsed_s: seconds since the station started (the line's time stamp).
        latent: the latent cache (for the occupied fraction of the decoded view).
        now: local monotonic time for ages and rates (``state.clock()`` when None).
    """
    t = state.clock() if now is None else now
    ap = f"AP {_link_word(state.autopilot.heartbeats, state.autopilot_connected(t))} {_age(state.autopilot.age_s(t))}"
    ob = f"OB {_link_word(state.onboard.heartbeats, state.onboard_connected(t))} {_age(state.onboard.age_s(t))}"
    e, n, u = state.position_enu_m
    parts = [
        f"t={elapsed_s:6.1f}s",
        ap,
        ob,
        f"mode={state.mode or '-'}",
        f"armed={int(state.armed)}",
        f"landed={state.landed_state_name}",
        f"enu=({_f(e)},{_f(n)},{_f(u)})m",
        f"v={_f(state.speed_m_s)}m/s",
        f"rpy=({_f(math.degrees(state.roll_rad), '.0f')},{_f(math.degrees(state.pitch_rad), '.0f')},"
        f"{_f(math.degrees(state.yaw_rad), '.0f')})deg",
        f"bat={_f(state.battery_remaining_pct, '.0f')}% {_f(state.battery_voltage_v, '.1f')}V",
        f"sp={state.setpoint_rate_hz(t):.0f}Hz",
    ]
    if state.health:
        parts.append(
            f"lidar_age={_f(state.health_value('lidar_age'))} state_age={_f(state.health_value('state_age'))}"
            f" dl_miss={_f(state.health_value('dl_miss'), '.0f')} scans={_f(state.health_value('scans'), '.0f')}"
            f" fault={_f(state.health_value('fault'), '.0f')}"
        )
        gi = state.goal_index
        parts.append(f"goal={gi if gi is not None else '-'} dist={_f(state.goal_distance_m)}m")
    if state.latent is not None:
        occ = ""
        if latent is not None:
            top = latent.update(state)
            if top is not None:
                occ = f" occ={100.0 * float(np.mean(top >= 0.5)):.0f}%"
        parts.append(f"latent age={_age(state.latent_age_s(t))} n={state.latents_received}{occ}")
    return " ".join(parts)


# ---------------------------------------------------------------------------------------- rich view


def _vehicle_table(state: GcsState, now: float) -> Any:
    from rich.table import Table

    tab = Table.grid(padding=(0, 1))
    tab.add_column(style="bold cyan", justify="right")
    tab.add_column()
    e, n, u = state.position_enu_m
    ve, vn, vu = state.velocity_enu_m_s
    mode_style = "bold green" if state.mode == "OFFBOARD" else "bold yellow"
    tab.add_row("mode", f"[{mode_style}]{state.mode or '-'}[/]")
    tab.add_row("armed", "[bold red]ARMED[/]" if state.armed else "disarmed")
    tab.add_row("landed", state.landed_state_name)
    tab.add_row("pos ENU", f"{_f(e)}  {_f(n)}  {_f(u)} m")
    tab.add_row("vel ENU", f"{_f(ve)}  {_f(vn)}  {_f(vu)} m/s  (|v| {_f(state.speed_m_s)})")
    tab.add_row(
        "att r/p/y",
        f"{_f(math.degrees(state.roll_rad), '.1f')}  {_f(math.degrees(state.pitch_rad), '.1f')}  "
        f"{_f(math.degrees(state.yaw_rad), '.1f')} deg",
    )
    tab.add_row(
        "battery",
        f"{_f(state.battery_remaining_pct, '.0f')} %  {_f(state.battery_voltage_v, '.2f')} V  "
        f"{_f(state.battery_current_a, '.1f')} A",
    )
    tab.add_row("setpoints", f"{state.setpoint_rate_hz(now):.0f} Hz (ATTITUDE_TARGET)")
    return tab


def _link_table(state: GcsState, now: float) -> Any:
    from rich.table import Table

    tab = Table.grid(padding=(0, 1))
    tab.add_column(style="bold cyan", justify="right")
    tab.add_column()
    for name, link, ok in (
        ("autopilot 1/1", state.autopilot, state.autopilot_connected(now)),
        ("onboard 1/191", state.onboard, state.onboard_connected(now)),
    ):
        flag = "[green]OK[/]" if ok else ("[red]LOST[/]" if link.heartbeats else "[dim]waiting[/]")
        tab.add_row(name, f"{flag} heartbeat {_age(link.age_s(now))} ago, {link.messages} msgs")
    return tab


def _onboard_table(state: GcsState, now: float) -> Any:
    from rich.table import Table

    tab = Table.grid(padding=(0, 1))
    tab.add_column(style="bold cyan", justify="right")
    tab.add_column()
    if not state.health:
        tab.add_row("health", "[dim]no NAMED_VALUE_FLOAT from the onboard computer yet[/]")
        return tab
    for name in sorted(state.health):
        h = state.health[name]
        tab.add_row(name, f"{h.value:.3f}  [dim]({_age(now - h.time_s)} ago)[/]")
    gi = state.goal_index
    tab.add_row("goal", f"{gi if gi is not None else '-'}  distance {_f(state.goal_distance_m)} m")
    return tab


def _latent_panel(state: GcsState, cache: LatentCache, now: float) -> Any:
    from rich.panel import Panel
    from rich.text import Text

    from groundstation.latent_view import render_rich

    title = f"latent top view ({cache.mode})"
    if state.latent is None:
        return Panel(Text("no latent (DEBUG_FLOAT_ARRAY 'latent') yet", style="dim"), title=title)
    if cache.decoder is None:
        return Panel(
            Text(f"latent received {_age(state.latent_age_s(now))} ago; no decoder (--decoder)"), title=title
        )
    top = cache.update(state)
    if top is None:
        return Panel(Text(f"cannot decode: {cache.error}", style="red"), title=title)
    body = render_rich(top)
    ext_x, ext_y = cache.decoder.info.extent_m
    body.append(f"\nN up, {ext_x:.1f} x {ext_y:.1f} m, age {_age(state.latent_age_s(now))}", style="dim")
    return Panel(body, title=title)


def _messages_panel(state: GcsState, events: list[tuple[float, str]], rows: int = 10) -> Any:
    from rich.panel import Panel
    from rich.text import Text

    out = Text()
    lines: list[tuple[str, str]] = []
    for st in list(state.statustexts)[-rows:]:
        style = "red" if st.severity <= 3 else ("yellow" if st.severity == 4 else "")
        lines.append((statustext_line(st), style))
    for _, ev in events[-4:]:
        lines.append((f"[command] {ev}", "bold magenta"))
    for i, (text, style) in enumerate(lines):
        out.append(text, style=style)
        if i + 1 < len(lines):
            out.append("\n")
    return Panel(out, title="STATUSTEXT and commands")


def dashboard(mon: Monitor, cache: LatentCache, now: float, elapsed_s: float) -> Any:
    """Builds the rich renderable of the live view."""
    from rich.console import Group
    from rich.layout import Layout
    from rich.panel import Panel

    state = mon.state
    layout = Layout()
    layout.split_column(Layout(name="top", size=4), Layout(name="main"), Layout(name="bottom", size=12))
    rec = f"recording {mon.tlog.path} ({mon.tlog.frames} frames)" if mon.tlog else "not recording"
    layout["top"].update(
        Panel(
            _link_table(state, now),
            title=f"latentpilot-gcs  {elapsed_s:.0f} s  {rec}",
            subtitle="a arm  t takeoff  o offboard  h hold  l land  r rtl  D disarm  v view  q quit",
        )
    )
    layout["main"].split_row(Layout(name="left"), Layout(name="right", ratio=1))
    layout["left"].update(
        Group(
            Panel(_vehicle_table(state, now), title="vehicle"),
            Panel(_onboard_table(state, now), title="onboard"),
        )
    )
    layout["right"].update(_latent_panel(state, cache, now))
    layout["bottom"].update(_messages_panel(state, list(mon.events)))
    return layout


def run_dashboard(
    mon: Monitor,
    cache: LatentCache,
    script_step: Callable[[Monitor, float], None],
    stop: threading.Event,
    duration_s: float | None,
    read_keys: Callable[[int | None], str],
    cbreak: Callable[[TextIO], AbstractContextManager[int | None]],
    refresh_hz: float = 4.0,
) -> None:
    """Runs the live view until ``stop``, ``q`` or ``duration_s``; keys send operator commands.

    Args:
        mon: the monitor (polled here).
        cache: the latent cache.
        script_step: scripted commands (called every loop).
        stop: set by the signal handlers.
        duration_s: stop after this long (None: run until q or a signal).
        read_keys: returns the keys pressed since the last call, given the cbreak fd.
        cbreak: context manager putting stdin into cbreak mode.
        refresh_hz: redraws per second.
    """
    import sys

    from rich.console import Console
    from rich.live import Live

    from groundstation.monitor import KEYS

    console = Console()
    start = time.monotonic()
    with cbreak(sys.stdin) as fd, Live(console=console, screen=True, auto_refresh=False) as live:
        next_draw = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            mon.poll(0.02)
            script_step(mon, now)
            for key in read_keys(fd):
                if key == "q":
                    stop.set()
                elif key == "v":
                    cache.toggle()
                elif key in KEYS:
                    try:
                        mon.command(KEYS[key])
                    except ValueError as exc:
                        mon.events.append((now, f"{KEYS[key]}: not sent: {exc}"))
            if now >= next_draw:
                next_draw = now + 1.0 / refresh_hz
                live.update(dashboard(mon, cache, now, now - start), refresh=True)
