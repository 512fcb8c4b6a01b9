"""sltd/DiabetesDrift-v0: model pieces, the MDP contract, the vector env and bad input."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import sltd_envs  # noqa: F401
from sltd_envs.glucose import devices, model, params, task
from sltd_envs.glucose.env import DiabetesDriftEnv, check_original
from sltd_envs.glucose.simulator import BatchSimulator, drift_weight
from sltd_envs.glucose.vector_env import DiabetesDriftVectorEnv

ENV_ID = "sltd/DiabetesDrift-v0"
A, B = "adolescent#001", "adolescent#007"


# --- installation ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("code", "banned"),
    [
        # Importing sltd_envs loads neither simglucose nor the glucose package itself.
        ("gym.make('sltd/Synthetic-v0')", "('simglucose', 'sltd_envs.glucose', 'matplotlib', 'gym.', 'pandas')"),
        # Stepping the diabetes env loads no simglucose, gym, matplotlib, pandas or pkg_resources.
        (
            "env = gym.make('sltd/DiabetesDrift-v0'); env.reset(seed=0); env.step(0)",
            "('simglucose', 'gym.', 'matplotlib', 'pandas', 'pkg_resources')",
        ),
    ],
    ids=["import", "glucose-env"],
)
def test_imports_stay_light(code, banned):
    check = (
        f"import sys, sltd_envs, gymnasium as gym; {code}; "
        f"bad = [m for m in sys.modules if (m + '.').startswith({banned}) or m == 'gym']; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", check], check=True)


def test_missing_simglucose_gives_the_install_command(monkeypatch):
    monkeypatch.setattr(params.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ImportError, match=r"pip install --no-deps simglucose==0\.2\.11"):
        params.simglucose_dir()


def test_patient_table_is_read_as_arrays():
    table = params.patient_table()
    assert len(table.names) == 30 and table.names[:10] == params.ADOLESCENTS
    assert table.params.shape == (30, len(table.param_names)) and table.x0.shape == (30, 13)
    assert not table.params.flags.writeable
    assert "Name" not in table.param_names and "patient_history" not in table.param_names
    row = table.index("adolescent#001")
    assert table.params[row, table.column("BW")] == pytest.approx(68.706)
    assert table.x0[row, 3] == pytest.approx(250.621836)  # Gp
    nav, pump = params.sensor_params("Navigator"), params.pump_params("Insulet")
    assert (nav.sample_time, nav.min_cgm, nav.max_cgm) == (1.0, 32.0, 600.0)
    assert (pump.max_bolus, pump.max_basal) == (30.0, 30.0)


# --- model -------------------------------------------------------------------------
def _coefficients(n: int, rng: np.random.Generator):
    sim = BatchSimulator(n)
    pairs = rng.integers(0, 10, size=(n, 2))
    sim.reset(rng, pairs, 5.0, True)
    w = rng.random(n)
    ext = sim.p_b + w * sim.p_diff
    cho = rng.choice([0.0, 5.0], size=n)
    qsto = rng.choice([0.0, 3e4], size=n)  # Dbar = 0 for some patients: kgut = kmax there
    food = np.where(qsto > 0, rng.random(n) * 50, 0.0)
    return model.minute_coefficients(ext, cho, rng.random(n) * 0.05, qsto, food)


def test_fast_rhs_matches_the_reference_form():
    rng = np.random.default_rng(0)
    c = _coefficients(64, rng)
    x0 = params.patient_table().x0[:10]
    for scale in (0.0, 0.5, 1.0, 3.0):
        x = (x0[rng.integers(0, 10, 64)] * (scale + rng.random((64, 13)))).T.copy()
        x[:, :5] *= rng.choice([-1.0, 1.0], size=(13, 5))  # negative compartments: the clamps
        x[0, :3] = [0.0, 2e4, 5e4]
        fast, ref = model.rhs(x, c), model.rhs_reference(x, c)
        np.testing.assert_allclose(fast, ref, rtol=1e-10, atol=1e-9)


def test_batch_equals_one_patient_at_a_time():
    n = 6
    meals = np.zeros((n, devices.MINUTES_PER_DAY))
    meals[:, 300:1000:350] = 50.0
    pairs = np.stack([np.arange(n), (np.arange(n) + 3) % 10], axis=1)
    batch = BatchSimulator(n)
    batch.reset(np.random.default_rng(5), pairs, 5.0, True, meals=meals)
    basal = np.linspace(0.0, 0.03, n)
    singles = []
    for i in range(n):
        s = BatchSimulator(1)
        s.reset(np.random.default_rng(9), pairs[i : i + 1], 5.0, True, meals=meals[i : i + 1])
        singles.append(s)
    for _ in range(20):
        tb = batch.advance(0.0, basal, 15)
        for i, s in enumerate(singles):
            ts = s.advance(0.0, basal[i : i + 1], 15)
            np.testing.assert_allclose(tb.bg[:, i], ts.bg[:, 0], rtol=1e-12)
    assert np.all(np.isfinite(batch.x))


def test_risk_values_and_floor():
    assert model.risk(70.0) == pytest.approx(7.76, abs=0.01)
    assert model.risk(180.0) == pytest.approx(7.73, abs=0.01)
    assert model.risk(112.5) == pytest.approx(0.0, abs=0.01)
    assert model.risk(20.0) == pytest.approx(100.0, rel=0.01)
    for bg in (0.0, -3.0, 0.5):
        assert model.risk(bg) == model.risk(model.RISK_BG_FLOOR)


# --- devices -----------------------------------------------------------------------
def test_cgm_noise_statistics():
    sensor = params.sensor_params("Navigator")
    n_read = 1441
    z = np.random.default_rng(0).standard_normal((400, devices.noise_innovations_needed(n_read)))
    noise = devices.cgm_noise(z, sensor, n_read)
    assert noise.shape == (400, n_read)
    assert 9.0 < noise.std() < 14.0  # simglucose: about 11.4 mg/dL
    lag1 = np.corrcoef(noise[:, :-1].ravel(), noise[:, 1:].ravel())[0, 1]
    assert lag1 > 0.99
    with pytest.raises(ValueError, match="need 101 innovations per patient for 1441 readings, got 5"):
        devices.cgm_noise(z[:, :5], sensor, n_read)


def test_random_meals_follow_the_scenario():
    times, amounts = devices.random_meals(np.random.default_rng(0), 20000)
    taken = amounts > 0
    np.testing.assert_allclose(taken.mean(axis=0), devices.MEAL_PROB, atol=0.02)
    assert np.all((times >= devices.MEAL_TIME_LB) & (times <= devices.MEAL_TIME_UB))
    np.testing.assert_allclose(np.median(times, axis=0), devices.MEAL_TIME_MU, atol=5)
    for j in (0, 2, 4):
        assert amounts[taken[:, j], j].mean() == pytest.approx(devices.MEAL_CHO_MU[j], abs=1.0)
    schedule = devices.meal_schedule(np.array([[100, 100, 200]]), np.array([[30.0, 10.0, 0.0]]))
    assert schedule[0, 100] == 30.0 and schedule.sum() == 30.0  # the first of two meals at one minute wins


def test_pump_limits():
    pump = params.pump_params("Insulet")
    np.testing.assert_allclose(devices.pump_rate([-1.0, 0.0, 0.01, 50.0], pump, "basal"), [0.0, 0.0, 0.01, 30.0])
    with pytest.raises(ValueError, match="kind must be 'bolus' or 'basal', got 'drip'"):
        devices.pump_rate(0.1, pump, "drip")


# --- the MDP ----------------------------------------------------------------------
def test_bins_are_a_complete_partition():
    assert task.N_BINS == 13
    edges = task.BG_BIN_EDGES
    assert np.all(np.diff(edges) > 0)
    assert task.glucose_bin(edges).tolist() == list(range(12))  # each edge closes its bin
    assert task.glucose_bin(edges + 1e-9).tolist() == list(range(1, 13))
    assert task.glucose_bin([330.0, 350.8, 365.4, 365.5]).tolist() == [11, 11, 11, 12]  # the paper's gap
    grid = np.linspace(0.01, 1000, 100001)
    bins = task.glucose_bin(grid)
    assert np.all(np.diff(bins) >= 0) and set(bins.tolist()) == set(range(13))


def test_actions_cover_zero_and_all_combinations():
    bolus, basal = task.action_doses(np.arange(task.N_ACTIONS))
    assert len(set(zip(bolus.tolist(), basal.tolist(), strict=True))) == 25
    assert bolus[0] == 0 and basal[0] == 0
    assert task.action_doses(7) == (task.BOLUS_LEVELS[1], task.BASAL_LEVELS[2])


def _run(env: gym.Env, action, seed=0, options=None):
    obs, info = env.reset(seed=seed, options=options)
    infos, rewards = [info], []
    while True:
        a = action(obs, info["t"]) if callable(action) else action
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            return infos, np.array(rewards), term, trunc


def test_risk_diff_telescopes_and_risk_reward():
    env = gym.make(ENV_ID)
    infos, rewards, _, _ = _run(env, 7, seed=3)
    assert rewards.sum() == pytest.approx(infos[0]["risk"] - infos[-1]["risk"], abs=1e-9)
    env = gym.make(ENV_ID, reward="risk")
    infos, rewards, _, _ = _run(env, 7, seed=3)
    np.testing.assert_allclose(rewards, [-i["risk"] for i in infos[1:]])


@pytest.mark.parametrize(("action", "low"), [(0, False), (24, True)])
def test_severe_glucose_terminates_and_stays_finite(action, low):
    env = gym.make(ENV_ID)
    infos, rewards, term, trunc = _run(env, action, seed=1, options={"patients": A, "drift": False})
    assert term and not trunc
    bg = infos[-1]["bg"]
    assert (bg < task.BG_MIN) if low else (bg > task.BG_MAX)
    for info in infos:
        assert all(np.isfinite(v) for v in info.values())
    assert np.all(np.isfinite(rewards))
    assert np.all(np.isfinite(env.unwrapped._sim.x))


def test_info_keys_and_drift_weight():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0, options={"patients": (A, B)})
    assert set(info) == {"t", "cgm", "bg", "risk", "drift_weight", "insulin", "cho", "patient_a", "patient_b"}
    assert (info["patient_a"], info["patient_b"]) == (0, 6)
    assert obs == task.glucose_bin(info["cgm"])
    for t in range(1, 6):
        obs, _, _, _, info = env.step(2)
        assert info["drift_weight"] == pytest.approx(drift_weight(15 * t - 1, 5.0))
        assert obs == task.glucose_bin(info["cgm"])
    _, info = env.reset(options={"patients": (A, B), "drift": False})
    env.step(2)
    assert env.unwrapped._sim.weights()[0] == 1.0
    _, info = env.reset(options={"patients": (A, B), "speed": 0.0})
    assert env.step(2)[4]["drift_weight"] == 1.0


def test_reset_options_last_one_episode():
    env = gym.make(ENV_ID, patients=(A, B))
    env.reset(seed=0, options={"patients": ("adolescent#003", "adolescent#004"), "speed": 20.0, "drift": False})
    u = env.unwrapped
    assert u._episode == ("adolescent#003", "adolescent#004", 20.0, False)
    env.reset()
    assert u._episode[2:] == (5.0, True) and set(u._episode[:2]) == {A, B}


def test_drawn_pairs_are_distinct_and_seeded():
    env = DiabetesDriftEnv()
    pairs = set()
    for seed in range(30):
        _, info = env.reset(seed=seed)
        assert info["patient_a"] != info["patient_b"]
        pairs.add((info["patient_a"], info["patient_b"]))
    assert len(pairs) > 10


def test_registered_env_fixes_the_original_patient():
    """The study's env: a is always adolescent#001, b is drawn (seeded) from the nine others."""
    env = gym.make(ENV_ID)
    assert env.spec.kwargs["original_patient"] == A
    assert env.unwrapped.original_patient == A
    drawn = []
    for seed in range(40):
        _, info = env.reset(seed=seed)
        assert info["patient_a"] == 0
        drawn.append(info["patient_b"])
    assert 0 not in drawn and len(set(drawn)) >= 7
    again = [env.reset(seed=seed)[1]["patient_b"] for seed in range(40)]
    assert again == drawn
    # Without drift the registered env is the original patient all day (the target's setting).
    env.reset(seed=0, options={"drift": False})
    assert env.unwrapped._episode[0] == A and not env.unwrapped._episode[3]
    # An explicit pair still overrides it, for one episode.
    _, info = env.reset(seed=0, options={"patients": ("adolescent#003", "adolescent#004")})
    assert (info["patient_a"], info["patient_b"]) == (2, 3)
    assert env.reset(seed=1)[1]["patient_a"] == 0


def test_original_patient_none_and_other_choices():
    env = gym.make(ENV_ID, original_patient=None)
    assert len({env.reset(seed=s)[1]["patient_a"] for s in range(30)}) > 3
    env = gym.make(ENV_ID, original_patient="adolescent#004", patients=("adolescent#004", B))
    for seed in range(5):
        _, info = env.reset(seed=seed)
        assert (info["patient_a"], info["patient_b"]) == (3, 6)
    # The original patient need not be in the pool: b is drawn from the pool.
    env = gym.make(ENV_ID, patients=("adolescent#002", "adolescent#003"))
    assert {env.reset(seed=s)[1]["patient_b"] for s in range(20)} == {1, 2}


def test_vector_env_fixes_the_original_patient():
    envs = gym.make_vec(ENV_ID, num_envs=64, vectorization_mode="vector_entry_point")
    assert envs.unwrapped.original_patient == A
    _, info = envs.reset(seed=0)
    assert np.all(info["patient_a"] == 0)
    assert 0 not in info["patient_b"] and len(set(info["patient_b"].tolist())) == 9
    free = gym.make_vec(ENV_ID, num_envs=64, vectorization_mode="vector_entry_point", original_patient=None)
    _, info = free.reset(seed=0)
    assert len(set(info["patient_a"].tolist())) > 3 and np.all(info["patient_a"] != info["patient_b"])


def test_policies_are_tabular():
    env = gym.make(ENV_ID).unwrapped
    for pol in (env.target_policy, env.expert_policy):
        assert pol.table.shape == (96, 13, 25)
        np.testing.assert_allclose(pol.table.sum(axis=-1), 1.0)


def test_render_rgb_array():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(8):
        env.step(7)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (480, 640, 3)
    assert frame.std() > 0


# --- bad input -----------------------------------------------------------------------
def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="unknown patient 'adult#099'"):
        gym.make(ENV_ID, patients=("adult#099", A))
    with pytest.raises(ValueError, match="speed must be finite and >= 0"):
        gym.make(ENV_ID, speed=-1.0)
    with pytest.raises(ValueError, match="reward must be one of"):
        gym.make(ENV_ID, reward="time-in-range")
    with pytest.raises(ValueError, match="at least two distinct"):
        gym.make(ENV_ID, patients=(A, A))
    with pytest.raises(ValueError, match="unknown original_patient 'adult#001'"):
        gym.make(ENV_ID, original_patient="adult#001")
    with pytest.raises(TypeError, match="original_patient must be a patient name or None"):
        gym.make(ENV_ID, original_patient=1)
    with pytest.raises(ValueError, match="no patient other than original_patient"):
        check_original(A, (A,))  # the env's pool check (two distinct names) comes first
    with pytest.raises(ValueError, match="unknown original_patient"):
        DiabetesDriftVectorEnv(num_envs=2, original_patient="nobody")
    env = gym.make(ENV_ID).unwrapped
    with pytest.raises(ValueError, match="unknown patient 'nobody'"):
        env.reset(options={"patients": ("nobody", A)})
    with pytest.raises(ValueError, match="speed must be finite and >= 0"):
        env.reset(options={"speed": -0.5})
    with pytest.raises(ValueError, match="speed must be finite and >= 0"):
        env.reset(options={"speed": float("nan")})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"patient": A})
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        DiabetesDriftEnv().step(0)
    env.reset(seed=0)
    for bad in (25, -1, 2.5, "3", None):
        with pytest.raises(ValueError, match="not in"):
            env.step(bad)


# --- vector env -------------------------------------------------------------------------
def test_make_vec_gives_the_native_vector_env():
    envs = gym.make_vec(ENV_ID, num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, DiabetesDriftVectorEnv)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (8,) and envs.observation_space.contains(obs)
    assert np.all(info["patient_a"] != info["patient_b"])
    obs2, _ = gym.make_vec(ENV_ID, num_envs=8, vectorization_mode="vector_entry_point").reset(seed=0)
    assert np.array_equal(obs, obs2)
    with pytest.raises(ValueError, match="not in"):
        envs.step(np.full(8, 25))
    with pytest.raises(ValueError, match="not in"):
        envs.step(np.zeros(3, dtype=int))


def test_vector_env_matches_the_single_env_mdp():
    n = 4
    envs = DiabetesDriftVectorEnv(num_envs=n)
    obs, info = envs.reset(seed=1, options={"patients": (A, B)})
    total = np.zeros(n)
    steps = 0
    while True:
        obs, r, term, trunc, info = envs.step(np.full(n, 7))
        total += r
        steps += 1
        assert np.array_equal(obs, task.glucose_bin(info["cgm"]))
        if term.any() or trunc.any():
            break
    assert steps == 96 and trunc.all() and np.all(info["t"] == 96)
    # Next-step autoreset: the following call resets, pays nothing and ignores the action.
    obs, r, term, trunc, info = envs.step(np.full(n, 24))
    assert np.all(info["t"] == 0) and np.all(r == 0) and not term.any() and not trunc.any()


def test_vector_env_same_step_autoreset_and_termination():
    envs = DiabetesDriftVectorEnv(num_envs=3, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=0, options={"patients": A, "drift": False})
    for _ in range(96):
        obs, r, term, trunc, info = envs.step(np.array([24, 24, 7]))
        assert np.all(np.isfinite(r))
        if term.any():
            break
    assert term[0] and term[1] and not term[2]
    assert info["_final_obs"].tolist() == [True, True, False]
    assert np.all(info["final_info"]["bg"][:2] < task.BG_MIN)
    assert info["t"][:2].tolist() == [0, 0]


def test_vector_env_replicas_repeat_a_lone_reset():
    # Block j of a replicated reset lives exactly the day of a lone reset with that seed.
    lone = DiabetesDriftVectorEnv(num_envs=3)
    rep = DiabetesDriftVectorEnv(num_envs=9)
    o1, i1 = lone.reset(seed=21)
    o3, i3 = rep.reset(seed=21, options={"replicas": 3})
    np.testing.assert_array_equal(np.tile(o1, 3), o3)
    np.testing.assert_array_equal(np.tile(i1["patient_b"], 3), i3["patient_b"])
    actions = np.random.default_rng(22).choice([0, 1, 5, 6], (40, 3))  # moderate doses: patients live
    alive = np.ones(3, dtype=bool)
    for a in actions:
        r1, r3 = lone.step(a), rep.step(np.tile(a, 3))
        for j in range(3):
            blk = slice(3 * j, 3 * j + 3)
            np.testing.assert_array_equal(r1[0][alive], r3[0][blk][alive])
            np.testing.assert_array_equal(r1[1][alive], r3[1][blk][alive])
            np.testing.assert_array_equal(r1[4]["bg"][alive], r3[4]["bg"][blk][alive])
        alive &= ~(r1[2] | r1[3])
    assert alive.any()  # the comparison covered live patients
    _, i_no = rep.reset(seed=21)  # without replicas the nine days differ
    assert not np.array_equal(i_no["cgm"][:3], i_no["cgm"][3:6])


def test_vector_env_bad_arguments():
    with pytest.raises(ValueError, match=r"max_episode_steps must be an integer in \[1, 96\], got 200"):
        DiabetesDriftVectorEnv(num_envs=2, max_episode_steps=200)
    with pytest.raises(ValueError, match="speed must be finite"):
        DiabetesDriftVectorEnv(num_envs=2, speed=-3)
    envs = DiabetesDriftVectorEnv(num_envs=2)
    with pytest.raises(ValueError, match="unknown patient"):
        envs.reset(options={"patients": [(A, B), (A, "x")]})
    with pytest.raises(ValueError, match="speed must be finite"):
        envs.reset(options={"speed": [1.0, -1.0]})
    for bad in (3, 0, 1.5, True):
        with pytest.raises(ValueError, match=r"options\['replicas'\] must be a positive integer dividing"):
            envs.reset(options={"replicas": bad})
