"""Where the batch data identify the target's behaviour: :func:`identifiability` and :func:`identifiable_share`.

The batch data are logged by the expert, so the target's value at a cell (t, s) can only
be estimated from data where the target's own actions were logged there. Elsewhere every
model-based method (SLTD included) falls back on its prior, and its deferral decisions say
more about the prior than about the data. :func:`identifiability` marks the cells where the
data speak; :func:`identifiable_share` says how much of a composed policy's expected
visits fall in such cells, the figure a table prints beside a method's value.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents._rollout import is_permanent
from agents.deferral import acting_table
from agents.evaluation import initial_distribution
from sltd_envs.core.checks import check_bool, check_int, check_real
from sltd_envs.core.policies import check_fit_inputs, policy_table
from sltd_envs.core.tabular import mixture_table, validate_model

#: Relative slack on ``1 - mass``, so that the float rounding of e.g. ``1 - 0.95`` never flips a
#: cell; with ``mass=1`` the bound is exactly 0 and every action in the support must be logged.
MASS_RTOL = 1e-9


def action_counts(dataset: Any, *, pool_steps: bool = False) -> np.ndarray:
    """How often each action was logged in each cell: (T, S, A) int64 (the same for every t if ``pool_steps``)."""
    T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
    tr = dataset.transitions()
    t = tr["t"].astype(np.int64)
    s = (tr["obs"] - dataset.observation_space.start).astype(np.int64)
    a = (tr["action"] - dataset.action_space.start).astype(np.int64)
    counts = np.bincount((t * S + s) * A + a, minlength=T * S * A).reshape(T, S, A)
    if pool_steps:
        counts = np.broadcast_to(counts.sum(axis=0), (T, S, A)).copy()
    return counts


def identifiability(
    dataset: Any,
    target_policy: Any,
    min_count: int = 1,
    mass: float = 0.95,
    pool_steps: bool = False,
    *,
    deferral_policy: Any = None,
) -> np.ndarray:
    """Which cells (t, s) the batch data identify the target's behaviour in.

    A cell is identifiable where at least ``mass`` of the target's probability
    ``pi_tar(. | s, t)`` falls on actions logged at (t, s) at least ``min_count`` times.
    With ``mass=1`` that means every action in the target's support (an action of
    probability 0 never needs data). The default 0.95 exists because an ε-soft target puts
    ε/A on every action: with ``mass=1`` it would be identifiable only where the expert logged
    every single action, i.e. practically never with few data. A cell never visited in the
    data is never identifiable.

    Args:
        dataset: An :class:`~agents.EpisodeDataset` with Discrete observations.
        target_policy: A tabular policy (``.table``) or a (T, S, A) array matching the dataset.
        min_count: How many logged steps an action needs in a cell to count as observed (>= 1).
        mass: The share of the target's probability that must be observed, in (0, 1].
        pool_steps: Count the logged actions of a state over all steps t (for models that
            share the target's value across steps, e.g. SLTD-stationary), not per (t, s).
        deferral_policy: A rule whose own ``acting_policy`` (e.g. Mozannar's recommender)
            acts where it does not defer: that policy's behaviour is then what must be
            identified, and it replaces the target here. ``None``, or a rule without one,
            keeps the target.

    Returns:
        A (T, S) boolean array.

    Raises:
        TypeError: for a dataset that is not one, a policy without a table, a
            non-integer ``min_count``, a non-real ``mass`` or a non-bool ``pool_steps``.
        ValueError: for non-Discrete observations, sizes or env ids that disagree between
            the dataset and the policy, ``min_count < 1`` or ``mass`` outside (0, 1].

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import collect, identifiability
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> data = collect(env, env.unwrapped.expert_policy, n_episodes=20, seed=0)
        >>> identifiability(data, env.unwrapped.target_policy).shape
        (15, 8)
    """
    # The target stands in for the expert too: the checks are the agents' own, so a user gets
    # the same message for the same mistake.
    target, _ = check_fit_inputs(dataset, target_policy, target_policy, who="identifiability")
    target = acting_table(deferral_policy, target)  # the policy that acts where the rule does not defer
    min_count = check_int(min_count, "min_count", minimum=1)
    mass = check_real(mass, "mass", minimum=0, strict=True)
    if mass > 1:
        raise ValueError(f"mass must be <= 1, got {mass}")
    pool_steps = check_bool(pool_steps, "pool_steps")
    observed = action_counts(dataset, pool_steps=pool_steps) >= min_count
    # The unobserved mass, summed directly (not 1 - observed mass), is exactly 0 when the
    # whole support is observed, so mass=1 needs no special case.
    unobserved = np.where(observed, 0.0, target).sum(axis=-1)
    return unobserved <= (1 - mass) * (1 + MASS_RTOL)


def visit_occupancy(
    P: np.ndarray,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: Any,
    initial_state: int | np.ndarray = 0,
    *,
    permanent: bool | None = None,
) -> np.ndarray:
    """Expected visits ``d_t(s)`` of every cell under the composed policy, (T, S); each row sums to 1.

    A per-step rule mixes the two policies cell by cell; a permanent one (``permanent``, or
    the rule's own flag when ``None``) is tracked in two modes, as :func:`agents.exact_value`
    does: not handed over yet, and handed over for good. A rule with its own
    ``acting_policy`` acts with it, instead of the target, where it does not defer.

    Raises:
        ValueError: for shapes that disagree or a bad model or initial state.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 4:
        raise ValueError(f"P must have shape (T, S, A, S), got {P.shape}")
    P, _ = validate_model(P, np.zeros(P.shape[:3]))
    T, S, A, _ = P.shape
    tar = policy_table(target_policy, "target_policy")
    exp = policy_table(expert_policy, "expert_policy")
    if tar.shape != (T, S, A) or exp.shape != (T, S, A):
        raise ValueError(f"policy tables must have shape {(T, S, A)}, got {tar.shape} and {exp.shape}")
    tar = acting_table(deferral_policy, tar)  # the policy that acts where the rule does not defer
    g = np.asarray(getattr(deferral_policy, "decisions", deferral_policy), dtype=np.float64)
    if g.shape != (T, S) or np.any(g < 0) or np.any(g > 1):
        raise ValueError(f"deferral decisions must have shape {(T, S)} and lie in [0, 1], got shape {g.shape}")
    d0 = initial_distribution(initial_state, S)
    permanent = is_permanent(deferral_policy) if permanent is None else check_bool(permanent, "permanent")
    visits = np.zeros((T, S))
    if not permanent:
        mix = mixture_table(tar, exp, g)
        d = d0
        for t in range(T):
            visits[t] = d
            d = np.einsum("s,sa,sax->x", d, mix[t], P[t])
        return visits
    m0, m1 = d0, np.zeros(S)  # not handed over yet / handed over for good
    for t in range(T):
        visits[t] = m0 + m1
        handed = m1 + m0 * g[t]  # a hand-over at t lets the expert act from t on
        m0, m1 = (
            np.einsum("s,sa,sax->x", m0 * (1 - g[t]), tar[t], P[t]),
            np.einsum("s,sa,sax->x", handed, exp[t], P[t]),
        )
    return visits


def identifiable_share(
    P: np.ndarray,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: Any,
    identifiable: np.ndarray,
    initial_state: int | np.ndarray = 0,
    *,
    permanent: bool | None = None,
) -> float:
    """The share of the composed policy's expected visits that fall in identifiable cells.

    Exact, on a tabular model: the occupancy of :func:`visit_occupancy` (every visited cell,
    whoever acts there, since a deferral decision is only as good as the target's value
    estimate in its cell) weighted by the ``identifiable`` mask and divided by the horizon.

    Args:
        P: Transitions (T, S, A, S) of the model the visits are computed on.
        target_policy, expert_policy: Tabular policies or (T, S, A) arrays.
        deferral_policy: A :class:`~agents.DeferralPolicy` or (T, S) decisions (or probabilities).
        identifiable: The (T, S) boolean mask, e.g. from :func:`identifiability`.
        initial_state: A start state index or an initial distribution (S,).
        permanent: Whether the first deferral hands over for good; ``None`` reads the rule's flag.

    Returns:
        A number in [0, 1].

    Raises:
        TypeError: for a mask that is not boolean.
        ValueError: for a mask of the wrong shape, and as :func:`visit_occupancy`.
    """
    visits = visit_occupancy(P, target_policy, expert_policy, deferral_policy, initial_state, permanent=permanent)
    mask = np.asarray(identifiable)
    if mask.dtype != bool:
        raise TypeError(f"identifiable must be a boolean (T, S) array, got dtype {mask.dtype}")
    if mask.shape != visits.shape:
        raise ValueError(f"identifiable must have shape {visits.shape}, got {mask.shape}")
    return float((visits * mask).sum() / visits.sum())
