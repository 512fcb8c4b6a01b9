"""HIV model (issue 6, items 1, 2, 4-integrator and 7): Adams 2004, resistance, engine."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sltd_envs.hiv import CASES, Adams2004, GridDiscretizer, ResistanceModel, get_case
from sltd_envs.hiv import integrate as integ
from sltd_envs.hiv.cohort import OBS_HIGH, OBS_LOW, Cohort
from sltd_envs.hiv.drugs import N_REGIMENS, REGIMENS, efficacy_table, regimen_name
from sltd_envs.hiv.model import HEALTHY_STATE, STATE_NAMES, UNHEALTHY_STATE, _adams_rhs
from sltd_envs.hiv.resistance import mutation_matrix, strain_fitness

ADAMS_ACTIONS = [(0.0, 0.0), (0.7, 0.0), (0.0, 0.3), (0.7, 0.3)]


def test_parameters_are_the_issue_values_and_frozen():
    p = Adams2004()
    assert (p.lambda1, p.d1, p.k1, p.m1, p.rho1) == (1e4, 0.01, 8e-7, 1e-5, 1.0)
    assert (p.lambda2, p.d2, p.k2, p.f, p.m2, p.rho2) == (31.98, 0.01, 1e-4, 0.34, 1e-5, 1.0)
    assert (p.delta, p.NT, p.c, p.lambdaE, p.bE, p.Kb, p.dE, p.Kd, p.deltaE) == (
        0.7,
        100.0,
        13.0,
        1.0,
        0.3,
        100.0,
        0.25,
        500.0,
        0.1,
    )
    assert STATE_NAMES == ("T1", "T2", "T1*", "T2*", "V", "E")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.k1 = 1.0  # type: ignore[misc]


def test_published_equilibria_are_near_stationary():
    p = Adams2004()
    for state in (UNHEALTHY_STATE, HEALTHY_STATE):
        rel = np.abs(p.rhs(state, 0.0, 0.0)) / state
        assert rel.max() < 0.1  # the published states are rounded to whole cells


def _reference(model: Adams2004, seq: np.ndarray, rtol: float) -> np.ndarray:
    x, out = UNHEALTHY_STATE.copy(), []
    for a in seq:
        e1, e2 = ADAMS_ACTIONS[a]
        f = lambda _t, z, e1=e1, e2=e2: _adams_rhs(model, z, e1, e2)  # noqa: E731
        sol = solve_ivp(f, (0, 5), x, method="Radau", rtol=rtol, atol=1e-8)
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def _ours(model: Adams2004, seq: np.ndarray) -> np.ndarray:
    x, out = UNHEALTHY_STATE.copy(), []
    for a in seq:
        x = model.simulate(x, *ADAMS_ACTIONS[a], days=5.0)
        out.append(x)
    return np.array(out)


def test_simulate_matches_tight_reference_solve():
    seq = np.random.default_rng(101).integers(0, 4, 16)  # 16 five-day steps with switching
    model = Adams2004()
    err = np.abs(_ours(model, seq) / _reference(model, seq, rtol=1e-10) - 1).max()
    assert err < 1e-5


@pytest.mark.slow
def test_simulate_matches_tight_reference_solve_200_steps():
    seq = np.random.default_rng(102).integers(0, 4, 200)  # Adams/Ernst: 1000 days
    model = Adams2004()
    err = np.abs(_ours(model, seq) / _reference(model, seq, rtol=1e-12) - 1).max()
    assert err < 1e-5  # measured 1.1e-6


def test_one_strain_reduces_exactly_to_adams():
    one = ResistanceModel(mutation_rates=(), fitness_costs=())
    adams = Adams2004()
    rng = np.random.default_rng(103)
    states = UNHEALTHY_STATE * np.exp(rng.normal(0, 1, (50, 6)))
    for e1, e2 in [(0.0, 0.0), (0.7, 0.3), (0.95, 0.8), (0.3, 0.1)]:
        assert np.array_equal(one.rhs(states, e1, e2), adams.rhs(states, e1, e2))
    np.testing.assert_array_equal(
        one.simulate(UNHEALTHY_STATE, 0.7, 0.3, days=30.0), adams.simulate(UNHEALTHY_STATE, 0.7, 0.3, days=30.0)
    )
    assert one.state_names == STATE_NAMES


def test_multi_strain_with_no_mutation_and_one_seeded_strain_is_adams():
    model = ResistanceModel(mutation_rates=(0.0, 0.0), fitness_costs=(0.2, 0.2))
    x = model.initial_state(UNHEALTHY_STATE)  # no mutation, cost > 0: mutants absent
    assert np.all(x[[3, 4, 5, 7, 8, 9, 11, 12, 13]] == 0)
    d = model.rhs(x, 0.7, 0.3)
    ref = Adams2004().rhs(UNHEALTHY_STATE, 0.7, 0.3)
    np.testing.assert_allclose(d[[0, 1, 2, 6, 10, 14]], ref, rtol=1e-14)


def test_mutation_matrix_and_fitness():
    Q = mutation_matrix(np.array([1e-3, 2e-3]))
    np.testing.assert_allclose(Q.sum(axis=1), 1.0)
    assert Q[0, 3] == pytest.approx(1e-3 * 2e-3)
    np.testing.assert_allclose(strain_fitness(np.array([0.1, 0.2])), [1.0, 0.9, 0.8, 0.72])


def test_resistance_emerges_under_drug_pressure_only():
    model = ResistanceModel()
    e1, e2 = efficacy_table()
    x0 = model.initial_state(UNHEALTHY_STATE)
    S = model.n_strains

    def rt_fraction(x: np.ndarray) -> float:
        V = x[2 + 2 * S : 2 + 3 * S]
        return float((V[1] + V[3]) / V.sum())

    treated = model.simulate(x0, e1[0], e2[0], days=180.0)  # TDF+FTC+EFV
    untreated = model.simulate(x0, 0.0, 0.0, days=180.0)
    assert rt_fraction(x0) < 1e-2
    assert rt_fraction(treated) > 0.5  # the NNRTI/M184V strain took over
    assert rt_fraction(untreated) < 1e-2


ENGINES = [e for e in integ.ENGINES if e != "numba" or integ._numba_engine.HAVE_NUMBA]


def _batched_vs_reference(model: ResistanceModel, actions: list[int], engine: str) -> tuple[float, float]:
    e1, e2 = efficacy_table()
    x = model.initial_state(UNHEALTHY_STATE)
    y = np.log(x)[None]
    p = integ.ParamArrays(model.base, n=1)
    Q, w = model.mutation_matrix()[None], model.fitness()[None]
    S = model.n_strains
    err_vl, err_cd4 = 0.0, 0.0
    for a in actions:
        x = model.simulate(x, e1[a], e2[a], days=180.0, rtol=1e-9, atol=1e-9)
        y, _ = integ.advance(y, p, e1[a][None], e2[a][None], Q, w, 180.0, engine=engine)
        z = np.exp(y[0])
        vl = lambda s: np.log10(s[2 + 2 * S : 2 + 3 * S].sum())  # noqa: E731
        cd4 = lambda s: s[0] + s[2 : 2 + S].sum()  # noqa: E731
        err_vl = max(err_vl, abs(vl(z) - vl(x)))
        err_cd4 = max(err_cd4, abs(cd4(z) / cd4(x) - 1))
    return err_vl, err_cd4


@pytest.mark.parametrize("engine", ENGINES)
def test_batched_integrator_matches_reference(engine):
    err_vl, err_cd4 = _batched_vs_reference(ResistanceModel(), [0, 2], engine)
    assert err_vl < 0.05  # log10 copies/mL
    assert err_cd4 < 0.01  # relative


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
def test_batched_integrator_matches_reference_full_episode(engine):
    actions = list(np.random.default_rng(104).integers(0, N_REGIMENS, 28))
    err_vl, err_cd4 = _batched_vs_reference(ResistanceModel(), actions, engine)
    assert err_vl < 0.1  # log10 copies/mL
    assert err_cd4 < 0.03  # relative


@pytest.mark.skipif(not integ._numba_engine.HAVE_NUMBA, reason="numba (sltd[fast]) not installed")
def test_numba_engine_matches_numpy_engine():
    # Same method, controller and quadrature: only round-off differs (LU solves instead of
    # an explicit inverse), so trajectories, visit means and step counts agree closely,
    # including a patient whose virus is driven to the floor and one at the ceiling guard.
    model = ResistanceModel()
    e1, e2 = efficacy_table()
    rng = np.random.default_rng(106)
    n = 40
    x = model.initial_state(UNHEALTHY_STATE) * np.exp(rng.normal(0, 0.3, (n, 15)))
    p = integ.ParamArrays(model.base, {"k1": np.exp(rng.normal(0, 0.1, n)), "bE": np.exp(rng.normal(0, 0.1, n))})
    Q, w = np.repeat(model.mutation_matrix()[None], n, 0), np.repeat(model.fitness()[None], n, 0)
    ys = {e: np.log(x) for e in ("numba", "numpy")}
    for a in rng.integers(0, N_REGIMENS, (4, n)):
        eps1, eps2 = e1[a], e2[a]
        eps1[0], eps2[0] = 1.0, 1.0  # full suppression: populations reach the floor
        out = {e: integ.advance(ys[e], p, eps1, eps2, Q, w, 180.0, engine=e) for e in ys}
        (ya, sa), (yb, sb) = out["numba"], out["numpy"]
        np.testing.assert_allclose(ya, yb, rtol=0, atol=1e-9)
        for field in ("mean_viral_load", "mean_cd4", "mean_effectors"):
            np.testing.assert_allclose(getattr(sa, field), getattr(sb, field), rtol=1e-9)
        assert np.mean(sa.n_steps == sb.n_steps) > 0.95
        ys = {"numba": ya, "numpy": yb}
    # Without mutation (Q None) as well.
    y1 = np.log(UNHEALTHY_STATE)[None]
    p1 = integ.ParamArrays(Adams2004(), n=1)
    args = (p1, np.full((1, 1), 0.5), np.full((1, 1), 0.2), None, np.ones((1, 1)), 180.0)
    np.testing.assert_allclose(
        integ.advance(y1, *args, engine="numba")[0], integ.advance(y1, *args, engine="numpy")[0], atol=1e-9
    )


def test_unknown_engine_raises():
    p, y = integ.ParamArrays(Adams2004(), n=1), np.log(UNHEALTHY_STATE)[None]
    with pytest.raises(ValueError, match="engine must be one of"):
        integ.advance(y, p, np.zeros((1, 1)), np.zeros((1, 1)), None, np.ones((1, 1)), 1.0, engine="fortran")


def test_analytic_jacobian_matches_finite_differences():
    model = ResistanceModel()
    e1, e2 = efficacy_table()
    rng = np.random.default_rng(105)
    x = model.initial_state(UNHEALTHY_STATE) * np.exp(rng.normal(0, 1, (3, 15)))
    y = np.log(x)
    p = integ.ParamArrays(model.base, {"k1": np.exp(rng.normal(0, 0.1, 3))})
    Q, w = np.repeat(model.mutation_matrix()[None], 3, 0), np.repeat(model.fitness()[None], 3, 0)
    E1, E2 = e1[[0, 3, 17]], e2[[0, 3, 17]]
    J = integ.log_jacobian(y, p, E1, E2, Q, w)
    fd = np.empty_like(J)
    for j in range(15):
        d = np.zeros(15)
        d[j] = 1e-6
        fd[:, :, j] = (integ.log_rhs(y + d, p, E1, E2, Q, w) - integ.log_rhs(y - d, p, E1, E2, Q, w)) / 2e-6
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(fd).max())


def test_batch_does_not_change_a_patients_trajectory():
    case = CASES["II"]
    rngs = lambda: [np.random.default_rng(s) for s in (201, 202, 203)]  # noqa: E731
    batch = Cohort(case, 3)
    batch.reset_patients(np.arange(3), rngs())
    alone = Cohort(case, 1)
    alone.reset_patients(np.array([0]), [rngs()[1]])
    rb = batch.step(np.arange(3), np.array([0, 3, 17]))
    ra = alone.step(np.array([0]), np.array([3]))
    np.testing.assert_allclose(ra, rb[1:2], rtol=1e-12)
    np.testing.assert_allclose(alone.state(), batch.state([1]), rtol=1e-12)


def test_integrator_never_returns_nan_or_negative():
    model = ResistanceModel()
    y = np.log(model.initial_state(UNHEALTHY_STATE))[None]
    p = integ.ParamArrays(model.base, n=1)
    Q, w = model.mutation_matrix()[None], model.fitness()[None]
    for eps1, eps2 in [(1.0, 1.0), (0.0, 0.0), (1.0, 0.0)]:  # full suppression, then rebound
        y, summary = integ.advance(y, p, np.full((1, 4), eps1), np.full((1, 4), eps2), Q, w, 180.0)
        x = np.exp(y)
        assert np.all(np.isfinite(x)) and np.all(x > 0)
        assert np.isfinite(summary.mean_viral_load).all()
    x = Adams2004().simulate(UNHEALTHY_STATE, 1.0, 1.0, days=2000.0)  # the virus goes extinct
    assert np.all(np.isfinite(x)) and np.all(x > 0)


def test_cohort_observations_lie_in_bounds_and_are_seeded():
    def run(seed: int) -> np.ndarray:
        c = Cohort(CASES["I"], 2)
        c.reset_patients(np.arange(2), [np.random.default_rng(seed), np.random.default_rng(seed + 1)])
        c.step(np.arange(2), np.array([0, 12]))
        return c.observe()

    a, b = run(301), run(301)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, run(305))
    assert a.dtype == np.float32 and np.all(a >= OBS_LOW) and np.all(a <= OBS_HIGH)


# --- drugs and discretizer -----------------------------------------------------------------
def test_regimens_are_the_papers_table():
    assert len(REGIMENS) == 25
    assert regimen_name(0) == "TDF+FTC+EFV" and regimen_name(17) == "DTG+3TC+TDF"
    assert regimen_name(24) == "ddI+d4T+IDV/r"
    e1, e2 = efficacy_table()
    assert e1.shape == e2.shape == (25, 4)
    assert np.all((e1 >= 0) & (e1 <= 1) & (e2 >= 0) & (e2 <= 1))
    # Resistance never raises efficacy, with one documented exception: M184V (lumped into
    # the RT allele) makes the virus hypersusceptible to AZT (drugs.SUSCEPTIBILITY).
    azt = np.array(["AZT" in reg for reg in REGIMENS])
    assert np.all(e1[~azt, 1:] <= e1[~azt, :1] + 1e-15) and np.all(e2[:, 1:] <= e2[:, :1] + 1e-15)
    # Bliss: TDF (0.75) and FTC (0.70) alone give 1 - 0.25 * 0.30.
    assert e1[12, 0] == pytest.approx(1 - 0.25 * 0.30)


def test_discretizer_grid():
    d = GridDiscretizer()
    assert d.n_states == 100 and d.shape == (10, 10)
    assert d(np.array([1.69897, 0.0, 0, 0], dtype=np.float32)) == 0
    assert d(np.array([7.0, 2000.0, 0, 0])) == 99
    assert d(np.array([3.0, 100.0])) == 31  # edges go to the upper bin
    assert d.failing().sum() == 70 and not d.failing()[29] and d.failing()[30]
    assert d.cd4_low().reshape(10, 10)[:, :2].all() and not d.cd4_low().reshape(10, 10)[:, 2:].any()


# --- bad input -----------------------------------------------------------------------------
def test_malformed_state_raises():
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        Adams2004().simulate(np.ones(5), 0.0, 0.0, days=1.0)
    with pytest.raises(ValueError, match="NaN or inf"):
        Adams2004().rhs(np.array([1, 1, 1, 1, np.nan, 1.0]), 0.0, 0.0)
    with pytest.raises(ValueError, match=r"shape \(15,\)"):
        ResistanceModel().simulate(UNHEALTHY_STATE, 0.0, 0.0, days=1.0)
    with pytest.raises(ValueError, match="state must be numeric with 6 compartments"):
        Adams2004().rhs(["a"] * 6, 0.0, 0.0)


def test_negative_compartment_raises():
    bad = UNHEALTHY_STATE.copy()
    bad[4] = -1.0
    with pytest.raises(ValueError, match=r"negative compartment \(index \[4\]\)"):
        Adams2004().simulate(bad, 0.7, 0.3, days=5.0)
    with pytest.raises(ValueError, match="negative compartment"):
        ResistanceModel().initial_state(bad)


def test_bad_efficacy_duration_and_parameters_raise():
    with pytest.raises(ValueError, match=r"eps1 must lie in \[0, 1\]"):
        Adams2004().rhs(UNHEALTHY_STATE, 1.5, 0.0)
    with pytest.raises(ValueError, match="days must be a positive"):
        Adams2004().simulate(UNHEALTHY_STATE, 0.0, 0.0, days=0.0)
    with pytest.raises(ValueError, match="k1 must be finite and >= 0"):
        Adams2004(k1=-1.0)
    with pytest.raises(ValueError, match="one efficacy per strain"):
        ResistanceModel().rhs(ResistanceModel().initial_state(UNHEALTHY_STATE), [0.1, 0.2], 0.0)
    with pytest.raises(ValueError, match="one entry per locus"):
        ResistanceModel(mutation_rates=(1e-5,), fitness_costs=(0.1, 0.2))
    with pytest.raises(ValueError, match="fitness_costs must lie"):
        ResistanceModel(fitness_costs=(1.0, 0.1))
    p, y = integ.ParamArrays(Adams2004(), n=1), np.log(UNHEALTHY_STATE)[None]
    with pytest.raises(ValueError, match="days must be a positive"):
        integ.advance(y, p, np.zeros((1, 1)), np.zeros((1, 1)), None, np.ones((1, 1)), 0.0)


def test_unknown_case_raises():
    with pytest.raises(ValueError, match=r"unknown case 'III'; expected one of \['I', 'II'\]"):
        get_case("III")
    assert get_case("II") is CASES["II"]
