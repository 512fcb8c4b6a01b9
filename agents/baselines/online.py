"""Online, model-free deferral: a stable-baselines3 agent on :class:`~sltd_wrappers.TargetOrDeferWrapper`.

The agent interacts with the env instead of learning from batch data. Its actions are
{0: follow the target, 1: defer} (:class:`TargetOrDeferWrapper`, over
``DeferralWrapper``, which executes the expert's draw on a deferral and charges the
cost ``c`` in the reward the agent sees), and it observes a one-hot encoding of
(state, step), so an ordinary Markov policy over that observation *is* a time-indexed
deferral rule ``g(s, t)``. After training, the model is queried on every (s, t) and
exported as a :class:`~agents.DeferralPolicy`, so it is evaluated like every other
agent (with cost-free values).

stable-baselines3 is an optional extra (``pip install 'sltd[sb3]'``); it is imported
only when an :class:`OnlineDeferral` is fitted.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.base import DeferralAgent
from agents.baselines._common import sigmoid
from agents.data import EpisodeDataset
from agents.deferral import DeferralPolicy
from sltd_envs.core.checks import check_cost, check_int, check_seed
from sltd_envs.core.policies import check_fit_inputs, policy_table
from sltd_wrappers.deferral import DEFER, FOLLOW, TargetOrDeferWrapper

#: stable-baselines3 algorithms OnlineDeferral can train.
ALGOS = ("DQN", "PPO")

#: Defaults tuned for short-horizon tabular envs: undiscounted (gamma = 1, the objective
#: the evaluation measures; the horizon is finite and part of the observation), small
#: networks, and target updates / rollouts short enough for budgets of ~10^4 steps.
DEFAULT_KWARGS: dict[str, dict[str, Any]] = {
    "DQN": {
        "learning_rate": 1e-3,
        "buffer_size": 50_000,
        "learning_starts": 500,
        "batch_size": 64,
        "gamma": 1.0,
        "train_freq": 4,
        "target_update_interval": 500,
        "exploration_fraction": 0.3,
        "exploration_final_eps": 0.02,
        "policy_kwargs": {"net_arch": [64]},
    },
    "PPO": {
        "learning_rate": 1e-3,
        "n_steps": 512,
        "batch_size": 64,
        "gamma": 1.0,
        "gae_lambda": 0.95,
        "ent_coef": 0.01,
        "policy_kwargs": {"net_arch": [64]},
    },
}


def _import_algo(algo: str) -> Any:
    try:
        import stable_baselines3
    except ImportError as err:  # optional extra
        raise ImportError("OnlineDeferral needs stable-baselines3: pip install 'sltd[sb3]'") from err
    return getattr(stable_baselines3, algo)


class OnlineDeferral(DeferralAgent):
    """Model-free online deferral: train a stable-baselines3 model, export it as g(s, t).

    Unlike the other agents it learns from interaction with ``env`` (through
    :class:`TargetOrDeferWrapper`), not from the batch data; ``fit`` keeps the common
    signature so it slots into the same sweeps, and uses the dataset (``None`` is accepted)
    only to check sizes. :meth:`fit_grid` takes its costs as ``cost=`` only and trains once
    per cost. For DQN ``probabilities`` are ``sigmoid(Q_defer - Q_follow)``, for PPO the
    policy's probability of deferring; ``decisions`` are the model's greedy actions.
    Without stable-baselines3 fitting raises ImportError.

    Args:
        env: A registered env id or an env with Discrete observations (the agent trains
            on its own instance made from the id, or on the env given).
        cost: Deferral cost c >= 0 charged in the training reward.
        algo: ``"DQN"`` or ``"PPO"``.
        total_timesteps: Environment steps of training.
        seed: Seed of the model, its exploration and the env (SB3 seeds the env on its
            first reset); same seed, same policy (on CPU).
        algo_kwargs: Keyword arguments for the SB3 algorithm, merged over
            :data:`DEFAULT_KWARGS`.

    Attributes:
        model: The trained SB3 model, after :meth:`fit` (the last cost's, after :meth:`fit_grid`).

    Example:
        >>> from agents import OnlineDeferral
        >>> agent = OnlineDeferral("sltd/Synthetic-v0", cost=0.05, total_timesteps=2000, seed=0)
        >>> import gymnasium as gym, sltd_envs
        >>> u = gym.make("sltd/Synthetic-v0").unwrapped
        >>> agent.fit(None, u.target_policy, u.expert_policy).probabilities.shape
        (15, 8)
    """

    _positional = False

    def __init__(
        self,
        env: str | gym.Env = "sltd/Synthetic-v0",
        cost: float = 0.0,
        algo: str = "DQN",
        total_timesteps: int = 20_000,
        seed: int = 0,
        *,
        algo_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(env, (str, gym.Env)):
            raise TypeError(f"env must be an env id or a gymnasium.Env, got {type(env).__name__}")
        self.env = env
        self.cost = check_cost(cost)
        if algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
        self.algo = algo
        self.total_timesteps = check_int(total_timesteps, "total_timesteps")
        self.seed = check_seed(seed)
        if algo_kwargs is not None and not isinstance(algo_kwargs, dict):
            raise TypeError(f"algo_kwargs must be a dict, got {type(algo_kwargs).__name__}")
        self.algo_kwargs = dict(algo_kwargs or {})
        self.model: Any = None

    @property
    def name(self) -> str:
        """Display name, e.g. ``"Online-DQN"``."""
        return f"Online-{self.algo}"

    def _fit_grid(self, dataset: EpisodeDataset | None, target_policy: Any, expert_policy: Any, grid: dict) -> dict:
        """Train online once per cost (each from :attr:`seed`); :attr:`model` is the last."""
        if dataset is not None:
            target, _ = check_fit_inputs(dataset, target_policy, expert_policy, who=self.name)
        else:
            target = policy_table(target_policy, "target_policy")
            if policy_table(expert_policy, "expert_policy").shape != target.shape:
                raise ValueError("target and expert policy tables differ in shape")
        algo_cls, kwargs = _import_algo(self.algo), {**DEFAULT_KWARGS[self.algo], **self.algo_kwargs}
        out = {}
        for point in self._grid(grid):
            env = gym.make(self.env) if isinstance(self.env, str) else self.env
            wrapped = TargetOrDeferWrapper(env, target_policy, expert_policy, cost=point[0], horizon=target.shape[0])
            if (wrapped.horizon, wrapped.n_states) != target.shape[:2]:
                raise ValueError(
                    f"the env has {wrapped.n_states} states but the policies' table has shape {target.shape}"
                )
            self.model = algo_cls("MlpPolicy", wrapped, seed=self.seed, device="cpu", verbose=0, **kwargs)
            self.model.learn(total_timesteps=self.total_timesteps)
            out[point] = self._export(wrapped, point)
        return out

    def _export(self, wrapped: TargetOrDeferWrapper, point: tuple[float]) -> DeferralPolicy:
        import torch  # stable-baselines3 depends on it

        T, S = wrapped.horizon, wrapped.n_states
        obs = np.eye(T * S, dtype=np.float32)  # row t * S + s is (s, t)
        with torch.no_grad():
            x = self.model.policy.obs_to_tensor(obs)[0]
            if self.algo == "DQN":
                q = self.model.q_net(x).cpu().numpy().astype(np.float64)
                margin = q[:, DEFER] - q[:, FOLLOW]
                score = sigmoid(margin)
                arrays = {"q_follow": q[:, FOLLOW].reshape(T, S), "q_defer": q[:, DEFER].reshape(T, S)}
            else:
                probs = self.model.policy.get_distribution(x).distribution.probs.cpu().numpy().astype(np.float64)
                margin = probs[:, DEFER] - probs[:, FOLLOW]
                score = probs[:, DEFER]
                arrays = {}
        return self._policy(
            point,
            np.clip(score, 0.0, 1.0).reshape(T, S),
            (margin > 0).reshape(T, S),  # the greedy action; ties follow the target
            arrays=arrays,
        )

    def _params(self) -> dict[str, Any]:
        return {"cost": self.cost, "algo": self.algo, "total_timesteps": self.total_timesteps, "seed": self.seed}

    def __repr__(self) -> str:
        return super().__repr__().replace("(", f"(env={self.env!r}, ", 1)  # the env is no policy parameter
