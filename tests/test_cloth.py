"""Cloth-Covering: the coverage reward against cloth placements whose answer is
known, the grasp constraint, the inverse kinematics and the scripted expert."""

import numpy as np
import pytest

from infuser.sim import envs
from infuser.sim.envs.cloth_scene import BLOCK_HALF, CLOTH_COUNT, CLOTH_SPACING
from infuser.sim.experts.cloth_expert import ClothExpert


def place_cloth(env, centre_xy, z):
    """Lay the cloth flat with its centre vertex at (centre_xy, z)."""
    rest = env._verts_rest
    target = rest - rest[len(rest) // 2] + np.array([*centre_xy, z])
    for k in range(3):
        env.data.qpos[env._vert_q + k] = target[:, k] - rest[:, k]
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    np.testing.assert_allclose(env.cloth_vertices(), target, atol=1e-9)


@pytest.fixture(scope="module")
def env():
    return envs.make("cc", render=False)


def test_coverage_follows_where_the_cloth_lies(env):
    _, info = env.reset(seed=5)
    block = info["privileged"]["block_pos"]
    top = block[2] + BLOCK_HALF[2] + 0.01
    assert info["privileged"]["coverage"] == 0.0  # the cloth starts clear
    assert env._block_pixels >= 50
    place_cloth(env, block[:2], top)
    assert env.coverage() == 1.0
    # The cloth's edge on the block's centre line (along y): half the top face.
    half = (CLOTH_COUNT - 1) * CLOTH_SPACING / 2
    place_cloth(env, block[:2] + [0.0, half], top)
    assert env.coverage() == pytest.approx(0.5, abs=0.1)
    place_cloth(env, block[:2] + [0.0, 2 * half + 0.1], top)
    assert env.coverage() == 0.0


def drive(env, info, goal, close, steps):
    for _ in range(steps):
        p = info["privileged"]
        move = np.clip((goal - p["target"]) / 0.02, -1, 1)
        grip = [-1.0, 1.0] if close else [1.0, -1.0]
        *_, info = env.step(np.r_[move, grip])
    return info


def test_ik_reaches_the_target_with_the_hand_pointing_down(env):
    _, info = env.reset(seed=1)
    goal = np.array([0.5, 0.1, 0.12])
    info = drive(env, info, goal, False, 40)
    np.testing.assert_allclose(info["privileged"]["grip_pos"], goal, atol=5e-3)
    z = env.data.site_xmat[env._ik.site].reshape(3, 3)[:, 2]
    assert z @ [0, 0, -1] > 0.99


def test_grasp_binds_the_vertices_inside_the_hand_and_release_frees_them(env):
    _, info = env.reset(seed=2)
    centre = info["privileged"]["cloth_centre"]
    info = drive(env, info, centre + [0, 0, 0.012], False, 40)
    info = drive(env, info, centre + [0, 0, 0.012], True, 1)
    # Across the hand (5.8 cm) reach the centre and its four grid neighbours (5 cm
    # away), not the diagonal ones (7.1 cm).
    assert info["privileged"]["grasped"] == 5
    held = env.data.eq_active[env._grasp_eq].astype(bool)
    rel0 = env.cloth_vertices()[held] - info["privileged"]["grip_pos"]
    info = drive(env, info, centre + [0, 0, 0.2], True, 15)
    rel1 = env.cloth_vertices()[held] - info["privileged"]["grip_pos"]
    assert info["privileged"]["grip_pos"][2] > 0.15
    # Held where they were in the hand (which may roll about its axis).
    dist = np.linalg.norm
    np.testing.assert_allclose(dist(rel1, axis=1), dist(rel0, axis=1), atol=5e-3)
    z_held = env.cloth_vertices()[held][:, 2].mean()
    info = drive(env, info, info["privileged"]["target"], False, 10)
    assert info["privileged"]["grasped"] == 0
    assert env.cloth_vertices()[held][:, 2].mean() < z_held - 0.05


@pytest.mark.parametrize("reopen", [False, True])
def test_a_hand_closed_too_early_still_picks_up_the_cloth(env, reopen):
    """Closed 8 cm above the cloth, nothing binds. Lowered still closed (or opened
    and closed again lower down), the hand binds the cloth it reaches and lifts it."""
    _, info = env.reset(seed=2)
    centre = info["privileged"]["cloth_centre"]
    info = drive(env, info, centre + [0, 0, 0.08], False, 40)
    info = drive(env, info, centre + [0, 0, 0.08], True, 3)
    assert info["privileged"]["grasped"] == 0
    if reopen:
        info = drive(env, info, centre + [0, 0, 0.012], False, 15)
    info = drive(env, info, centre + [0, 0, 0.012], True, 15)
    assert info["privileged"]["grasped"] >= 5
    z0 = env.cloth_vertices()[:, 2].mean()
    info = drive(env, info, centre + [0, 0, 0.2], True, 15)
    assert env.cloth_vertices()[:, 2].mean() > z0 + 0.05


def test_actions_of_the_wrong_shape_or_not_finite_are_refused(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, np.nan, 0, 0]))


def test_sensor_every_keeps_every_kth_sample_of_the_full_rate_stream():
    full = envs.make("cc", render=False)
    thin = envs.make("cc", render=False, sensor_every=5)
    assert thin.observation_space["x"].shape == (4, 31)
    of, _ = full.reset(seed=3)
    ot, _ = thin.reset(seed=3)
    np.testing.assert_allclose(ot["x_t"], [-0.03, -0.02, -0.01, 0.0], atol=1e-12)
    rng = np.random.default_rng(0)
    for step in range(3):
        a = rng.uniform(-1, 1, 5)
        of, *_ = full.step(a)
        ot, *_ = thin.step(a)
        # Physics is the same; only which physics steps are sampled differs.
        np.testing.assert_array_equal(ot["x"], of["x"][4::5])
        np.testing.assert_allclose(ot["x_t"], of["x_t"][4::5], atol=1e-12)
        np.testing.assert_allclose(ot["x_t"][-1], (step + 1) * 0.04, atol=1e-12)
    with pytest.raises(ValueError, match="divisor of N=20"):
        envs.make("cc", render=False, sensor_every=3)


@pytest.mark.slow
def test_scripted_expert_covers_the_block():
    env = envs.make("cc", render=False)
    expert = ClothExpert()
    r_max, r_sum = [], []
    for seed in range(10):
        _, info = env.reset(seed=40_000_000 + seed)
        rs = []
        while True:
            _, r, term, trunc, info = env.step(expert(info))
            rs.append(r)
            if term or trunc:
                break
        r_max.append(max(rs))
        r_sum.append(sum(rs))
    assert np.mean(np.array(r_max) >= 0.95) >= 0.9
    assert np.mean(r_sum) >= 37


def test_action_spec_stores_the_gripper_as_0_1_and_gives_it_back_as_logits():
    spec = envs.action_spec("cc")
    env_actions = np.array([[0.1, -0.2, 0.3, 2.0, -1.0], [0.0, 0.5, -1.0, -0.3, 0.4]])
    stored = spec.stored(env_actions)
    np.testing.assert_array_equal(stored[:, 3], [0.0, 1.0])
    np.testing.assert_array_equal(stored[:, :3], env_actions[:, :3])
    back = spec.for_env(stored)
    np.testing.assert_array_equal(back[:, 3:], [[1.0, -1.0], [-1.0, 1.0]])
    np.testing.assert_array_equal(spec.stored(back), stored)
    with pytest.raises(ValueError, match="5 dims"):
        spec.stored(np.zeros((2, 4)))


def test_collected_cloth_store_records_the_binary_gripper(tmp_path):
    from infuser.cli import build_parser
    from infuser.cli.train import _policy_config
    from infuser.sim.data import collect_to_store, load_episodes
    from infuser.sim.data.dataset import metadata

    out = tmp_path / "cc"
    cfg = envs.default_config("cc")
    stats = collect_to_store("cc", cfg, 1, out, workers=1, progress=False)
    assert stats["success"] == 1.0
    assert metadata(out)["action"] == {"continuous": 3, "binary": 1}
    (ep,) = load_episodes(out)
    u = np.asarray(ep.actions.values)
    assert u.shape == (cfg.max_steps, 4)
    assert set(np.unique(u[:, 3])) == {0.0, 1.0}  # the hand closes and opens again
    assert ep.images.values.shape[0] == cfg.max_steps // cfg.T  # the last is unseen
    # Parsed by the CLI's own parser, so the test sees every option `train` has.
    args = build_parser().parse_args(
        ["train", "--data", str(out), "--model", "sb", "--out", str(tmp_path / "m")]
    )
    assert _policy_config(args, [ep]).action == envs.action_spec("cc")
