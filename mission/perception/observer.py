"""One mission's reward and observation per MDP step, computed the same way by the env and the controller.

:class:`Observer` is what both call after every scan: :meth:`Observer.step` with the step's kept points
V_t and the vehicle's position returns r_t, and :meth:`Observer.observe` returns the observation dict:

    {"matrices": (2, n, m) float32,   # [M_d, M_c] of E_t (Eq. 1-4, :func:`observe`)
     "position": (3,) float32,        # vehicle position − origin o, NED metres
     "grids":    (C, G, G) float32,   # only with ``explorer.enabled`` (:mod:`.explorer`; C = 6, or 9 with
                                      # ``explorer.view_gain``: + :func:`.viewgain.view_gain_grids`)
     "allowed":  (A,) float32}        # only with ``explorer.shield``: 1 = a move the shield allows (:mod:`.shield`)

r_t = Eq. 6-8 (:func:`step_reward`) + ``explorer.novelty_reward`` × (voxels V_t occupies for the first
time). With the explorer off and β = 0 (the ``paper`` and default presets) this is exactly the paper's
observation and reward, and no explorer state is kept.
"""
from __future__ import annotations

import collections

import numpy as np

from mission.config import Config
from mission.perception import shield
from mission.perception.explorer import ExplorerState
from mission.perception.observation import observe
from mission.perception.reward import step_reward
from mission.perception.shield import allowed_moves
from mission.perception.viewgain import ViewGainMap, view_gain_grids


class Observer:
    """Per-mission perception state: origin o, and the explorer grids when the config asks for them."""

    def __init__(self, cfg: Config, origin_ned: np.ndarray):
        self.cfg = cfg
        self.origin_ned = np.asarray(origin_ned, np.float64).reshape(3).copy()
        ex = cfg.explorer
        self.explorer = ExplorerState(ex, self.origin_ned) if ex.enabled or ex.novelty_reward > 0 else None
        self.view_gain = None
        if ex.enabled and ex.view_gain:
            from mission.lidar.models import beam_pattern                # numpy only, as this package
            self.view_gain = ViewGainMap(beam_pattern(cfg.lidar).elevations_rad, cfg.lidar.max_range_m,
                                         self.origin_ned, cfg.mdp.altitude_m)
        self.new_voxels = 0
        """Voxels first occupied by the last step's points (0 without explorer state)."""
        self.recent_ned: collections.deque[np.ndarray] = collections.deque(maxlen=shield.LOOP_STEPS)
        """Where the last ``shield.LOOP_STEPS`` steps started, oldest first (the move shield's loops)."""
        self._last_ned: np.ndarray | None = None

    def first_scan(self, kept_ned: np.ndarray, position_ned: np.ndarray) -> None:
        """Account for the scan at the start (O_0): it earns no reward."""
        self._account(kept_ned, position_ned)

    def step(self, kept_ned: np.ndarray, position_ned: np.ndarray, collision: bool) -> float:
        """r_t for the step that ended at ``position_ned`` (3,) and kept V_t (K, 3)."""
        self._account(kept_ned, position_ned)
        reward = step_reward(kept_ned, self.origin_ned, collision, self.cfg.reward)
        return float(reward + self.cfg.explorer.novelty_reward * self.new_voxels)

    def _account(self, kept_ned: np.ndarray, position_ned: np.ndarray) -> None:
        if self._last_ned is not None:
            self.recent_ned.append(self._last_ned)
        self._last_ned = np.asarray(position_ned, np.float64).reshape(3).copy()
        if self.view_gain is not None:
            self.view_gain.add_points(kept_ned)
            self.view_gain.mark_observed(position_ned)
        if self.explorer is None:
            return
        self.new_voxels = self.explorer.add_points(kept_ned)
        self.explorer.add_position(position_ned)

    def observe(self, map_, position_ned: np.ndarray) -> dict[str, np.ndarray]:
        """The observation at ``position_ned`` (3,) over the map O_t (see the module docstring)."""
        p = self.cfg.perception
        pos = np.asarray(position_ned, np.float64).reshape(3)
        density, closeness = observe(map_, pos, p.n_rows, p.m_cols, p.c_range_m, p.delta_ob_m)
        obs = {"matrices": np.stack([density, closeness]).astype(np.float32),
               "position": (pos - self.origin_ned).astype(np.float32)}
        if self.cfg.explorer.enabled:
            obs["grids"] = self.explorer.grids(pos)
            if self.view_gain is not None:
                m = self.cfg.mdp
                gains = view_gain_grids(self.view_gain, pos, self.cfg.explorer.grid_cells, m.c_step_m, m.planar,
                                        m.min_altitude_m, m.max_altitude_m)
                obs["grids"] = np.concatenate([obs["grids"], gains])
        if self.cfg.explorer.shield:
            m = self.cfg.mdp
            obs["allowed"] = allowed_moves(map_, pos, m.c_step_m, m.planar, m.min_altitude_m, m.max_altitude_m,
                                           np.array(self.recent_ned).reshape(-1, 3))
        return obs
