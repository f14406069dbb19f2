"""The move shield: which of the MDP's actions the onboard map says are safe and useful, as ``obs["allowed"]``.

A *shield* (Alshiekh et al., 2018, "Safe Reinforcement Learning via Shielding") restricts a learned
policy to the actions a simple, checkable rule accepts; the policy learns and flies with it in place.
Here the rule uses only what the drone has observed (the map O_t and its position), so the env and the
controller compute the same mask. For each action a with unit NED displacement u_a:

* a move is **blocked** when some map point y lies in its corridor: 0 < (y − x)·u_a ≤ C_step + ``lookahead_m``
  and ‖(y − x) − ((y − x)·u_a) u_a‖ ≤ ``corridor_m`` (the test the greedy and next-best-view planners use);
* a **descent** (+D) is blocked unless the map holds some point below the vehicle within ``corridor_m`` of its
  vertical: a spinning LIDAR has a blind cone straight down (a VLP-16 sees nothing steeper than −15°), so a
  pole or a roof edge under the vehicle may be missing from the map; descending is safe only into a column
  the LIDAR has already looked into (from further away) and found free down to beyond the corridor;
* a move is **clipped** when its target altitude −(x + C_step u_a)_down leaves
  [``mdp.min_altitude_m``, ``mdp.max_altitude_m``] (the env would clip it to a no-op);
* a **loop** (a move back to where one of the last ``LOOP_STEPS`` steps started, ``recent_ned``) is allowed
  only when no other move is, and then the **reversal** (back to where the last step started) only when no
  other move is either: a deterministic policy whose observation nearly repeats would otherwise circle
  forever, scanning what it has already scanned (4 of 20 seeds oscillated between two cells before the
  reversal rule; with it alone, a fine-tuned network flew an 8-step vertical rectangle on seed 1000000);
* **a narrow way out**: when every move is blocked (e.g. a spawn in a gap between tree crowns) the same tests
  run with a corridor of ``NARROW_CORRIDOR_M`` (1 m, twice the vehicle's 0.5 m collision radius);
* **boxed in** (blocked even so): the moves whose corridor's nearest point lies furthest ahead are allowed
  (the way out with the most room), since holding would repeat the same scan for the rest of the mission;
* *hold* is allowed only when no move is left at all (a scan from where it already scanned adds nothing;
  horizontal moves are never clipped, so in practice the shield never holds).

:func:`allowed_moves` returns (A,) float32, 1 = allowed, in :mod:`mission.actions` order. Units: NED metres
(altitude above home = −down, home at down 0, as the env and the planners take it).
"""
from __future__ import annotations

import math

import numpy as np

from mission.actions import action_names, action_vectors
from mission.perception.neighbourhood import any_point_below, points_within

LOOKAHEAD_M = 2.0
CORRIDOR_M = 2.0
NARROW_CORRIDOR_M = 1.0
LOOP_STEPS = 16              # step starts a move may not return to while another move is open


def corridor_blocked(points_ned: np.ndarray, position_ned: np.ndarray, unit_ned: np.ndarray, c_step_m: float,
                     corridor_m: float = CORRIDOR_M, lookahead_m: float = LOOKAHEAD_M) -> bool:
    """Whether a point of ``points_ned`` (K, 3) lies in the corridor of a C_step move along ``unit_ned`` (3,)."""
    return clearance_m(points_ned, position_ned, unit_ned, c_step_m, corridor_m, lookahead_m) < math.inf


def clearance_m(points_ned: np.ndarray, position_ned: np.ndarray, unit_ned: np.ndarray, c_step_m: float,
                corridor_m: float = CORRIDOR_M, lookahead_m: float = LOOKAHEAD_M) -> float:
    """Metres along ``unit_ned`` (3,) to the nearest point of ``points_ned`` (K, 3) in the move's corridor
    (0 < along ≤ C_step + lookahead, off the line ≤ corridor_m); inf when the corridor is empty."""
    if len(points_ned) == 0:
        return math.inf
    rel = np.asarray(points_ned, np.float64) - np.asarray(position_ned, np.float64)
    along = rel @ unit_ned
    lateral = np.linalg.norm(rel - along[:, None] * unit_ned, axis=1)
    inside = (along > 0) & (along <= c_step_m + lookahead_m) & (lateral <= corridor_m)
    return float(along[inside].min()) if inside.any() else math.inf


def seen_below(map_, position_ned: np.ndarray, corridor_m: float = CORRIDOR_M) -> bool:
    """Whether the map holds a point below ``position_ned`` (3,) within ``corridor_m`` of its vertical
    (:func:`mission.perception.neighbourhood.any_point_below`: reads only the blocks of that column)."""
    return any_point_below(map_, position_ned, corridor_m)


def allowed_moves(map_, position_ned: np.ndarray, c_step_m: float, planar: bool, min_altitude_m: float,
                  max_altitude_m: float, recent_ned: np.ndarray | None = None) -> np.ndarray:
    """(A,) float32: 1 for the actions the shield allows at ``position_ned`` (3,) over the map, the last steps
    having started at ``recent_ned`` ((R, 3), oldest first, the last step's start last; or (3,): that start
    alone; None or empty: the first decision) (module docstring)."""
    pos = np.asarray(position_ned, np.float64).reshape(3)
    names, vectors = action_names(planar), action_vectors(planar)
    reach = c_step_m + LOOKAHEAD_M + CORRIDOR_M
    near = points_within(map_, pos, reach) if len(map_) else np.zeros((0, 3))
    can_descend = seen_below(map_, pos)
    for corridor in (CORRIDOR_M, NARROW_CORRIDOR_M):
        room = np.full(len(names), -1.0)              # clearance of each move; −1: clipped or a blind descent
        for a, u in enumerate(vectors):
            if names[a] == "hold":
                continue
            altitude = -(pos[2] + c_step_m * u[2])
            if not min_altitude_m - 1e-6 <= altitude <= max_altitude_m + 1e-6:
                continue
            if u[2] > 0 and not can_descend:
                continue
            room[a] = clearance_m(near, pos, u, c_step_m, corridor)
        free = room == math.inf
        if free.any():
            break
    recent = np.zeros((0, 3)) if recent_ned is None else np.asarray(recent_ned, np.float64).reshape(-1, 3)
    if len(recent):
        to = pos + c_step_m * vectors                 # (A, 3) each move's target
        near = 0.5 * c_step_m
        back = np.linalg.norm(to - recent[-1], axis=1) < near
        loop = (np.linalg.norm(to[:, None] - recent[None, -LOOP_STEPS:], axis=2) < near).any(axis=1)
        for refused in (loop, back):                  # no loop if there is a way on, else no reversal
            if (free & ~refused).any():
                free &= ~refused
                break
    if not free.any() and room.max() >= 0:            # boxed in: the way out with the most room
        free = room == room.max()
    if not free.any():
        free[names.index("hold")] = True
    return free.astype(np.float32)


def shielded_order(q_values: np.ndarray, allowed: np.ndarray | None) -> list[int]:
    """Actions best first: the allowed ones by Q (descending, ties: the lower index), then the others by Q.

    The first is the shielded greedy action; the full order is what the controller's safety layer picks a
    replacement from. ``allowed`` None: every action by Q.
    """
    q = np.asarray(q_values, np.float64)
    ok = np.ones(len(q), bool) if allowed is None else np.asarray(allowed) > 0.5
    return [int(a) for a in sorted(range(len(q)), key=lambda a: (not ok[a], -q[a], a))]
