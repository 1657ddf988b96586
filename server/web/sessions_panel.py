"""The panel's Sessions and Re-simulate folders: record the live loop, choose a
session, replay it in place of the live twin (play, speed, seek, leave) and re-run it
with other values, both runs' metrics side by side."""

from __future__ import annotations

import html
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from controller.params import PARAMS, STRATEGIES, ControllerParams
from controller.requests import SetMaster
from server.runtime.loop import command_dict
from server.runtime.loop_process import LoopProcess
from server.web.client_text import ClientText
from server.web.viser_loop import ViserLoop
from sessions.live import LiveRecording
from sessions.player import ConsolePlayer
from sessions.replay import SPEEDS

# A control the operator touched this recently is left alone by the re-synchronisation,
# so that it cannot overwrite a change whose request is still on its way.
OPERATOR_HOLD_S = 0.3
NO_SESSIONS = "(no sessions yet)"
NO_SESSION_CHOSEN = ("*Choose a session in Sessions (or replay one): its recorded values "
                     "show here to change.*")
AS_RECORDED = "as recorded"
# How often the panel re-reads the sessions directory for its list (s).
SESSION_LIST_PERIOD_S = 5.0
# The parameters the panel's re-simulation offers to change.
RESIM_PARAMS = ("beta_mN", "c_mN", "l_r")
DEFAULTS = ControllerParams()


def resim_label(name: str) -> str:
    """A re-simulation input's label: "beta (re-run, mN)" (not "beta (mN)" again: labels
    name the panel's inputs, and tests find them by it)."""
    bounds = PARAMS[name]
    return f"{bounds.symbol} (re-run{', ' + bounds.unit if bounds.unit else ''})"


def speed_label(speed: float) -> str:
    return f"{speed:g}x"


def hold_still_for_replay(loop: LoopProcess) -> None:
    """Stop the virtual master (and any preset) when a replay takes over the view: the
    operator no longer sees the live twin, so it must not keep moving."""
    status = loop.status
    if status.preset is not None or any(command_dict(status.master).values()):
        loop.request(SetMaster(0.0, 0.0, 0.0, source="replay"))


def resim_text(resim: dict[str, Any]) -> str:
    """The panel's account of the latest re-simulation: both runs' metrics side by side."""
    status = resim.get("status")
    if status == "running":
        return "re-simulating…"
    if status == "error":
        return f"**Re-simulation failed:** {resim.get('error')}"
    if status != "done" or not resim.get("original") or not resim.get("rerun"):
        return ""
    original, rerun = resim["original"], resim["rerun"]
    # The changes hold the strategy too, when one was asked for.
    what = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in (resim.get("changes") or {}).items())
    # A bare | ends a table cell (GitHub-flavoured markdown, as viser renders): \| is one.
    rows = [("strategy", "strategy", "{}"),
            ("mean \\|tau\\| (mN)", "mean_force_mN", "{:.0f}"),
            ("peak \\|tau\\| (mN)", "peak_force_mN", "{:.0f}"),
            ("theta1 range (rad)", "theta1_range_rad", "{:.3f}"),
            ("theta2 range (rad)", "theta2_range_rad", "{:.3f}"),
            ("mean RCM error (mm)", "mean_rcm_error_mm", "{:.3f}"),
            ("learning steps", "learning_steps", "{}")]
    lines = [f"**Re-run of {resim.get('session')}** ({what or 'nothing changed'})", "",
             "| | recorded | re-run |", "|---|---|---|"]
    for label, key, form in rows:
        def cell(metrics: dict[str, Any], key: str = key, form: str = form) -> str:
            value = metrics.get(key)
            return "–" if value is None else form.format(value)
        lines.append(f"| {label} | {cell(original)} | {cell(rerun)} |")
    if resim.get("identical"):
        lines.append("\nThe re-run reproduces every recorded sample exactly.")
    return "\n".join(lines)


# The panel's links, aligned with its markdown.
LINKS_STYLE = "font-size:0.875em;margin:0;padding:0 10px"


def session_links_html(session_id: str) -> str:
    """The chosen session's links: its MCAP file, and the comparison page with it as A
    (in a new tab: the panel is in the console page's frame)."""
    sid = html.escape(session_id, quote=True)
    return (f'<p style="{LINKS_STYLE}">'
            f'<a href="/api/sessions/{sid}/download" download="{sid}.mcap">Download '
            f'{sid}.mcap</a> · <a href="/compare?a={sid}" target="_blank" '
            f'rel="noopener">Compare with another session</a></p>')


def rerun_link_html(session_id: str) -> str:
    """The comparison page with a session and its latest re-run (a new tab)."""
    sid = html.escape(session_id, quote=True)
    return (f'<p style="{LINKS_STYLE}"><a href="/compare?a={sid}&amp;rerun=1" '
            f'target="_blank" rel="noopener">Compare with re-run</a>: every trace and '
            f'both runs\' metrics</p>')


@dataclass(frozen=True)
class SessionsView:
    """The sessions panel's inputs, read off viser's loop."""

    recording: dict[str, Any]  # LiveRecording.state()
    player: dict[str, Any]  # ConsolePlayer.state()
    labels: dict[str, str] | None  # the dropdown (label -> id), when re-listed
    # The session a re-simulation would run (the replayed one, else the chosen one) and
    # its recorded parameters, when the re-simulation inputs do not show them yet.
    resim_values: tuple[str, dict[str, Any]] | None = None


class SessionsPanel:
    """The sessions folders of the panel, built in `gui`'s current place.

    motion_controls, motion_groups: the panel's inputs that move the live twin, disabled
    (or hidden, for button groups, which viser cannot disable) during a replay.
    show_notice: shows a refusal in the panel (on viser's loop).
    server: the viser server, for the fields each browser has its own of (`ClientText`).
    Callbacks run on viser's threads and may block briefly; `show` runs on viser's loop.
    """

    def __init__(self, gui: Any, viser_loop: ViserLoop, loop: LoopProcess,
                 recording: LiveRecording, player: ConsolePlayer,
                 motion_controls: list[Any], motion_groups: list[Any],
                 show_notice: Callable[[str], None], server: viser.ViserServer) -> None:
        self.server = server
        self.viser = viser_loop
        self.loop = loop
        self.recording = recording
        self.player = player
        self.motion_controls = motion_controls
        self.motion_groups = motion_groups
        self.show_notice = show_notice
        self._session_labels: dict[str, str] = {}  # dropdown label -> session id
        self._sessions_listed_at = -math.inf
        self._timeline_touched_at = -math.inf
        self._speed_touched_at = -math.inf
        self._resim_filled_for: str | None = None
        self._delete_asked: str | None = None  # the session "Delete session…" asked for
        self._resim_busy = False
        self._build(gui)

    def _build(self, gui: Any) -> None:
        with gui.add_folder("Sessions") as folder:
            # Each browser types its own label: it is not sent to the others.
            self.record_label = ClientText(self.server, self.viser, folder,
                                           "recording label", folder.order + 0.5,
                                           hint="added to the file name (optional)")
            self.record_button = gui.add_button("Start recording",
                                                hint="record the live loop to MCAP")
            self.record_button.on_click(lambda event: self._session_action(
                lambda: self._toggle_recording(event.client)))
            self.record_md = gui.add_markdown("not recording")
            self.session_dropdown = gui.add_dropdown("session", (NO_SESSIONS,),
                                                     initial_value=NO_SESSIONS)
            self.replay_button = gui.add_button("Replay session", hint="show the chosen "
                                                "session instead of the live twin")
            self.replay_button.on_click(lambda event: self._session_action(
                self._start_replay))
            gui.add_button("Refresh list").on_click(
                lambda event: self._session_action(self._refresh_sessions))
            # Links, not buttons: a download and a new tab are the browser's to open.
            self.session_links = gui.add_html("", visible=False)
            self.delete_button = gui.add_button("Delete session…", hint="remove the "
                                                "chosen session's file (asks first)")
            self.delete_button.on_click(lambda event: self._session_action(
                self._ask_delete))
            self.delete_md = gui.add_markdown("", visible=False)
            self.delete_confirm = gui.add_button("Yes, delete it", color="red",
                                                 visible=False)
            self.delete_confirm.on_click(lambda event: self._session_action(self._delete))
            self.delete_cancel = gui.add_button("Keep it", visible=False)
            self.delete_cancel.on_click(lambda event: self._session_action(
                self._cancel_delete))
            self.replay_md = gui.add_markdown("", visible=False)
            self.replay_play = gui.add_button("Play replay", visible=False)
            self.replay_play.on_click(lambda event: self._session_action(
                self._toggle_play))
            self.replay_speed = gui.add_dropdown(
                "speed", tuple(speed_label(v) for v in SPEEDS),
                initial_value=speed_label(1.0), visible=False)
            self.replay_speed.on_update(self._speed_changed)
            # The replay's timeline, in twin time (sessions.timeline).
            self.replay_time = gui.add_slider("twin time (s)", 0.0, 1.0, 0.01, 0.0,
                                              visible=False)
            self.replay_time.on_update(self._timeline_changed)
            self.replay_leave = gui.add_button("Leave replay (back to live)", visible=False)
            self.replay_leave.on_click(lambda event: self._session_action(self.player.stop))

        with gui.add_folder("Re-simulate", expand_by_default=False):
            gui.add_markdown("Re-run the replayed (or chosen) session's operator inputs "
                             "with other values; the page overlays the re-run's |tau|.")
            self.resim_hint = gui.add_markdown(NO_SESSION_CHOSEN)
            self.resim_strategy = gui.add_dropdown("strategy (re-run)",
                                                   (AS_RECORDED, *STRATEGIES),
                                                   initial_value=AS_RECORDED)
            # Hidden until a session is chosen: then they show its recorded values.
            self.resim_inputs = {key: gui.add_number(resim_label(key),
                                                     float(getattr(DEFAULTS, key)),
                                                     min=PARAMS[key].low,
                                                     max=PARAMS[key].high,
                                                     step=PARAMS[key].step, visible=False)
                                 for key in RESIM_PARAMS}
            self.resim_button = gui.add_button("Re-simulate", visible=False)
            self.resim_button.on_click(lambda event: self._session_action(self._resimulate))
            self.resim_md = gui.add_markdown("")
            self.resim_links = gui.add_html("", visible=False)
        self._refresh_sessions()

    def _session_action(self, action: Callable[[], Any]) -> None:
        """Run a sessions request; show a refusal in the panel as the loop's are shown."""
        try:
            action()
        except Exception as exc:  # every refusal is shown; none may kill the callback
            self.viser.run(self.show_notice, f"**Rejected:** {exc}")
        self.viser.run(self.show, self.read())

    def _toggle_recording(self, client: viser.ClientHandle | None) -> None:
        if self.recording.recording:
            self.recording.stop(source="panel")
            self._refresh_sessions()
        else:
            self.recording.start(self.record_label.value(client), source="panel")

    def _chosen_session(self) -> str:
        chosen = self._session_labels.get(str(self.session_dropdown.value))
        if chosen is None:
            raise ValueError("choose a session first (record one, or Refresh list)")
        return chosen

    def _chosen_id(self) -> str | None:
        return self._session_labels.get(str(self.session_dropdown.value))

    def _ask_delete(self) -> None:
        """Ask before deleting the chosen session (refused at once while it is
        replayed)."""
        session_id = self._chosen_session()
        self.player.catalogue.check_deletable(session_id, self.recording.active_paths(),
                                              self.player.session_id)
        self._delete_asked = session_id

    def _delete(self) -> None:
        asked, self._delete_asked = self._delete_asked, None
        if asked is None or asked != self._chosen_id():
            raise ValueError("choose the session again, then Delete session…")
        self.player.catalogue.delete(asked, self.recording.active_paths(),
                                     self.player.session_id)
        self._refresh_sessions()
        self.viser.run(self.show_notice, f"Deleted session **{asked}**.")

    def _cancel_delete(self) -> None:
        self._delete_asked = None

    def _start_replay(self) -> None:
        self.player.start(self._chosen_session())
        hold_still_for_replay(self.loop)

    def _refresh_sessions(self) -> None:
        self.viser.run(self._show_session_list, self._list_sessions())

    def _list_sessions(self) -> dict[str, str]:
        """The dropdown's sessions: the readable ones, newest first, as "id · duration ·
        strategy" -> id (reads the sessions directory)."""
        self._sessions_listed_at = time.monotonic()
        recording = self.recording.active_paths() if self.recording else set()
        labels: dict[str, str] = {}
        for entry in self.player.catalogue.list():
            if entry["status"] != "ok" or \
                    any(p.name == entry["file"] for p in recording):
                continue
            duration = entry["duration_s"] or 0.0
            labels[f"{entry['id']} · {duration:.1f} s · {entry['strategy']}"] = entry["id"]
        return labels

    def _show_session_list(self, labels: dict[str, str]) -> None:
        """On viser's loop: the dropdown lists `labels`, keeping the chosen session."""
        if labels == self._session_labels:
            return
        current = self._session_labels.get(str(self.session_dropdown.value))
        self._session_labels = labels
        self.session_dropdown.options = tuple(labels) or (NO_SESSIONS,)
        keep = next((label for label, sid in labels.items() if sid == current), None)
        if keep is not None:
            self.session_dropdown.value = keep

    def _toggle_play(self) -> None:
        if self.player.state()["playing"]:
            self.player.pause()
        else:
            self.player.play()

    def _speed_changed(self, event: viser.GuiEvent) -> None:
        if event.client is None or not self.player.active:
            return
        self._speed_touched_at = time.monotonic()
        speed = float(str(self.replay_speed.value).rstrip("x"))
        self._session_action(lambda: self.player.set_speed(speed))

    def _timeline_changed(self, event: viser.GuiEvent) -> None:
        if event.client is None or not self.player.active:
            return
        self._timeline_touched_at = time.monotonic()
        position = float(self.replay_time.value)
        self._session_action(lambda: self.player.seek(position))

    def _resimulate(self) -> None:
        """Re-run with the panel's inputs; only values changed from the recorded ones
        are held (a recorded change of an untouched value still applies)."""
        if not self.player.active:
            self._start_replay()
        recorded = (self.player.state()["recorded"] or {}).get("params") or {}
        changes = {key: float(handle.value) for key, handle in self.resim_inputs.items()
                   if not math.isclose(float(handle.value), float(recorded.get(key, math.nan)),
                                       rel_tol=0.0, abs_tol=1e-9)}
        strategy = str(self.resim_strategy.value)
        self._resim_busy = True
        self.viser.run(self._show_resim_busy, True)
        try:
            self.player.resimulate(None if strategy == AS_RECORDED else strategy,
                                   [f"{key}={value!r}" for key, value in changes.items()])
        finally:
            self._resim_busy = False
            self.viser.run(self._show_resim_busy, False)

    def _show_resim_busy(self, busy: bool) -> None:
        self.resim_button.disabled = busy
        if busy:
            self.resim_md.content = "re-simulating…"

    def read(self) -> SessionsView:
        """The recording's and the player's state, and the session list when it is due
        (may wait on the player's lock and read the sessions directory)."""
        recording = self.recording.state()
        due = time.monotonic() - self._sessions_listed_at > SESSION_LIST_PERIOD_S
        labels = self._list_sessions() if due else None
        player = self.player.state()
        target = player["session"] if player["active"] else self._chosen_id()
        values = None
        if target is not None and target != self._resim_filled_for:
            if player["active"]:
                values = (target, (player["recorded"] or {}).get("params") or {})
            else:
                try:
                    values = (target, self.player.catalogue.metadata(target).get("params")
                              or {})
                except (LookupError, ValueError):  # gone or damaged since listed
                    values = None
        return SessionsView(recording, player, labels, values)

    def show(self, view: SessionsView) -> None:
        """On viser's loop: recording and replay controls from `view`."""
        rec = view.recording
        if rec["recording"]:
            self.record_button.label = "Stop recording"
            self.record_md.content = (
                f"● Recording **{rec['file']}** · {rec['elapsed_s']:.1f} s · "
                f"{rec['samples']} samples" + (f" · {rec['dropped']} dropped"
                                               if rec["dropped"] else "")
                + (f"  \n**Error:** {rec['error']}" if rec["error"] else ""))
        else:
            self.record_button.label = "Start recording"
            last = rec["last"]
            self.record_md.content = "not recording" if last is None else (
                f"last: **{last['file']}** · {last['duration_s']:.1f} s · "
                f"{last['samples']} samples"
                + (f"  \n**Error:** {last['error']}" if last["error"] else ""))
        if view.labels is not None:
            self._show_session_list(view.labels)

        state = view.player
        active = state["active"]
        for handle in (self.replay_play, self.replay_speed, self.replay_time,
                       self.replay_leave):
            handle.visible = active
        # A replay whose file went bad ended by itself: the panel says why.
        self.replay_md.visible = active or state["error"] is not None
        if not active and state["error"] is not None:
            self.replay_md.content = f"**Replay stopped:** {state['error']}"
        for handle in self.motion_controls:
            handle.disabled = active
        for handle in self.motion_groups:
            handle.visible = not active
        if active:
            self.replay_play.label = "Pause replay" if state["playing"] else "Play replay"
            runs = len(state["runs"])
            self.replay_md.content = (
                f"**REPLAY** of **{state['session']}**  \nt {state['t_s']:.2f} / "
                f"{state['end_t_s']:.2f} s" + (f" (run {state['run']} of {runs})"
                                              if runs > 1 else "")
                + f" · {speed_label(state['speed'])} · "
                f"{'playing' if state['playing'] else 'paused'}")
            # Its label has 2 digits: the bounds are rounded outwards to them.
            slider_min = math.floor(state["timeline_start_s"] * 100.0) / 100.0
            slider_max = max(math.ceil(state["timeline_end_s"] * 100.0) / 100.0,
                             slider_min + 0.01)
            if self.replay_time.min != slider_min:
                self.replay_time.min = slider_min
            if self.replay_time.max != slider_max:
                self.replay_time.max = slider_max
            if time.monotonic() - self._timeline_touched_at > OPERATOR_HOLD_S:
                self.replay_time.value = round(min(max(state["timeline_s"], slider_min),
                                                   slider_max), 2)
            if time.monotonic() - self._speed_touched_at > OPERATOR_HOLD_S:
                self.replay_speed.value = speed_label(state["speed"])
        self._show_resim_values(view.resim_values,
                                state["session"] if active else self._chosen_id())
        self._show_session_links(state)
        self.resim_button.disabled = self._resim_busy
        if not self._resim_busy:
            self.resim_md.content = resim_text(state["resim"])

    def _show_resim_values(self, values: tuple[str, dict[str, Any]] | None,
                           target: str | None) -> None:
        """The re-simulation inputs show the recorded values of `target`, the session a
        re-simulation would run; hidden while there is none."""
        shown = target is not None
        for handle in (*self.resim_inputs.values(), self.resim_button):
            handle.visible = shown
        self.resim_hint.visible = not shown
        if not shown:
            self._resim_filled_for = None
        elif values is not None and values[0] == target:
            self._resim_filled_for = target
            for key, handle in self.resim_inputs.items():
                if isinstance(values[1].get(key), int | float):
                    handle.value = float(values[1][key])

    def _show_session_links(self, state: dict[str, Any]) -> None:
        """Download and compare links of the chosen session, the delete confirmation,
        and after a re-simulation, the comparison with the re-run."""
        chosen = self._chosen_id()
        self.session_links.visible = chosen is not None
        if chosen is not None:
            self.session_links.content = session_links_html(chosen)
        asking = self._delete_asked is not None and self._delete_asked == chosen
        if not asking:
            self._delete_asked = None
        self.delete_button.visible = chosen is not None and not asking
        for handle in (self.delete_md, self.delete_confirm, self.delete_cancel):
            handle.visible = asking
        if asking:
            self.delete_md.content = (f"Delete **{chosen}** for good? Its file is removed "
                                      "from the sessions folder.")
        resim = state["resim"]
        rerun_of = resim.get("session") if resim.get("status") == "done" else None
        self.resim_links.visible = rerun_of is not None
        if rerun_of is not None:
            self.resim_links.content = rerun_link_html(rerun_of)
