"""The data-free rule "defer iff the greedy actions differ" (:class:`DisagreementDefer`).

It is the rule a model-based method falls back on where the data say nothing: in cells
where the target's action was never logged, SLTD's deferrals follow its prior, and they
match this rule closely on Diabetes and HIV. A claim that a learned rule beats the expert
therefore means little unless it also beats this one on paired episodes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import DeferralAgent
from agents.data import EpisodeDataset
from sltd_envs.core.policies import TabularPolicy, check_fit_inputs

#: Two expert probabilities within this of the maximum both count as greedy (a tie), so
#: that float noise in a learned table does not pick one of two equal actions.
TIE_ATOL = 1e-12


def disagreement_decisions(target: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """``g(s, t)`` of the rule for (T, S, A) tables: True where the greedy actions differ.

    The target's greedy action is its most probable one, ties going to the lowest index
    (as :meth:`~sltd_envs.core.policies.TabularPolicy.greedy`); the rule defers iff that
    action is not among the expert's most probable actions (its argmax *set*, up to
    :data:`TIE_ATOL`). So a tie in the expert never defers on the target's choice, and a
    uniform expert never defers at all.
    """
    greedy = np.argmax(target, axis=-1)
    best = expert.max(axis=-1, keepdims=True)
    expert_greedy = expert >= best - TIE_ATOL
    return ~np.take_along_axis(expert_greedy, greedy[..., None], axis=-1)[..., 0]


class DisagreementDefer(DeferralAgent):
    """Defer iff the target's greedy action is not one of the expert's (data-free).

    See :func:`disagreement_decisions` for the rule and its tie-breaking. It has no grid
    parameters (:attr:`grid_params` is empty): there is no cost, since the rule ignores
    values, so :meth:`fit_grid` takes no grid and returns one policy keyed by ``()``, and a
    sweep fits it once, like the fixed rules ``target`` and ``expert``. ``fit`` checks the
    dataset against the policies (shapes, env ids) and otherwise ignores the data. The
    policies are per-step rules (``permanent=False``) with ``probabilities`` equal to the
    decisions (0 or 1) and no acting policy of their own: the target acts where they do not
    defer.

    Args:
        acting_policy: A :class:`~sltd_envs.TabularPolicy` that acts instead of the target
            where the rule does not defer (e.g. a behaviour clone, or another rule's
            recommender). When given, the rule compares *its* greedy action with the
            expert's (the policy that would act is the one whose disagreement matters) and
            the returned rules carry it as their ``acting_policy``. ``None`` (the default)
            compares the target's, as before.

    Example:
        >>> import gymnasium as gym, sltd_envs
        >>> from agents import DisagreementDefer, collect
        >>> env = gym.make("sltd/Synthetic-v0")
        >>> tar, exp = env.unwrapped.target_policy, env.unwrapped.expert_policy
        >>> data = collect(env, exp, n_episodes=5, seed=0)
        >>> DisagreementDefer().fit(data, tar, exp).method
        'DisagreementDefer'
    """

    grid_params = ()

    def __init__(self, *, acting_policy: TabularPolicy | None = None) -> None:
        if acting_policy is not None and not isinstance(acting_policy, TabularPolicy):
            raise TypeError(f"acting_policy must be a TabularPolicy or None, got {type(acting_policy).__name__}")
        self.acting_policy = acting_policy

    def _fit_grid(self, dataset: EpisodeDataset, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """The one rule, after the agents' shared input checks."""
        target, expert = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        acting = self.acting_policy
        if acting is not None and acting.table.shape != target.shape:
            raise ValueError(f"acting_policy has shape {acting.table.shape} but the target's table has {target.shape}")
        decisions = disagreement_decisions(target if acting is None else acting.table, expert)
        return {
            point: self._policy(point, decisions.astype(np.float64), decisions, acting_policy=acting)
            for point in self._grid(grid)
        }

    def _params(self) -> dict[str, Any]:
        return {} if self.acting_policy is None else {"acting_policy": self.acting_policy.name}
