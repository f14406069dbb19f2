"""The move shield (mission/perception/shield.py): its rules on hand-built maps, the corridor test against a
per-point reference, the env's and controller's ``obs["allowed"]``, and the Q-policies that obey it in
training (single process and Ape-X actor), evaluation and flight; and ``train.init_policy`` (warm start)."""
import numpy as np
import pytest
import torch

from mission.actions import action_names, action_vectors
from mission.perception import PointMap
from mission.perception.shield import allowed_moves, corridor_blocked, seen_below, shielded_order

NAMES = action_names(False)                     # +N +E +D -N -E -D hold
A = {n: i for i, n in enumerate(NAMES)}
C = 5.0


def _map(points) -> PointMap:
    m = PointMap(0.2)
    m.insert(np.asarray(points, np.float64).reshape(-1, 3))
    return m


def _allowed(points, pos, previous=None, lo=5.0, hi=80.0) -> set[str]:
    a = allowed_moves(_map(points), np.asarray(pos, float), C, False, lo, hi, previous)
    assert a.dtype == np.float32 and a.shape == (7,) and set(np.unique(a)) <= {0.0, 1.0}
    return {NAMES[i] for i in np.flatnonzero(a)}


def test_the_corridor_test_equals_a_per_point_reference():
    rng = np.random.default_rng(4)
    pos = np.array([1.0, -2.0, -20.0])
    for _ in range(200):
        pts = pos + rng.uniform(-9, 9, size=(rng.integers(1, 6), 3))
        u = action_vectors(False)[rng.integers(6)]
        ref = False
        for y in pts:                                    # one point at a time: along the move, off its line
            d = y - pos
            along = float(d @ u)
            off = float(np.sqrt(((d - along * u) ** 2).sum()))
            ref |= 0 < along <= C + 2.0 and off <= 2.0
        assert corridor_blocked(pts, pos, u, C) == ref
    assert not corridor_blocked(np.zeros((0, 3)), pos, action_vectors(False)[0], C)


def test_seen_below_equals_a_scan_of_every_point():
    """The block-pruned column test against a per-point reference, on maps of many blocks (scan-like runs)."""
    rng = np.random.default_rng(11)
    for trial in range(30):
        m = PointMap(0.2)
        for _ in range(rng.integers(1, 12)):                 # each insert a spatially coherent cluster
            centre = rng.uniform(-40, 40, 3) * [1, 1, 0.5]
            m.insert(centre + rng.normal(0, rng.uniform(0.5, 8), size=(int(rng.integers(1, 700)), 3)))
        pts = m.points
        for _ in range(20):
            pos = rng.uniform(-45, 45, 3) * [1, 1, 0.5]
            if rng.random() < 0.5:                           # probe right above a map point, near the edge
                y = pts[rng.integers(len(pts))]
                pos = y + [rng.uniform(-2.1, 2.1), 0.0, -rng.uniform(0, 5)]
            ref = any(y[2] > pos[2] and float(np.hypot(y[0] - pos[0], y[1] - pos[1])) <= 2.0 for y in pts)
            assert seen_below(m, pos) == ref, (trial, pos)
    assert not seen_below(PointMap(0.2), np.zeros(3))


def test_walls_block_their_moves_and_a_blind_descent_is_refused():
    pos = [0.0, 0.0, -20.0]
    ground_far = [[40.0, 40.0, 0.0]]                                   # seen, but not under the vehicle
    assert _allowed(ground_far, pos) == {"+N", "+E", "-N", "-E", "-D"}  # nothing seen below: no +D
    under = ground_far + [[0.5, 0.5, 0.0]]                             # the ground 20 m below, within 2 m of the vertical
    assert _allowed(under, pos) == {"+N", "+E", "+D", "-N", "-E", "-D"}
    wall = under + [[6.0, y, -20.0] for y in np.linspace(-3, 3, 13)]   # a wall 6 m north, across the +N corridor
    assert _allowed(wall, pos) == {"+E", "+D", "-N", "-E", "-D"}
    roof = under + [[0.0, 0.0, -14.0]]                                 # a point 6 m below: +D's corridor (≤ 7 m)
    assert "+D" not in _allowed(roof, pos) and seen_below(_map(roof), np.array(pos))


def test_altitude_limits_reversal_and_a_way_out_when_boxed_in():
    under = [[0.0, 0.0, 0.0]]
    assert "-D" not in _allowed(under, [0.0, 0.0, -80.0])               # 85 m would pass max_altitude_m
    assert "+D" not in _allowed(under, [0.0, 0.0, -5.0])                # 0 m would pass min_altitude_m
    came_from_south = np.array([-C, 0.0, -20.0])
    assert "-N" not in _allowed(under, [0.0, 0.0, -20.0], came_from_south)
    # blocked on every side but the way back: the reversal is allowed (better than holding)
    box = under + [[6.0, 0.0, -20.0], [0.0, 6.0, -20.0], [0.0, -6.0, -20.0], [0.0, 0.0, -26.0], [0.0, 0.0, -14.0]]
    assert _allowed(box, [0.0, 0.0, -20.0], came_from_south) == {"-N"}
    # a gap 3 m wide north (points 1.5 m either side of the +N line) and every other way blocked: the 1 m
    # corridor lets it through; with another way open, the 2 m corridor keeps it out of the gap
    walls = under + [[0.0, 0.0, -26.0], [0.0, 0.0, -14.0], [0.0, 4.0, -20.0], [0.0, -4.0, -20.0], [-4.0, 0.0, -20.0]]
    gap = walls + [[x, y, -20.0] for x in (1.0, 3.0, 5.0) for y in (-1.5, 1.5)]
    assert _allowed(gap, [0.0, 0.0, -20.0]) == {"+N"}
    assert _allowed([p for p in gap if p != [-4.0, 0.0, -20.0]], [0.0, 0.0, -20.0]) == {"-N"}
    # boxed in (a spawn between tree crowns): the moves with the most room ahead, never a hold for ever
    boxed = under + [[3.0, 0.0, -20.0], [0.0, 6.5, -20.0], [0.0, -6.5, -20.0], [-4.0, 0.0, -20.0],
                     [0.0, 0.0, -26.0], [0.0, 0.0, -14.0]]
    assert _allowed(boxed, [0.0, 0.0, -20.0], came_from_south) == {"+E", "-E"}
    assert _allowed([[0.0, 0.0, 0.0]], [0.0, 0.0, -20.0], None, lo=20.0, hi=20.0) == {"+N", "+E", "-N", "-E"}
    assert _allowed([], [0.0, 0.0, -20.0]) == {"+N", "+E", "-N", "-E", "-D"}   # an empty map: no descent
    assert _allowed([], [0.0, 0.0, -5.0], None, lo=5.0, hi=5.0) == {"+N", "+E", "-N", "-E"}


def test_a_loop_back_to_a_recent_start_is_refused_while_a_way_on_is_open():
    """Seed 1000000's kind of loop: the vehicle flew −N, −E, +N round three sides of a 5 m square; +E would close it."""
    from mission.perception.shield import LOOP_STEPS
    under = [[0.0, 0.0, 0.0]]
    pos = [0.0, 0.0, -20.0]
    square = np.array([[0.0, C, -20.0], [-C, C, -20.0], [-C, 0.0, -20.0]])         # oldest first; last: south
    assert _allowed(under, pos, square) == {"+N", "-E", "+D", "-D"}               # no +E (loop), no -N (reversal)
    old = np.vstack([[[0.0, C, -20.0]], np.tile([[50.0, 50.0, -20.0]], (LOOP_STEPS, 1)), square[1:]])
    assert "+E" in _allowed(under, pos, old)                                      # that start is over LOOP_STEPS ago
    # only loops left: they are allowed, the reversal still not while a loop is open
    walls = under + [[6.0, 0.0, -20.0], [0.0, 0.0, -26.0], [0.0, 0.0, -14.0], [0.0, -6.0, -20.0]]
    assert _allowed(walls, pos, square) == {"+E"}
    assert _allowed(walls, pos, square[-1:]) == {"+E"}                            # (3,)-like: the last start only


def test_shielded_order_puts_the_allowed_moves_first_by_q():
    q = np.array([5.0, 1.0, 3.0, 4.0, 3.0, 0.0, 9.0])
    allowed = np.array([0, 1, 1, 0, 1, 1, 0], np.float32)
    assert shielded_order(q, allowed) == [2, 4, 1, 5, 6, 0, 3]          # ties: the lower index
    assert shielded_order(q, None) == [6, 0, 3, 2, 4, 1, 5]


def _shield_env(tiny_config, tmp_path, *extra):
    from sim.env import LidarMappingEnv
    cfg = tiny_config(tmp_path, "explorer.shield=true", *extra)
    return cfg, LidarMappingEnv(cfg)


def test_the_env_observation_carries_the_shield_the_controller_would_compute(tiny_config, tmp_path):
    """Every step's obs["allowed"] is in the observation space and equals allowed_moves over the env's own map,
    position and the starts of its last LOOP_STEPS steps; a random walk among the allowed moves never collides in
    the tiny room."""
    from mission.perception.shield import LOOP_STEPS
    cfg, env = _shield_env(tiny_config, tmp_path)
    m = cfg.mdp
    obs, info = env.reset(seed=11)
    rng = np.random.default_rng(0)
    base, starts = env.unwrapped, []
    for _ in range(m.max_steps):
        want = allowed_moves(base.point_map, np.asarray(info["position_ned"]), m.c_step_m, m.planar,
                             m.min_altitude_m, m.max_altitude_m, np.array(starts[-LOOP_STEPS:]).reshape(-1, 3))
        assert env.observation_space.contains(obs) and np.array_equal(obs["allowed"], want)
        starts.append(np.asarray(info["position_ned"]).copy())
        a = int(rng.choice(np.flatnonzero(obs["allowed"])))
        obs, r, term, trunc, info = env.step(a)
        assert not info["collision"]
        if term or trunc:
            break
    env.close()


def test_epsilon_greedy_and_the_apex_actor_take_allowed_moves_only(tiny_config, tmp_path):
    from policy.apex.actor import Actor
    from policy.dqn import epsilon_greedy
    from policy.networks import make_network, spec_from_config
    cfg, env = _shield_env(tiny_config, tmp_path)
    net = make_network(spec_from_config(cfg))
    obs, _ = env.reset(seed=2)
    env.close()
    rng = np.random.default_rng(1)
    obs_list = []
    for k in range(40):                                    # the env's observation with varied masks
        o = dict(obs)
        o["allowed"] = np.zeros(7, np.float32)
        o["allowed"][[k % 7, (3 * k + 1) % 7]] = 1.0
        obs_list.append(o)
    allowed = np.stack([o["allowed"] for o in obs_list]) > 0
    for eps in (1.0, 0.0):
        acts = epsilon_greedy(net, obs_list, eps, rng, 7)
        assert allowed[np.arange(40), acts].all()
    with torch.no_grad():
        q = net(*(torch.as_tensor(np.stack([o[k] for o in obs_list])) for k in ("matrices", "position"))).numpy()
    best = [shielded_order(q[i], obs_list[i]["allowed"])[0] for i in range(40)]
    assert list(epsilon_greedy(net, obs_list, 0.0, rng, 7)) == best
    actor = Actor(cfg.to_dict(), 0, [1.0, 0.0], [3, 4])
    try:
        real = actor.obs[:2]
        actor.obs[:2] = obs_list[:2]                       # env 0 explores (ε 1), env 1 is greedy (ε 0)
        assert all(allowed[i, a] for i, a in enumerate(actor._act([0, 1])))
        actor.obs[:2] = real
        exp = actor.collect(2 * cfg.mdp.max_steps)
        assert not any(ep["collision"] for ep in exp.episodes)
    finally:
        actor.close()


def test_policies_in_evaluation_and_flight_obey_the_shield(tiny_config, tmp_path):
    pytest.importorskip("onnxruntime")
    from mission.decision.runtimes import load_policy
    from policy.files import DQNPolicy, export_policy, save_policy
    from policy.networks import make_network, spec_from_config
    cfg, env = _shield_env(tiny_config, tmp_path)
    obs, _ = env.reset(seed=5)
    env.close()
    net = make_network(spec_from_config(cfg))
    save_policy(tmp_path / "p", net, cfg)
    onnx = export_policy(tmp_path / "p.pt", tmp_path / "exported")["onnx"]
    for pol in (DQNPolicy.load(tmp_path / "p.pt", cfg), load_policy(str(onnx), cfg)):
        q = pol.q_values(obs)
        for only in range(7):
            o = dict(obs, allowed=np.eye(7, dtype=np.float32)[only])
            rest = sorted((a for a in range(7) if a != only), key=lambda a: (-q[a], a))
            assert pol.act(o) == only and pol.preference(o) == [only] + rest


def test_train_init_policy_warm_starts_both_networks(tiny_config, tmp_path):
    from policy.dqn import Learner
    from policy.files import PolicyFileError, save_policy
    from policy.networks import make_network, spec_from_config
    cfg = tiny_config(tmp_path)
    torch.manual_seed(9)
    src = make_network(spec_from_config(cfg))
    save_policy(tmp_path / "src", src, cfg)
    cfg.train.init_policy = str(tmp_path / "src.pt")
    learner = Learner(cfg)
    for net in (learner.q_net, learner.target_net):
        for k, v in src.state_dict().items():
            assert torch.equal(net.state_dict()[k], v)
    other = tiny_config(tmp_path, "train.hidden_units=16")
    other.train.init_policy = str(tmp_path / "src.pt")
    with pytest.raises(PolicyFileError, match="differs"):
        Learner(other)


def test_a_policy_file_brings_its_explorer_observation_to_a_config_without_it(tiny_config, tmp_path):
    """`fly`/`demo`/`evaluate` with the default config and an explorer policy: the grids (its spec's settings)
    and the move shield it was trained with are switched on, with a line saying so; load_policy still refuses
    the plain config, and a config that builds the explorer itself is kept as it is."""
    pytest.importorskip("onnxruntime")
    from mission.decision.runtimes import PolicyLoadError, load_policy, observation_for
    from policy.files import export_policy, save_policy
    from policy.networks import make_network, spec_from_config
    trained = tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=7",
                          "explorer.coarse_factor=3")
    save_policy(tmp_path / "ex", make_network(spec_from_config(trained)), trained)
    stem = export_policy(tmp_path / "ex.pt", tmp_path / "exported")["json"].with_suffix("")
    plain = tiny_config(tmp_path)
    with pytest.raises(PolicyLoadError, match="explorer grids"):
        load_policy(str(stem), plain)
    for name in (str(stem), str(stem) + ".onnx", str(tmp_path / "ex.pt")):
        cfg, note = observation_for(name, plain)
        assert note and "explorer.shield" in note
        assert cfg.explorer.enabled and cfg.explorer.shield and cfg.explorer.grid_cells == 7
        assert cfg.explorer.coarse_factor == 3 and cfg.mdp == plain.mdp and cfg.lidar == plain.lidar
    pol = load_policy(str(stem), cfg)
    from sim.env import LidarMappingEnv
    env = LidarMappingEnv(cfg)
    obs, _ = env.reset(seed=1)
    assert obs["grids"].shape == (6, 7, 7) and pol.act(obs) in np.flatnonzero(obs["allowed"])
    env.close()
    from policy.baselines import make_policy                 # evaluate --policy NAME.json: the exported files
    for name in (str(stem) + ".json", str(stem)):
        assert make_policy(name, cfg).act(obs) == pol.act(obs)
    assert observation_for("greedy", plain) == (plain, None)
    assert observation_for(str(stem), trained) == (trained, None)
    assert observation_for(str(tmp_path / "missing"), plain) == (plain, None)


def test_the_td_target_maximises_over_the_moves_the_shield_allows_in_s_next(tiny_config, tmp_path):
    """Replay keeps next_obs["allowed"] (add, extend, a checkpoint's state); td_loss's target is
    R + discount · max over the allowed a' of Q_target(s', a') (double: the online argmax among them)."""
    from policy.apex.actor import pack
    from policy.dqn import td_loss
    from policy.networks import make_network, spec_from_config
    from policy.replay import ReplayBuffer
    cfg, env = _shield_env(tiny_config, tmp_path)
    obs, _ = env.reset(seed=3)
    env.close()
    torch.manual_seed(0)
    net, target = make_network(spec_from_config(cfg)), make_network(spec_from_config(cfg))
    rng = np.random.default_rng(5)
    items = []
    for k in range(12):
        o, o2 = dict(obs), dict(obs, position=obs["position"] + k)
        o2["allowed"] = (rng.random(7) < 0.4).astype(np.float32)
        o2["allowed"][k % 7] = 1.0
        items.append((o, k % 7, float(k), o2, 0.9))
    buf = ReplayBuffer(50, cfg.perception.n_rows, cfg.perception.m_cols, shield_actions=7, seed=1)
    buf.extend(pack(items, allowed=True))
    for o, a, r, o2, _ in items:
        buf.add(o, a, r, o2, False, True)
    again = ReplayBuffer(50, cfg.perception.n_rows, cfg.perception.m_cols, shield_actions=7, seed=1)
    again.load_state_dict(buf.state_dict())
    batch = again.sample(16)
    want = np.stack([it[3]["allowed"] for it in items])[batch.index % 12] > 0.5
    assert np.array_equal(batch.next_allowed, want)
    with torch.no_grad():
        q2 = target(torch.from_numpy(batch.next_matrices), torch.from_numpy(batch.next_position)).numpy()
        q2_online = net(torch.from_numpy(batch.next_matrices), torch.from_numpy(batch.next_position)).numpy()
        q = net(torch.from_numpy(batch.matrices), torch.from_numpy(batch.position)).numpy()
    for double in (False, True):
        _, td, _ = td_loss(net, target, batch, double=double)
        for i in range(16):
            ok = np.flatnonzero(want[i])
            a_star = ok[np.argmax(q2_online[i, ok])] if double else ok[np.argmax(q2[i, ok])]
            y = batch.reward[i] + batch.discount[i] * q2[i, a_star]
            assert td[i].item() == pytest.approx(y - q[i, batch.action[i]], rel=1e-5, abs=1e-5)


def test_aerolidar_export_checks_an_explorer_policy_on_its_own_observation(tiny_config, tmp_path, capsys):
    """`aerolidar export` compares the exports with the original on the policy's observation (grids included);
    it crashed on an explorer policy (its check fed the paper's observation only)."""
    pytest.importorskip("onnxruntime")
    from policy.cli_export import main as export_main
    from policy.files import save_policy
    from policy.networks import make_network, spec_from_config
    cfg = tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=7",
                      "explorer.coarse_factor=3")
    save_policy(tmp_path / "ex", make_network(spec_from_config(cfg)), cfg)
    assert export_main([str(tmp_path / "ex.pt"), "--out", str(tmp_path / "out")]) == 0
    assert "wrote" in capsys.readouterr().out and (tmp_path / "out.onnx").is_file() and (tmp_path / "out.ts").is_file()
