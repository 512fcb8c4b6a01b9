"""What the tabular baselines share: myopic costs, (state, step) features and the solver.

The input checks live in :mod:`sltd_envs.core.checks` and
:func:`sltd_envs.core.policies.check_fit_inputs`, shared with :class:`agents.SLTD`, so a
user gets the same error from every agent for the same mistake.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import minimize

from agents.data import EpisodeDataset

#: Feature maps of (state, step) for the supervised baselines.
FEATURES = ("onehot", "additive")


def logged_steps(dataset: EpisodeDataset) -> dict[str, np.ndarray]:
    """Zero-based ``t``, ``s``, ``a`` and ``r`` of every logged step."""
    tr = dataset.transitions()
    return {
        "t": tr["t"].astype(np.int64),
        "s": (tr["obs"] - dataset.observation_space.start).astype(np.int64),
        "a": (tr["action"] - dataset.action_space.start).astype(np.int64),
        "r": tr["reward"].astype(np.float64),
    }


def myopic_rewards(dataset: EpisodeDataset) -> np.ndarray:
    """Empirical immediate reward ``r^(t, s, a)``, shape (T, S, A), from the logged steps.

    The mean logged reward of each (t, s, a). An action the expert never took in (t, s)
    gets the mean over the actions it did take there (no evidence of an action effect,
    so none is invented); a (t, s) never visited gets the mean of all logged rewards
    (such cells carry no training weight anyway). The empirical mean, not the SLTD
    posterior mean, is used on purpose: the posterior's reward prior pulls rarely tried
    actions towards the average reward, which would hand a myopic learner an action
    effect that is only prior noise.
    """
    T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
    d = logged_steps(dataset)
    tot = np.zeros((T, S, A))
    n = np.zeros((T, S, A))
    np.add.at(tot, (d["t"], d["s"], d["a"]), d["r"])
    np.add.at(n, (d["t"], d["s"], d["a"]), 1.0)
    overall = float(d["r"].mean()) if d["r"].size else 0.0
    cell_n = n.sum(axis=-1, keepdims=True)
    cell_mean = np.divide(tot.sum(axis=-1, keepdims=True), cell_n, out=np.full((T, S, 1), overall), where=cell_n > 0)
    return np.divide(tot, n, out=np.broadcast_to(cell_mean, (T, S, A)).copy(), where=n > 0)


def feature_matrix(horizon: int, n_states: int, kind: str) -> np.ndarray:
    """Features of every (t, s) cell, one row per cell in the order ``t * S + s``.

    ``"onehot"``: one indicator per (state, step) pair, a tabular model (T·S features).
    ``"additive"``: one indicator per state plus one per step plus a bias (S + T + 1
    features), a model that shares strength across steps but cannot express
    state-step interactions.
    """
    if kind not in FEATURES:
        raise ValueError(f"features must be one of {FEATURES}, got {kind!r}")
    T, S = horizon, n_states
    if kind == "onehot":
        return np.eye(T * S)
    t, s = np.divmod(np.arange(T * S), S)
    return np.hstack([np.eye(S)[s], np.eye(T)[t], np.ones((T * S, 1))])


def sigmoid(z: np.ndarray) -> np.ndarray:
    """The logistic function, without overflow."""
    return 0.5 * (1 + np.tanh(z / 2))


def lbfgs(objective: Callable[..., tuple[float, np.ndarray]], n_params: int, *args: Any) -> np.ndarray:
    """The minimizer of a smooth ``objective(x, *args) -> (value, gradient)``: L-BFGS from 0, tight tolerances."""
    options = {"maxiter": 10_000, "gtol": 1e-12, "ftol": 1e-15}
    return minimize(objective, np.zeros(n_params), args=args, jac=True, method="L-BFGS-B", options=options).x


#: Training labels of the supervised baselines (``label=``); see :func:`step_labels`.
LABELS = ("expert_action", "next_reward", "return_to_go", "immediate_reward")
#: The labels whose value is a reward (their cells need the target's action logged).
REWARD_LABELS = ("next_reward", "return_to_go", "immediate_reward")
#: Labels that look only at the first reward(s) an action affects: a baseline trained on
#: them is myopic. ``"return_to_go"`` is not (it sums the logged rewards to the episode's
#: end, under the expert's own later actions).
MYOPIC_LABELS = ("expert_action", "next_reward", "immediate_reward")
#: What a baseline decides in a cell its label leaves unidentified (``unidentified=``):
#: ``"prior"`` the fitted model's own value there (no training weight: its L2 prior and
#: whatever the features share from other cells), ``"defer"`` always defer, ``"target"``
#: never defer, ``"pooled"`` 0.1.0's choice (the cell's mean label over the expert's logged
#: actions stands in for the unlogged ones, i.e. no action effect is assumed, and the cell
#: is trained on as if identified).
UNIDENTIFIED = ("prior", "defer", "target", "pooled")
#: The floor δ of the probabilities in the log-loss ``-log max(pi(y | s, t), δ)`` of the
#: ``"expert_action"`` label: a policy that puts no mass on the logged action pays
#: ``-log δ ≈ 6.9`` for it instead of an infinite loss (which would make one stray action
#: decide a whole cell). 10^-3 is far below every ε/A of the shipped ε-soft policies
#: (the smallest is 0.05 / 25 = 2·10^-3 on Diabetes), so it only bites on zero entries.
LOG_LOSS_DELTA = 1e-3


def check_choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    """``value`` if it is one of ``choices``, else a clear error naming ``name``.

    Raises:
        TypeError: for a value that is not a string.
        ValueError: for a string that is not one of ``choices``.
    """
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a string, one of {choices}, got {type(value).__name__}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_counterfactual(counterfactual: Any, label: str, unidentified: str) -> str | None:
    """A checked ``counterfactual=`` of the supervised baselines.

    Raises:
        ValueError: for an unknown value, or ``"additive"`` with the ``"expert_action"``
            label (its labels are never counterfactual) or with ``unidentified="pooled"``
            (which fills the unlogged outcomes its own way).
    """
    if counterfactual is not None and counterfactual not in COUNTERFACTUALS:
        raise ValueError(f"counterfactual must be one of {COUNTERFACTUALS}, got {counterfactual!r}")
    if counterfactual is not None and label == "expert_action":
        raise ValueError("counterfactual='additive' estimates unlogged rewards; the 'expert_action' label has none")
    if counterfactual is not None and unidentified == "pooled":
        raise ValueError("counterfactual='additive' and unidentified='pooled' both fill unlogged rewards; pick one")
    return counterfactual


def reward_inputs(dataset: EpisodeDataset) -> str:
    """What the dataset's step reward depends on: ``metadata["reward_inputs"]``, ``"state_action"`` if absent.

    ``collect`` records the env's declaration (``"state"``, ``"state_action"`` or
    ``"next_state"``); a dataset without it (older files, records from elsewhere) is taken
    to have a reward of (s, a), the assumption that never hides an action effect.

    Raises:
        ValueError: for a declaration that is none of the three.
    """
    value = dataset.metadata.get("reward_inputs", "state_action")
    if value not in ("state", "state_action", "next_state"):
        raise ValueError(
            f"dataset.metadata['reward_inputs'] must be 'state', 'state_action' or 'next_state', got {value!r}"
        )
    return value


def step_labels(dataset: EpisodeDataset, label: str) -> np.ndarray:
    """The reward label of every logged step, (N,) in the order of :func:`logged_steps`.

    * ``"immediate_reward"``: the step's own reward r_t (0.1.0's label).
    * ``"next_reward"``: the first reward the step's action affects. Where the dataset
      declares ``reward_inputs == "state"`` (r_t = r(s_t), which the action a_t cannot
      change), that is r_{t+1}, the reward logged at the episode's next step; the last
      step of an episode has no later reward in the episode, so its label is 0 (its
      action changes nothing the return counts). For ``"state_action"`` and
      ``"next_state"`` rewards the action already affects r_t, which is the label.
    * ``"return_to_go"``: the sum of the logged rewards from the step to the episode's
      end (undiscounted, as the values are). It is *not* myopic: it credits an action with
      everything that followed under the expert's later actions.

    Raises:
        ValueError: for ``"expert_action"`` (not a reward) or an unknown label.
    """
    check_choice(label, "label", REWARD_LABELS)
    r = np.asarray(dataset.rewards, dtype=np.float64)
    if label == "immediate_reward" or (label == "next_reward" and reward_inputs(dataset) != "state"):
        return r.copy()
    lengths = np.asarray(dataset.episode_lengths, dtype=np.int64)
    ends = np.cumsum(lengths)  # one past each episode's last step
    if label == "next_reward":
        out = np.zeros_like(r)
        out[:-1] = r[1:]
        out[ends - 1] = 0.0  # no later reward inside the episode
        return out
    # Return to go: a reversed cumulative sum restarted at every episode's end.
    out = np.empty_like(r)
    for start, stop in zip(ends - lengths, ends, strict=True):
        out[start:stop] = np.cumsum(r[start:stop][::-1])[::-1]
    return out


def cell_label_means(dataset: EpisodeDataset, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean label and count of every logged (t, s, a): ``(mean (T, S, A), n (T, S, A))``; mean is 0 where n = 0."""
    T, S, A = dataset.horizon, dataset.n_states, dataset.n_actions
    d = logged_steps(dataset)
    tot = np.zeros((T, S, A))
    n = np.zeros((T, S, A))
    np.add.at(tot, (d["t"], d["s"], d["a"]), values)
    np.add.at(n, (d["t"], d["s"], d["a"]), 1.0)
    return np.divide(tot, n, out=np.zeros_like(tot), where=n > 0), n


def label_identified(label: str, counts: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The (T, S) cells where the data carry the label's signal.

    For a reward label, the target's greedy action (its most probable, ties to the lowest
    index) must have been logged in the cell: otherwise the target's outcome there is never
    observed, only guessed. For ``"expert_action"`` the label (the logged action) is
    observed on every logged step, so every visited cell is identified.

    Args:
        label: One of :data:`LABELS`.
        counts: (T, S, A) logged-step counts.
        target: (T, S, A) target table.
    """
    if label == "expert_action":
        return counts.sum(axis=-1) > 0
    greedy = np.argmax(target, axis=-1)
    return np.take_along_axis(counts, greedy[..., None], axis=-1)[..., 0] > 0


def greedy_table(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """(T, S, A) deterministic table putting probability 1 on ``actions[t, s]``."""
    return np.eye(n_actions)[np.asarray(actions, dtype=np.int64)]


def pooled_means(dataset: EpisodeDataset, y: np.ndarray) -> np.ndarray:
    """:func:`myopic_rewards` for another label: the cell mean fills unlogged actions."""
    mean, n = cell_label_means(dataset, y)
    T, S, _ = mean.shape
    cell_n = n.sum(axis=-1, keepdims=True)
    overall = float(y.mean()) if y.size else 0.0
    cell = np.divide((mean * n).sum(axis=-1, keepdims=True), cell_n, out=np.full((T, S, 1), overall), where=cell_n > 0)
    return np.where(n > 0, mean, cell)


#: How a reward label's unlogged (t, s, a) outcomes are estimated (``counterfactual=``).
COUNTERFACTUALS = (None, "additive")


def label_estimates(
    dataset: EpisodeDataset, values: np.ndarray, counterfactual: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Estimated label of every (t, s, a) and whether there is one: ``(mean (T, S, A), known (T, S, A))``.

    ``counterfactual=None``: the mean logged label where (t, s, a) was logged, nothing
    elsewhere. ``"additive"``: where (t, s, a) was not logged, the least-squares fit of the
    logged labels on (state, action) plus step indicators, ``ŷ = β(s, a) + γ(t)``, so that an
    action logged in state s at other steps lends its effect to step t. Its minimum-norm
    solution is used (the indicators are collinear: a constant can move between β and γ,
    which leaves the predictions unchanged); a pair (s, a) never logged at any step has no
    estimate and stays unknown, since its β would be the solver's zero, not evidence.

    Raises:
        ValueError: for an unknown ``counterfactual``.
    """
    if counterfactual not in COUNTERFACTUALS:
        raise ValueError(f"counterfactual must be one of {COUNTERFACTUALS}, got {counterfactual!r}")
    mean, n = cell_label_means(dataset, values)
    known = n > 0
    if counterfactual is None:
        return mean, known
    T, S, A = mean.shape
    d = logged_steps(dataset)
    pair = d["s"] * A + d["a"]
    X = np.zeros((len(pair), S * A + T))
    X[np.arange(len(pair)), pair] = 1.0
    X[np.arange(len(pair)), S * A + d["t"]] = 1.0
    coef = np.linalg.lstsq(X, values, rcond=None)[0]
    pred = coef[: S * A].reshape(1, S, A) + coef[S * A :].reshape(T, 1, 1)
    pair_logged = np.bincount(pair, minlength=S * A).reshape(1, S, A) > 0
    return np.where(known, mean, pred), known | pair_logged
