"""Regenerate the target and expert policies shipped with sltd/DiabetesDrift-v0.

* target: greedy policy Q-learned on the original patient (the registered env's
  ``original_patient``, adolescent#001) without drift (``drift=False``);
* expert: the epsilon-greedy version (``--epsilon``, default
  :data:`sltd_envs.glucose.policies.EXPERT_EPSILON` = 0.05, fixed a priori as about one
  arbitrary dose in twenty decisions) of the greedy policy Q-learned on drifting days
  (adolescent#001 drifting into another adolescent).

Both come from :func:`sltd_envs.glucose.learn.learn_q`: batch n-step Q-learning
(``--n-step``, default 48 steps = 12 h, the duration of insulin action in the model;
tabular over 96 steps x 13 CGM bins x 25 actions, lower-confidence cell means, one greedy
step, data rolled out through the native vector env). ``--n-step 1`` is one-step
Q-learning, ``--n-step 96`` the Monte-Carlo limit; the module docstring of
:mod:`sltd_envs.glucose.learn` says why 48 and tabulates the measured comparison. The
script is deterministic for a seed: same seed, same arrays. It writes
``target_policy.npz`` and ``expert_policy.npz`` (npz + JSON) into ``--out`` (default: the
package's ``sltd_envs/glucose/data/``) and prints their values (never deferring,
risk_diff return, ± 2 s.e.) on drifting days and on the original patient without drift,
and the fraction of those days that end in severe glucose. Measured for the shipped files
(defaults: seed 0, n = 48, 4000 days per learner, 1000 evaluation days):

    target_policy  drifting     -10.240 ± 0.948   severe 0.002
    target_policy  stationary     1.796 ± 0.148   severe 0.000
    expert_policy  drifting      -5.585 ± 0.808   severe 0.008
    expert_policy  stationary     0.509 ± 0.237   severe 0.000

The pair used for the paper table is learned the same way under the paper-scale reward
(``--reward normalized_risk``: ``2 * (26.5 - risk) / 96`` per step, a day scores
``2 * (26.5 - mean risk)``) and written to ``*_normalized_risk.npz``; measured
(same seed and budgets; the values are on that reward's scale):

    target_policy  drifting      35.105 ± 0.428   severe 0.040
    target_policy  stationary    45.717 ± 0.156   severe 0.000
    expert_policy  drifting      37.698 ± 0.382   severe 0.038
    expert_policy  stationary    47.516 ± 0.146   severe 0.000

Run:
    python examples/glucose_policies.py                    # the shipped risk_diff files (about 10 s)
    python examples/glucose_policies.py --reward normalized_risk   # the shipped paper-scale files
    python examples/glucose_policies.py --n-step 16 --out /tmp/pol   # another bootstrap horizon
    python examples/glucose_policies.py --episodes 50 --out /tmp/pol --eval-episodes 20
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401
from agents import DeferralPolicy, evaluate
from sltd_envs.core.policies import TabularPolicy, epsilon_soft
from sltd_envs.glucose import policies
from sltd_envs.glucose.learn import learn_q, rollout
from sltd_envs.glucose.task import N_ACTIONS, REWARDS

DATA_DIR = Path(policies.__file__).resolve().parent / "data"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=4000, help="patient-days collected per learning round")
    p.add_argument("--n-step", type=int, default=48, help="bootstrap horizon n in 15-minute steps (48: 12 h, 96: MC)")
    p.add_argument("--window", type=int, default=1, help="neighbouring steps pooled per Q cell (< n-step)")
    p.add_argument("--rounds", type=int, default=1, help="rounds of collection and greedy improvement")
    p.add_argument("--explore", type=float, default=0.5, help="per-step probability of a one-level dose perturbation")
    p.add_argument("--epsilon", type=float, default=policies.EXPERT_EPSILON, help="the expert's epsilon")
    p.add_argument("--eval-episodes", type=int, default=1000, help="episodes for the printed values (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--reward",
        choices=REWARDS,
        default="risk_diff",
        help="env reward learned on and evaluated with (files: risk_diff unsuffixed, others suffixed _REWARD)",
    )
    p.add_argument("--out", type=Path, default=DATA_DIR, help="folder of the two policy files")
    return p.parse_args(argv)


def learn(args: argparse.Namespace) -> dict[str, tuple[np.ndarray, dict]]:
    """The two policy tables and their metadata (deterministic for ``args.seed``)."""
    # Distinct children for the two learners: never one integer for two streams.
    target_seed, expert_seed = (int(s) for s in np.random.SeedSequence(args.seed).generate_state(2))
    common = {"n_step": args.n_step, "window": args.window, "n_episodes": args.episodes}
    common |= {"rounds": args.rounds, "explore": args.explore, "reward": args.reward}
    g_tar, m_tar = learn_q(drift=False, seed=target_seed, **common)
    g_exp, m_exp = learn_q(drift=True, seed=expert_seed, **common)
    return {
        "target_policy": (epsilon_soft(g_tar, 0.0, N_ACTIONS), {"name": "target", "epsilon": 0.0, **m_tar}),
        "expert_policy": (
            epsilon_soft(g_exp, args.epsilon, N_ACTIONS),
            {"name": "expert", "epsilon": args.epsilon, **m_exp},
        ),
    }


def file_name(name: str, reward: str) -> str:
    """``name.npz`` for ``risk_diff`` (0.1.0's files), ``name_REWARD.npz`` otherwise (see ``policies.POLICY_FILES``)."""
    return f"{name}.npz" if reward == "risk_diff" else f"{name}_{reward}.npz"


def severe_fraction(table: np.ndarray, n_episodes: int, seed: int, *, drift: bool) -> float:
    """Fraction of days that ``table`` ends in severe glucose (early termination)."""

    def choose(obs: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        cdf = np.cumsum(table[t, obs], axis=1)
        return np.minimum((rng.random((len(obs), 1)) > cdf).sum(axis=1), table.shape[2] - 1)

    return float(rollout(choose, n_episodes, seed, drift=drift).terminated.any(axis=0).mean())


def main(argv: list[str] | None = None) -> dict[str, np.ndarray]:
    args = parse_args(argv)
    learned = learn(args)
    for name, (table, meta) in learned.items():
        path = policies.save_policy(args.out / file_name(name, args.reward), table, {**meta, "script_seed": args.seed})
        print(f"wrote {path}")
    if args.eval_episodes >= 2:
        never = DeferralPolicy.never(96, 13)
        for name, (table, _) in learned.items():
            pol = TabularPolicy(table, name=name)
            for drift in (True, False):
                env = gym.make("sltd/DiabetesDrift-v0", drift=drift, reward=args.reward)
                res = evaluate(env, pol, pol, never, n_episodes=args.eval_episodes, seed=args.seed + 1)
                patients = "drifting" if drift else "stationary"  # stationary: the original patient
                severe = severe_fraction(table, args.eval_episodes, args.seed + 1, drift=drift)
                print(f"{name:<14} {patients:<11} {res.value_mean:8.3f} ± {res.value_se2:.3f}   severe {severe:.3f}")
    return {name: table for name, (table, _) in learned.items()}


if __name__ == "__main__":
    main()
