"""Online deferral with stable-baselines3: train DQN (or PPO) on {follow the target, defer}.

The agent interacts with sltd/Synthetic-v0 through ``DeferralWrapper`` (a two-action
view: follow the target or hand the step to the expert, paying the cost c in the
training reward) and sees a one-hot (state, step) observation, so the policy it learns
is a time-indexed deferral rule g(s, t). The trained model is exported as a
``DeferralPolicy`` and evaluated like every offline agent: Monte-Carlo value ± 2 s.e.
(never cost-penalized), the exact value under the true model, and the deferral
frequency, beside the target, the expert and SLTD fitted on expert batch data.

Needs the sb3 extra: pip install 'sltd[sb3]'.

Run:
    python examples/online_deferral.py                      # DQN, 20k steps (about 20 s)
    python examples/online_deferral.py --algo PPO --cost 0.5
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

import sltd_envs  # noqa: F401
from agents import SLTD, DeferralPolicy, OnlineDeferral, collect, evaluate, exact_value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=("DQN", "PPO"), default="DQN", help="stable-baselines3 algorithm")
    p.add_argument("--cost", type=float, default=0.1, help="deferral cost c in the training reward")
    p.add_argument("--timesteps", type=int, default=20_000, help="environment steps of online training")
    p.add_argument("--episodes", type=int, default=1000, help="expert batch episodes for the SLTD comparison")
    p.add_argument("--eval-episodes", type=int, default=1000, help="Monte-Carlo evaluation episodes")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (tiny networks are fastest on one)")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    env = gym.make("sltd/Synthetic-v0")
    u = env.unwrapped
    tar, exp = u.target_policy, u.expert_policy
    P, R = u.transition_model()
    # Distinct integers per stream: default_rng(k) and reset(seed=k) would share one.
    data_seed, eval_seed = args.seed + 1000, args.seed + 2000
    online = OnlineDeferral(env, cost=args.cost, algo=args.algo, total_timesteps=args.timesteps, seed=args.seed)
    data = collect(gym.make("sltd/Synthetic-v0"), exp, n_episodes=args.episodes, seed=data_seed)
    policies = {
        "target": DeferralPolicy.never(u.horizon, 8),
        "expert": DeferralPolicy.always(u.horizon, 8),
        f"SLTD (c={args.cost:g}, tau=0.2)": SLTD(
            cost=args.cost, threshold=0.2, n_samples=50, n_bootstraps=2, seed=args.seed
        ).fit(data, tar, exp),
        f"{online.name} (c={args.cost:g}, {args.timesteps} steps)": online.fit(data, tar, exp),
    }
    print(f"sltd/Synthetic-v0, seed {args.seed}\n")
    print(f"{'method':<36}{'value ± 2 s.e.':>18}{'exact':>9}{'defer':>8}")
    values = {}
    for name, g in policies.items():
        mc = evaluate(gym.make("sltd/Synthetic-v0"), tar, exp, g, n_episodes=args.eval_episodes, seed=eval_seed)
        ex = exact_value(P, R, tar, exp, g)
        values[name] = ex.value_mean
        print(f"{name:<36}{mc.value_mean:>9.3f} ± {mc.value_se2:<6.3f}{ex.value_mean:>9.3f}{mc.defer_frequency:>8.3f}")
    g = policies[f"{online.name} (c={args.cost:g}, {args.timesteps} steps)"]
    np.set_printoptions(linewidth=120)
    print(f"\n{online.name} deferral decisions g(s, t) (rows: states 0..7, columns: t = 0..14)")
    print(g.decisions.astype(int).T)
    return values


if __name__ == "__main__":
    main()
