"""agents.DisagreementDefer: the data-free rule "defer iff the greedy actions differ"."""

from __future__ import annotations

import numpy as np
import pytest

from agents import DeferralAgent, DeferralPolicy, DisagreementDefer, exact_value
from agents.experiments.registry import DEFAULT_METHODS, METHODS, OPT_IN_METHODS, fit_method_grid, make_agent
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.synthetic.model import exact_values


def oracle_decisions(tar, exp):
    """The documented rule, cell by cell: the target's first most probable action vs the expert's argmax set."""
    T, S, A = tar.shape
    out = np.zeros((T, S), dtype=bool)
    for t in range(T):
        for s in range(S):
            greedy = max(range(A), key=lambda a: (tar[t, s, a], -a))  # ties to the lowest index
            best = max(exp[t, s])
            out[t, s] = greedy not in [a for a in range(A) if exp[t, s, a] >= best - 1e-12]
    return out


def test_decisions_equal_a_plain_loop_on_synthetic(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    g = DisagreementDefer().fit(data, tar, exp)
    np.testing.assert_array_equal(g.decisions, oracle_decisions(tar.table, exp.table))
    np.testing.assert_array_equal(g.probabilities, g.decisions.astype(float))
    assert g.method == "DisagreementDefer" and g.params == {} and not g.permanent


@pytest.mark.parametrize("seed", range(5))
def test_decisions_equal_a_plain_loop_on_random_tables_with_ties(synthetic_batch, seed):
    _, _, _, data = synthetic_batch
    rng = np.random.default_rng(seed)
    T, S, A = data.horizon, data.n_states, data.n_actions
    # Probabilities on a coarse grid, so that both tables have ties in many cells.
    tar = rng.integers(0, 3, size=(T, S, A)).astype(float)
    exp = rng.integers(0, 3, size=(T, S, A)).astype(float)
    tar[tar.sum(-1) == 0], exp[exp.sum(-1) == 0] = 1.0, 1.0
    tar, exp = tar / tar.sum(-1, keepdims=True), exp / exp.sum(-1, keepdims=True)
    g = DisagreementDefer().fit(data, tar, exp)
    np.testing.assert_array_equal(g.decisions, oracle_decisions(tar, exp))


def test_ties_follow_the_documented_rule(synthetic_batch):
    _, _, _, data = synthetic_batch
    T, S = data.horizon, data.n_states
    cells = {
        (0, 0): ([0.5, 0.5], [0.5, 0.5], False),  # both tied: the target's a0 is among the expert's
        (0, 1): ([0.5, 0.5], [0.2, 0.8], True),  # the target's tie goes to a0, the expert plays a1
        (0, 2): ([0.2, 0.8], [0.5, 0.5], False),  # an indifferent expert never disagrees
        (0, 3): ([0.9, 0.1], [0.1, 0.9], True),
        (0, 4): ([0.9, 0.1], [0.6, 0.4], False),
    }
    tar, exp = np.full((T, S, 2), 0.5), np.full((T, S, 2), 0.5)
    for (t, s), (pt, pe, _) in cells.items():
        tar[t, s], exp[t, s] = pt, pe
    g = DisagreementDefer().fit(data, tar, exp)
    assert {c: bool(g.decisions[c]) for c in cells} == {c: want for c, (_, _, want) in cells.items()}


def test_the_exact_value_on_synthetic_is_the_defer_in_risky_rule(synthetic_batch):
    env, tar, exp, data = synthetic_batch
    g = DisagreementDefer().fit(data, tar, exp)
    # On Synthetic-v0 the greedy actions differ in exactly the risky states 2, 3, 4, at every step.
    want = np.zeros((data.horizon, data.n_states), dtype=bool)
    want[:, [2, 3, 4]] = True
    np.testing.assert_array_equal(g.decisions, want)
    P, R = env.unwrapped.transition_model()
    result = exact_value(P, R, tar, exp, g)
    assert result.value_mean == pytest.approx(9.003264829141786, abs=1e-9)
    assert result.value_mean == pytest.approx(exact_values()["defer_in_risky"], abs=1e-12)


def test_the_data_are_ignored_beyond_their_shape(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    a = DisagreementDefer().fit(data, tar, exp)
    b = DisagreementDefer().fit(data.select(np.array([0])), tar, exp)
    assert a == b


def test_fit_is_the_fit_grid_entry_and_the_grid_has_one_point(synthetic_batch):
    _, tar, exp, data = synthetic_batch
    agent = DisagreementDefer()
    assert isinstance(agent, DeferralAgent) and agent.grid_params == () and repr(agent) == "DisagreementDefer()"
    grid = agent.fit_grid(data, tar, exp)
    assert list(grid) == [()]
    assert agent.fit(data, tar, exp) == grid[()]
    with pytest.raises(TypeError, match="unexpected keyword argument 'cost'"):
        agent.fit_grid(data, tar, exp, cost=[0.0])
    with pytest.raises(TypeError, match="too many grid lists positionally"):
        agent.fit_grid(data, tar, exp, [0.0])


def test_save_load_round_trip(synthetic_batch, tmp_path):
    _, tar, exp, data = synthetic_batch
    g = DisagreementDefer().fit(data, tar, exp)
    back = DeferralPolicy.load(g.save(tmp_path / "g.npz"))
    assert back == g and back.method == "DisagreementDefer"
    np.testing.assert_array_equal(back.decisions, g.decisions)


def test_a_row_of_every_table(synthetic_batch):
    """The data-free rule is in the default methods: no claim stands unless SLTD beats it."""
    _, tar, exp, data = synthetic_batch
    assert "DisagreementDefer" in METHODS and "DisagreementDefer" in DEFAULT_METHODS
    assert "DisagreementDefer" not in OPT_IN_METHODS
    assert list(DEFAULT_METHODS) == [m for m in METHODS if m not in OPT_IN_METHODS]
    [(params, policy)] = fit_method_grid(make_agent("DisagreementDefer"), data, tar, exp)
    assert params == {} and policy == DisagreementDefer().fit(data, tar, exp)


@pytest.mark.parametrize(
    ("target", "expert", "error", "match"),
    [
        (np.full((14, 8, 2), 0.5), np.full((14, 8, 2), 0.5), ValueError, "horizon is 15 but the policies' is 14"),
        (np.full((15, 8, 2), 0.5), np.full((15, 8, 3), 1 / 3), ValueError, "differ in shape"),
        ("target", np.full((15, 8, 2), 0.5), TypeError, "target_policy must be a tabular policy"),
        (
            TabularPolicy(np.full((15, 8, 2), 0.5), env_id="sltd/Other-v0"),
            np.full((15, 8, 2), 0.5),
            ValueError,
            "belongs to 'sltd/Other-v0'",
        ),
    ],
)
def test_fit_checks_the_inputs(synthetic_batch, target, expert, error, match):
    _, _, _, data = synthetic_batch
    with pytest.raises(error, match=match):
        DisagreementDefer().fit(data, target, expert)
