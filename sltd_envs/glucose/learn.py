"""How the shipped target and expert policies of ``sltd/DiabetesDrift-v0`` are learned (build time).

``examples/glucose_policies.py`` runs :func:`learn_q` to write the files that
:mod:`sltd_envs.glucose.policies` loads; the envs never import this module.

How :func:`learn_q` learns (batch, finite-horizon, tabular over (t, s, a): 96 x 13 x 25):

1. Roll out ``n_episodes`` patients through the native vector env with the current
   greedy policy (:func:`~sltd_envs.glucose.policies.baseline_greedy` in round 0),
   perturbing each step's action with probability ``explore`` by one dose level up or
   down (bolus and basal independently, :func:`local_exploration`). Exploration stays
   local because uniform random doses (mean 0.09 U/min, four to eight times an
   adolescent's basal) drive most patients into severe hypoglycemia within hours, so the
   data would cover only dying patients.
2. :func:`n_step_q`: every collected step gets the n-step target
   ``r_t + ... + r_{t+n-1} + max_a' Q(t+n, s_{t+n}, a')`` (the plain return-to-go when
   the day ends first; a severe-glucose termination ends it), computed backward over
   ``t`` in one pass. ``Q(t, s, a)`` is the mean target of the steps at ``(s, a)`` within
   ``window`` steps of ``t``, minus one standard error, for cells with at least
   ``min_count`` samples; the ``max`` runs over those cells.
3. Take the greedy action where some action is supported, else keep the previous one.

``n_step = 1`` is ordinary (Watkins) Q-learning on the batch and ``n_step >= 96`` is
Monte-Carlo evaluation of the behaviour policy plus one greedy step (:func:`monte_carlo_q`,
the method of the previous shipped files); the tests check both limits against plain loops.

Why n = 48 steps (12 h). The 13 CGM bins alias insulin on board, insulin action and food
in the gut, so a bootstrapped ``max_a' Q(t+n, s_{t+n}, a')`` is right only if the dose
taken at ``t`` no longer acts at ``t+n``: otherwise the bin's value, learned mostly from
steps that did not take that dose, is credited to it. Rapid insulin is usually said to
act for about 4 h (n = 16), but in this model (simglucose's UVa/Padova, adolescent#001,
no meals, basal 0.005 U/min) the glucose lowered by one 15-minute step of 0.02 U/min
bottoms out at 4 h (step 16), is still at 48% of that dip at 8 h and at 12% at 12 h, when
the slowest insulin state (``XL``, insulin action on hepatic glucose production) has
delivered 95% of its action (the remote action ``X`` does so at 6.5 h). So n = 48 is where
a dose has acted; that impulse response of the model, not the policy values, fixes it
(the recommended 4 h was tried first; it bootstraps at the very peak of the dose's effect).
Measured comparison (``examples/glucose_policies.py --n-step N``, one round of 4000 days
per learner; values of target/expert on drifting (d) and stationary (s) days, 1000
evaluation days each, 2 s.e. 0.13 to 1.0; mean over learning seeds 0 to 4, whose spread is
larger than the 2 s.e.: the target's stationary value ranges over about 1.5 across seeds):

=====  ========  ========  ========  ========  ==============
n      target d  target s  expert d  expert s  expert - tar d
=====  ========  ========  ========  ========  ==============
1      -7.93     1.39      -9.07     0.79      -1.14
16     -9.12     0.60      -6.04     0.27       3.08
32     -8.94     1.69      -6.12     0.23       2.83
48     -9.92     1.52      -5.92     0.14       4.00
64     -9.70     1.51      -6.09     0.26       3.61
96     -9.70     1.55      -5.86     0.23       3.84
=====  ========  ========  ========  ========  ==============

One-step Q-learning (window 0) learns a good stationary target, but its drift expert is
*worse* than the target on drifting days (negative gap for every seed), which the study
cannot use. With n = 16 the target loses most of its stationary value (-0.76 for seed 0).
From n = 32 on the values agree within the seed spread; n = 48 keeps the largest expert
advantage on drifting days. With seed 0 (the shipped files) n = 48 gives target
-10.24 ± 0.95 (d) / 1.80 ± 0.15 (s) and expert -5.59 ± 0.81 (d) / 0.51 ± 0.24 (s). No
one-round learner above ends more than 1.4% of days in severe glucose. Repeated rounds of
collection and re-learning overshoot (n = 16 and 32, 3 rounds: targets -4.1 and -3.4 on
stationary days, up to 13.5% severe drifting days), so the shipped policies use one round.

Each shipped pair is learned under the reward it is evaluated on, with this same recipe
and seed: ``"risk_diff"`` (the env's default, 0.1.0's table; it telescopes: a day's
return is its first risk minus its last) and ``"normalized_risk"`` (the paper table's,
``2 * (26.5 - risk) / 96`` per step; ``examples/glucose_policies.py --reward
normalized_risk``). With ``normalized_risk`` the env itself pays the held-risk lump sum
on a severe termination, so the learner does not absorb (``absorb`` is only for
``"risk"``). The table above is for ``risk_diff``.
``reward="risk"`` (minus the risk index every step; a severe episode end then keeps its
last risk for the rest of the day, so that dying early does not look like escaping risk)
is available; measured on ``risk_diff`` it learned worse policies than the baseline it
started from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sltd_envs.glucose.policies import baseline_greedy
from sltd_envs.glucose.task import BASAL_LEVELS, BOLUS_LEVELS, HORIZON, N_ACTIONS, N_BINS

_N_BASAL = len(BASAL_LEVELS)
_N_BOLUS = len(BOLUS_LEVELS)


@dataclass
class Rollouts:
    """Per-step arrays of a batch of episodes, each of shape (T, N) (``states`` (T + 1, N)).

    Steps at or after an episode's ``lengths`` are padding.
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    lengths: np.ndarray
    original_patient: str | None = None  #: the env's fixed patient a (None: drawn)


def rollout(
    choose: Callable[[np.ndarray, int, np.random.Generator], np.ndarray],
    n_episodes: int,
    seed: int,
    *,
    drift: bool,
    reward: str = "risk_diff",
) -> Rollouts:
    """Roll ``n_episodes`` first episodes out through the native vector env.

    Args:
        choose: ``choose(obs, t, rng) -> actions`` for the (N,) observations at step t.
        n_episodes: Number of patients (sub-envs), one day each.
        seed: Seeds the env (meals, sensor noise, patient pairs) and, through a separate
            child of the same seed sequence, the action draws.
        drift: False for stationary patients.
        reward: The env's reward kind.
    """
    import gymnasium as gym

    import sltd_envs  # noqa: F401  (registers the env)

    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    envs = gym.make_vec(
        "sltd/DiabetesDrift-v0", num_envs=n_episodes, vectorization_mode="vector_entry_point", reward=reward
    )
    T, n = HORIZON, n_episodes
    states = np.zeros((T + 1, n), dtype=np.int64)
    actions = np.zeros((T, n), dtype=np.int64)
    rewards = np.zeros((T, n))
    terminated = np.zeros((T, n), dtype=bool)
    active = np.ones(n, dtype=bool)
    lengths = np.zeros(n, dtype=np.int64)
    original = getattr(envs.unwrapped, "original_patient", None)
    try:
        obs, _ = envs.reset(seed=int(env_seq.generate_state(1)[0]), options={"drift": drift})
        states[0] = obs
        for t in range(T):
            a = np.asarray(choose(obs, t, rng), dtype=np.int64)
            obs, r, term, trunc, _ = envs.step(a)
            actions[t], states[t + 1] = a, obs
            rewards[t] = np.where(active, r, 0.0)
            terminated[t] = active & term
            lengths += active
            active &= ~(term | trunc)
    finally:
        envs.close()
    return Rollouts(states, actions, rewards, terminated, lengths, original)


def local_exploration(greedy: np.ndarray, explore: float) -> Callable:
    """``choose`` for :func:`rollout`: the greedy action, moved one dose level with prob. ``explore``."""

    def choose(obs: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        a = greedy[t, obs]
        n = len(obs)
        move = rng.random(n) < explore
        bolus = np.clip(a // _N_BASAL + move * rng.integers(-1, 2, n), 0, _N_BOLUS - 1)
        basal = np.clip(a % _N_BASAL + move * rng.integers(-1, 2, n), 0, _N_BASAL - 1)
        return _N_BASAL * bolus + basal

    return choose


def _returns_to_go(data: Rollouts, absorb: bool) -> np.ndarray:
    """(T + 1, N) returns-to-go ``sum_{k >= t} r_k`` (row T and padding steps add zero)."""
    T = HORIZON
    rewards = data.rewards.copy()
    ends = np.flatnonzero(data.terminated.any(axis=0))
    if absorb and ends.size:
        # With reward="risk" a terminated day keeps its last reward to the end of the day.
        last = data.lengths[ends] - 1
        rewards[last, ends] *= T - last
    to_go = np.zeros((T + 1, rewards.shape[1]))
    to_go[:T] = np.cumsum(rewards[::-1], axis=0)[::-1]
    return to_go


def monte_carlo_q(
    data: Rollouts, *, window: int = 1, min_count: int = 30, penalty: float = 1.0, absorb: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Lower-confidence Monte-Carlo Q-values ``Q[t, s, a]`` and their sample counts.

    Args:
        data: Rollouts to learn from.
        window: Steps ``t'`` with ``|t' - t| <= window`` share their samples with ``t``.
        min_count: Cells with fewer samples get ``-inf``.
        penalty: Standard errors subtracted from each mean (pessimism against picking
            the luckiest of 25 noisy estimates).
        absorb: A terminated episode keeps its last reward for the remaining steps
            (with ``reward="risk"``, dying early must not look like escaping risk).
    """
    T, S, A = HORIZON, N_BINS, N_ACTIONS
    to_go = _returns_to_go(data, absorb)
    sums = np.zeros((3, T, S * A))
    for t in range(T):
        m = t < data.lengths
        _add_samples(sums, t, window, data.states[t, m] * A + data.actions[t, m], to_go[t, m])
    q = _lower_confidence(sums, min_count, penalty)
    return q.reshape(T, S, A), sums[0].reshape(T, S, A)


def _add_samples(sums: np.ndarray, t: int, window: int, cell: np.ndarray, y: np.ndarray) -> None:
    """Add the count, sum and sum of squares of ``y`` per cell to ``sums`` (3, T, S * A) within ``window`` of ``t``."""
    lo, hi = max(t - window, 0), min(t + window + 1, sums.shape[1])
    for row, w in zip(sums, (None, y, y * y), strict=True):
        row[lo:hi] += np.bincount(cell, w, minlength=sums.shape[2])


def _lower_confidence(sums: np.ndarray, min_count: int, penalty: float) -> np.ndarray:
    """Mean minus ``penalty`` standard errors from (count, sum, sum of squares); ``-inf`` below ``min_count``."""
    n, s1, s2 = sums
    mean = s1 / np.maximum(n, 1)
    se = np.sqrt(np.maximum(s2 / np.maximum(n, 1) - mean**2, 0.0) / np.maximum(n, 1))
    return np.where(n >= min_count, mean - penalty * se, -np.inf)


def _check_n_step(n_step: int, window: int) -> None:
    if n_step < 1:
        raise ValueError(f"n_step must be at least 1, got {n_step}")
    if not 0 <= window < n_step:
        raise ValueError(f"window must lie in [0, n_step), got window={window}, n_step={n_step}")


def n_step_q(
    data: Rollouts, *, n_step: int, window: int = 1, min_count: int = 30, penalty: float = 1.0, absorb: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Batch n-step Q-learning: lower-confidence ``Q[t, s, a]`` and sample counts.

    Each collected step ``(t, s_t, a_t)`` of an episode of length ``L`` gets the target

        ``G = r_t + ... + r_{t+n-1} + max_a' Q(t + n, s_{t+n}, a')``  if ``t + n < L``,
        ``G = r_t + ... + r_{L-1}`` (the plain return-to-go)          otherwise,

    so a severe-glucose termination or the end of the day ends the sum. ``Q(t, s, a)`` is
    the mean of the targets of the steps at ``(s, a)`` within ``window`` steps of ``t``,
    minus ``penalty`` standard errors, for cells with at least ``min_count`` samples
    (``-inf`` otherwise); the ``max`` runs over those supported cells. Where
    ``(t + n, s_{t+n})`` has no supported action, the step's own return-to-go stands in
    (the Monte-Carlo target) rather than dropping the sample. The table is computed
    backward over ``t`` in one pass: ``Q(t + n)`` is final before any target that needs it,
    which requires ``window < n_step``. The n rewards are the behaviour policy's
    (uncorrected n-step Q-learning, no importance weights); local exploration keeps them
    within one dose level of the greedy policy's, so ``Q`` is the value of about n steps
    of that policy followed by the greedy one.

    ``n_step = 1`` is ordinary (Watkins) Q-learning on the batch, converged;
    ``n_step >= HORIZON`` is :func:`monte_carlo_q`.

    Args:
        data: Rollouts to learn from.
        n_step: Bootstrap horizon n, in steps (>= 1).
        window: Steps ``t'`` with ``|t' - t| <= window`` share their samples with ``t``.
        min_count: Cells with fewer samples get ``-inf``.
        penalty: Standard errors subtracted from each mean (pessimism against picking,
            and bootstrapping from, the luckiest of 25 noisy estimates).
        absorb: A terminated episode keeps its last reward for the remaining steps.

    Returns:
        ``Q`` and the per-cell sample counts, each of shape (T, S, A).

    Raises:
        ValueError: If ``n_step < 1``, ``window < 0`` or ``window >= n_step``.
    """
    _check_n_step(n_step, window)
    T, S, A = HORIZON, N_BINS, N_ACTIONS
    to_go = _returns_to_go(data, absorb)
    lengths = data.lengths
    sums = np.zeros((3, T, S * A))
    q = np.full((T, S * A), -np.inf)
    v = np.full((T + 1, S), -np.inf)  # max_a Q(t, s, a) over supported cells

    def finalize(t: int) -> None:
        q[t] = _lower_confidence(sums[:, t], min_count, penalty)
        v[t] = q[t].reshape(S, A).max(axis=1)

    for u in range(T - 1, -1, -1):
        idx = np.flatnonzero(u < lengths)
        y = to_go[u, idx]
        k = u + n_step
        if k < T:
            boot = k < lengths[idx]
            j = idx[boot]
            tail = v[k, data.states[k, j]]  # final: Q(k) got its last samples at step k - window > u
            y = y.copy()
            y[boot] = np.where(np.isfinite(tail), to_go[u, j] - to_go[k, j] + tail, to_go[u, j])
        _add_samples(sums, u, window, data.states[u, idx] * A + data.actions[u, idx], y)
        if u + window < T:  # step u was the last contributor to Q(u + window)
            finalize(u + window)
    for t in range(min(window, T)):  # their windows are clipped at step 0
        finalize(t)
    return q.reshape(T, S, A), sums[0].reshape(T, S, A)


def learn_q(
    *,
    drift: bool,
    n_step: int = 48,
    n_episodes: int = 4000,
    rounds: int = 1,
    explore: float = 0.5,
    window: int = 1,
    min_count: int = 30,
    penalty: float = 1.0,
    reward: str = "risk_diff",
    seed: int = 0,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Learn (T, S) greedy actions by batch n-step Q-learning (see the module docstring).

    Args:
        drift: Learn on drifting days (expert) or on the original patient without
            drift (target).
        n_step: Bootstrap horizon of :func:`n_step_q` (``HORIZON``: Monte-Carlo).
        n_episodes: Patient-days collected per round.
        rounds: Rounds of collection (with the current greedy policy, explored) and
            re-learning.
        explore: Per-step probability of the one-level dose perturbation.
        window, min_count, penalty: As for :func:`n_step_q`.
        reward: The env reward learned on.
        seed: Seed of round 0; round ``k`` uses the ``k``-th child of its seed sequence.
        start: (T, S) greedy actions to start from (default
            :func:`~sltd_envs.glucose.policies.baseline_greedy`).

    Returns:
        The greedy actions and JSON-ready metadata describing how they were learned.

    Raises:
        ValueError: If ``n_step < 1`` or ``window`` is not in ``[0, n_step)``.
    """
    _check_n_step(n_step, window)
    greedy = baseline_greedy() if start is None else np.asarray(start, dtype=np.int64).copy()
    original = None
    round_seeds = np.random.SeedSequence(seed).generate_state(max(rounds, 1))
    for k in range(rounds):
        data = rollout(local_exploration(greedy, explore), n_episodes, int(round_seeds[k]), drift=drift, reward=reward)
        original = data.original_patient
        q, _ = n_step_q(
            data, n_step=n_step, window=window, min_count=min_count, penalty=penalty, absorb=reward == "risk"
        )
        supported = np.isfinite(q).any(axis=2)
        greedy = np.where(supported, np.argmax(q, axis=2), greedy)
    meta = {
        "method": f"n-step Q-learning (batch, tabular, n={n_step}): lower-confidence Q(t, s, a) + greedy",
        "n_step": int(n_step),
        "drift": bool(drift),
        "original_patient": original,
        "n_episodes": int(n_episodes),
        "rounds": int(rounds),
        "explore": float(explore),
        "window": int(window),
        "min_count": int(min_count),
        "penalty": float(penalty),
        "reward": reward,
        "seed": int(seed),
    }
    return greedy, meta
