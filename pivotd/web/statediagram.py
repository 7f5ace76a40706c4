"""The PackML state diagram as inline SVG, its arrows derived from pivotd.daemon.packml.

Each state is ``<g class="st" id="st-<Name>" data-state="<number>">``; the page's script marks
the current one with the class ``active``. Stop (from every state but Stopped, Stopping,
Aborting, Aborted, Clearing) and Abort (from every state but Aborting, Aborted) are drawn as
one note instead of a dozen arrows; every other arrow is a TRANSITIONS entry (command) or a
state-complete step of the packml table. Suspend states are unreachable in pivotd and left out.
"""

from __future__ import annotations

from functools import lru_cache
from html import escape

from pivotd.daemon.packml import _STATE_COMPLETE, TRANSITIONS, Command, State

BOX_W, BOX_H = 112, 34
#: grid position (column, row) of every state pivotd can reach
LAYOUT: dict[State, tuple[int, int]] = {
    State.STOPPED: (0, 0), State.RESETTING: (1, 0), State.IDLE: (2, 0), State.STARTING: (3, 0),
    State.EXECUTE: (4, 0), State.COMPLETING: (5, 0), State.COMPLETE: (6, 0),
    State.CLEARING: (0, 1), State.STOPPING: (1, 1),
    State.HOLDING: (3, 2), State.HELD: (4, 2), State.UNHOLDING: (5, 2),
    State.ABORTED: (0, 2), State.ABORTING: (1, 2),
}
COL_W, ROW_H, PAD = 150, 78, 12


def _centre(state: State) -> tuple[float, float]:
    col, row = LAYOUT[state]
    return PAD + col * COL_W + BOX_W / 2, PAD + 22 + row * ROW_H + BOX_H / 2


def _edge_points(a: State, b: State) -> tuple[float, float, float, float]:
    (x1, y1), (x2, y2) = _centre(a), _centre(b)
    dx, dy = x2 - x1, y2 - y1
    # leave/enter through the box border
    if abs(dx) * BOX_H >= abs(dy) * BOX_W:
        sx = BOX_W / 2 * (1 if dx > 0 else -1)
        return x1 + sx, y1 + sx * dy / dx, x2 - sx, y2 - sx * dy / dx
    sy = BOX_H / 2 * (1 if dy > 0 else -1)
    return x1 + sy * dx / dy, y1 + sy, x2 - sy * dx / dy, y2 - sy


def edges() -> list[tuple[State, State, str]]:
    """(from, to, label) for every drawn arrow: commands other than Stop/Abort, and SC."""
    out: list[tuple[State, State, str]] = []
    for (state, command), target in TRANSITIONS.items():
        if command in (Command.STOP, Command.ABORT):
            continue
        if state in LAYOUT and target in LAYOUT:
            out.append((state, target, command.name.capitalize()))
    for state, target in _STATE_COMPLETE.items():
        if state in LAYOUT and target in LAYOUT:
            out.append((state, target, ""))
    return out


@lru_cache(maxsize=1)
def state_diagram_svg() -> str:
    width = PAD * 2 + 6 * COL_W + BOX_W
    height = PAD * 2 + 22 + 2 * ROW_H + BOX_H + 26
    parts = [f'<svg id="state-diagram" xmlns="http://www.w3.org/2000/svg" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="PackML state diagram">',
             '<defs><marker id="arrow" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" '
             'markerHeight="7" orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z"/>'
             '</marker></defs>']
    for a, b, label in edges():
        if a == State.COMPLETE and b == State.RESETTING:
            (x1, y1), (x2, y2) = _centre(a), _centre(b)
            top = PAD + 10
            path = (f"M{x1:.0f},{y1 - BOX_H / 2:.0f} C{x1:.0f},{top} {x2:.0f},{top} "
                    f"{x2:.0f},{y2 - BOX_H / 2:.0f}")
            parts.append(f'<path class="edge" d="{path}" marker-end="url(#arrow)"/>')
            parts.append(f'<text class="edge-label" x="{(x1 + x2) / 2:.0f}" y="{top + 2}">'
                         f'{escape(label)}</text>')
            continue
        x1, y1, x2, y2 = _edge_points(a, b)
        parts.append(f'<line class="edge" x1="{x1:.0f}" y1="{y1:.0f}" x2="{x2:.0f}" '
                     f'y2="{y2:.0f}" marker-end="url(#arrow)"/>')
        if label:
            parts.append(f'<text class="edge-label" x="{(x1 + x2) / 2:.0f}" '
                         f'y="{(y1 + y2) / 2 - 4:.0f}">{escape(label)}</text>')
    for state in LAYOUT:
        col, row = LAYOUT[state]
        x, y = PAD + col * COL_W, PAD + 22 + row * ROW_H
        name = state.name.capitalize()
        parts.append(f'<g class="st" id="st-{name}" data-state="{int(state)}">'
                     f'<rect x="{x}" y="{y}" width="{BOX_W}" height="{BOX_H}" rx="6"/>'
                     f'<text x="{x + BOX_W / 2:.0f}" y="{y + BOX_H / 2 + 5:.0f}">{name}</text>'
                     '</g>')
    parts.append(f'<text class="edge-note" x="{PAD}" y="{height - 8}">Stop: from every state '
                 'but Stopped, Stopping, Aborting, Aborted, Clearing. Abort: from every state '
                 'but Aborting, Aborted.</text>')
    parts.append("</svg>")
    return "".join(parts)
