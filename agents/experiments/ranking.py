"""One ranking of grid points: score every point, pick the best, evaluate it.

The paper picks the parameters with the highest value under the true dynamics. A
:class:`Ranking` scores every grid point one of three ways (:func:`score`):

* ``"exact"``: the exact value under the env's true tabular model (``transition_model()``);
* ``"mle"``: the exact value under a maximum-likelihood model of the env
  (:func:`mle_model`), the paper's protocol for real records (HIV);
* ``"mc"``: a Monte-Carlo screen of the whole grid, ``n_screen`` episodes per point on
  common random numbers (:func:`agents.evaluate_many`).

:func:`pick_best` then takes the ``n_finalists`` best by score, evaluates each with
``n_eval`` Monte-Carlo episodes and reports the best of those. Ties go to the higher
value, then the lower deferral frequency (deferring costs the expert's time, so at
equal value less of it is better), then the earlier grid point (among finalists: the
better-scored one). With one finalist (the default, and the only one for the
noise-free ``"exact"`` and ``"mle"`` scores) that is the best-scored point.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from agents._rollout import rollout_blocks
from agents.deferral import DeferralPolicy
from agents.evaluation import EvalResult, evaluate, evaluate_many, exact_values

HOW = ("exact", "mle", "mc")
MODEL_BATCH = 1000  #: sub-envs per vector-env batch when fitting the MLE model


@dataclass(frozen=True, eq=False)
class Ranking:
    """How grid points are scored, and how the chosen one is evaluated.

    Attributes:
        how: ``"exact"``, ``"mle"`` or ``"mc"`` (see the module docstring).
        model: ``(P, R, d0)`` of the ``"mle"`` ranking (:func:`mle_model`).
        n_screen: Episodes per grid point of the ``"mc"`` screen.
        screen_seed: Seed of the screen (one for every point: common random numbers).
        n_finalists: Best-scored points evaluated with ``n_eval`` episodes; the best wins.
        n_eval: Monte-Carlo episodes of the reported evaluation.
        eval_seed: Seed of the reported evaluation (one for every method).
    """

    how: str = "exact"
    model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    n_screen: int = 200
    screen_seed: int = 0
    n_finalists: int = 1
    n_eval: int = 1000
    eval_seed: int = 0


def score(
    env: gym.Env,
    target_policy: Any,
    expert_policy: Any,
    policies: Sequence[DeferralPolicy],
    how: str = "exact",
    *,
    model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    n_screen: int = 200,
    seed: int = 0,
) -> list[EvalResult]:
    """The ranking score of every policy of a grid (see the module docstring).

    Raises:
        ValueError: for an unknown ``how``, or ``"mle"`` without a model.
    """
    if how == "exact":
        P, R = env.unwrapped.transition_model()
        return exact_values(P, R, target_policy, expert_policy, policies)
    if how == "mle":
        if model is None:
            raise ValueError("the 'mle' ranking needs model=(P, R, d0), e.g. from mle_model")
        P, R, d0 = model
        return exact_values(P, R, target_policy, expert_policy, policies, d0)
    if how == "mc":
        return evaluate_many(env, target_policy, expert_policy, list(policies), n_episodes=n_screen, seed=seed)
    raise ValueError(f"how must be one of {HOW}, got {how!r}")


def _key(res: EvalResult) -> tuple[float, float]:
    return (res.value_mean, -res.defer_frequency)


def pick_best(
    scores: Sequence[EvalResult], final: Callable[[int], EvalResult], n_finalists: int = 1
) -> tuple[int, EvalResult]:
    """The best grid point and its final evaluation.

    Args:
        scores: One score per grid point (:func:`score`).
        final: Grid-point index -> its reported evaluation.
        n_finalists: The best-scored points to evaluate with ``final``.

    Returns:
        ``(index, final evaluation)`` of the best finalist, ties broken as the module
        docstring says.
    """
    order = sorted(range(len(scores)), key=lambda i: _key(scores[i]), reverse=True)  # stable: ties keep grid order
    finals = {i: final(i) for i in order[: max(1, n_finalists)]}
    best = max(finals, key=lambda i: _key(finals[i]))  # the first of equals, in rank order
    return best, finals[best]


def evaluator(
    env: gym.Env, target_policy: Any, expert_policy: Any, n_episodes: int, seed: int
) -> Callable[[DeferralPolicy], EvalResult]:
    """``evaluate`` with fixed episodes and seed, run once per distinct deferral rule."""
    cache: dict[tuple[bytes, bool, bytes | None], EvalResult] = {}

    def run(policy: DeferralPolicy) -> EvalResult:
        # The acting policy is part of the rule: equal decisions with another actor differ.
        acting = getattr(policy, "acting_policy", None)
        key = (policy.decisions.tobytes(), bool(policy.permanent), None if acting is None else acting.table.tobytes())
        if key not in cache:
            cache[key] = evaluate(env, target_policy, expert_policy, policy, n_episodes=n_episodes, seed=seed)
        return cache[key]

    return run


def select(
    env: gym.Env,
    target_policy: Any,
    expert_policy: Any,
    policies: Sequence[DeferralPolicy],
    ranking: Ranking,
    final: Callable[[DeferralPolicy], EvalResult] | None = None,
) -> tuple[list[EvalResult], int, EvalResult]:
    """Score a grid, pick the best point and evaluate it: ``(scores, best index, evaluation)``."""
    r = ranking
    if r.how == "mc" and r.screen_seed == r.eval_seed:
        # Reporting a figure measured on the episodes that chose it is a winner's curse.
        raise ValueError(f"the screen and the reported evaluation must use distinct seeds, both are {r.eval_seed}")
    final = final or evaluator(env, target_policy, expert_policy, r.n_eval, r.eval_seed)
    scores = score(
        env, target_policy, expert_policy, policies, r.how, model=r.model, n_screen=r.n_screen, seed=r.screen_seed
    )
    # Only a noisy (Monte-Carlo) score needs finalists. They are compared on a larger
    # *selection* sample (the screen's seed, n_eval episodes), never on the reporting one:
    # the winner alone is then evaluated on the reporting episodes.
    n_finalists = r.n_finalists if r.how == "mc" else 1
    if n_finalists > 1:
        selection = evaluator(env, target_policy, expert_policy, r.n_eval, r.screen_seed)
        best, _ = pick_best(scores, lambda i: selection(policies[i]), n_finalists)
    else:
        best, _ = pick_best(scores, lambda i: scores[i], 1)
    return scores, best, final(policies[best])


@dataclass
class _CoinFlip:
    """The behaviour mix of :func:`mle_model` as a rule: defer to the expert with probability 1/2."""

    rng: np.random.Generator

    def defer_batch(self, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.rng.random(len(obs)) >= 0.5


@functools.lru_cache(maxsize=2)  # a sweep screens every task of an env on the same model
def mle_model(
    env_id: str, n_episodes: int, seed: int, *, batch: int = MODEL_BATCH, **env_kwargs: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximum-likelihood tabular model of an env's MDP from vector-env rollouts.

    The behaviour policy follows the target or the expert with probability 1/2 at every
    step (both are ε-soft, so every action occurs). Episodes must run to the horizon (as
    the HIV envs' do). Unseen pairs fall back as :func:`model_from_counts` says: the
    model claims nothing about an action it never saw taken. Cached (the arrays are
    shared: do not modify them).

    Args:
        env_id: An env with a native vector env and Discrete observations (e.g.
            ``"sltd/HIV-CaseI-v0"`` with ``observation="grid"``).
        n_episodes: Rollouts to count.
        seed: Seeds the env batches and the behaviour draws (distinct streams).
        batch: Sub-envs per vector-env batch.
        **env_kwargs: Arguments of the env (e.g. ``observation="grid"``).

    Returns:
        ``(P, R, d0)``: transitions (T, S, A, S), expected rewards (T, S, A) and the
        empirical distribution of start states (S,).
    """
    env_seq, act_seq = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(act_seq)
    coin = _CoinFlip(rng)  # drawn before each step's action uniforms, from the same generator
    counts = r_sum = d0 = None
    done = 0
    while done < n_episodes:
        n = min(batch, n_episodes - done)
        envs = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **env_kwargs)
        u = envs.unwrapped
        T, S, A = u.target_policy.table.shape
        if counts is None:
            counts, r_sum, d0 = np.zeros((T, S, A, S)), np.zeros((T, S, A)), np.zeros(S)
        seed_k = int(env_seq.generate_state(1, np.uint32)[0]) + done
        roll = rollout_blocks(envs, u.target_policy, u.expert_policy, [coin], n, n, seed_k, None, rng, record=True)
        envs.close()
        obs, a = roll.record["observations"], roll.record["actions"]
        d0 += np.bincount(obs[:, 0], minlength=S)
        # Every episode runs all T steps; a cell's additions keep their episode order.
        steps = np.broadcast_to(np.arange(T), a.shape)
        np.add.at(counts, (steps, obs[:, :-1], a, obs[:, 1:]), 1.0)
        np.add.at(r_sum, (steps, obs[:, :-1], a), roll.record["rewards"])
        done += n
    P, R = model_from_counts(counts, r_sum)
    return P, R, d0 / d0.sum()


def model_from_counts(counts: np.ndarray, reward_sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood ``(P, R)`` from transition counts (T, S, A, S) and reward sums (T, S, A).

    A (t, s, a) without counts takes the counts of (s, a) pooled over t; an (s, a) never
    seen at all becomes a self-loop with zero reward.
    """
    pooled, pooled_r = counts.sum(axis=0), reward_sums.sum(axis=0)
    n_t, n_pooled = counts.sum(axis=-1), pooled.sum(axis=-1)
    seen, seen_pooled = n_t > 0, np.broadcast_to(n_pooled > 0, n_t.shape)
    P, R = np.zeros_like(counts), np.zeros_like(reward_sums)
    P[seen], R[seen] = counts[seen] / n_t[seen][:, None], reward_sums[seen] / n_t[seen]
    fall = ~seen & seen_pooled
    _, s, a = np.nonzero(fall)
    P[fall], R[fall] = pooled[s, a] / n_pooled[s, a][:, None], pooled_r[s, a] / n_pooled[s, a]
    t, s, a = np.nonzero(~seen_pooled)
    P[t, s, a, s] = 1.0
    return P, R
