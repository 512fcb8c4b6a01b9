"""Per-subtype diagnostics of the HIV Case II design (target, expert, simple deferral rules).

Case II is meant to be a genuine deferral problem: the target's first line (suited to
subtype B) should be the better policy for subtype-B patients, the expert's (suited to
subtype C) the better one for subtype-C patients, and the hidden subtype should show in
the response, so that "target, expert in the cells that reveal the target failing" beats
both. This script measures exactly that, *before* any SLTD fit (the design is chosen from
these numbers, not from SLTD's):

* per-subtype Monte-Carlo returns of the target, the expert and two simple rules, from
  one batched rollout of the native vector env with grid observations (the subtype is
  read from ``info["subtype"]``);
* the overall values of the same deferral policies by :func:`agents.evaluate` on
  ``gym.make("sltd/HIV-CaseII-v0", observation="grid")``, as the reproduction reports
  them.

Rules: "failing" defers in cells with viral load ≥ 1000 copies/mL at every visit;
"failing after visit 0" leaves the untreated visit 0 to the target.

Run:
    python examples/hiv_case2_diagnostics.py                 # 1000 episodes, ~1 min on 2 shared cores
    python examples/hiv_case2_diagnostics.py --episodes 200  # quick look
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import sltd_envs  # noqa: F401  (registers the envs)
from agents.deferral import DeferralPolicy
from agents.evaluation import evaluate

ENV_ID = "sltd/HIV-CaseII-v0"


def rules(env: gym.Env) -> dict[str, np.ndarray]:
    """Deferral tables (T, S) of the diagnosed policies."""
    u = env.unwrapped
    T, S = u.horizon, u.discretizer.n_states
    failing = np.tile(u.discretizer.failing(), (T, 1)).astype(float)
    after0 = failing.copy()
    after0[0] = 0.0
    return {
        "target": np.zeros((T, S)),
        "expert": np.ones((T, S)),
        "failing": failing,
        "failing after visit 0": after0,
    }


def per_subtype(defer: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Returns (n,), subtypes (n,) and deferral frequency of one deferral table, grid observations."""
    envs = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", observation="grid")
    tar, exp = envs.unwrapped.target_policy.table, envs.unwrapped.expert_policy.table
    rng = np.random.default_rng(seed + 1)
    obs, info = envs.reset(seed=seed)
    subtype = info["subtype"].copy()
    ret, n_defer = np.zeros(n), 0.0
    for t in range(tar.shape[0]):
        d = defer[t, obs] > 0.5
        n_defer += d.sum()
        p = np.where(d[:, None], exp[t, obs], tar[t, obs])
        a = (p.cumsum(axis=1) > rng.random((n, 1))).argmax(axis=1)
        obs, r, _, _, _ = envs.step(a)
        ret += r
    envs.close()
    return ret, subtype, n_defer / (n * tar.shape[0])


def _fmt(x: np.ndarray) -> str:
    return f"{x.mean():7.2f} ± {2 * x.std(ddof=1) / np.sqrt(len(x)):.2f}"


def main(argv: list[str] | None = None) -> None:
    """Print the per-subtype table and the agents.evaluate values."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env = gym.make(ENV_ID, observation="grid")
    u = env.unwrapped
    names = [sub.name for sub, _ in u.case.subtypes]
    shares = [p for _, p in u.case.subtypes]
    head = "".join(f"{f'subtype {s} ({p:.0%})':>18}" for s, p in zip(names, shares, strict=True))
    print(f"HIV Case II, {args.episodes} episodes, grid observations (value ± 2 s.e.)")
    print(f"{'policy':<24}{head}{'all (per-subtype run)':>24}{'agents.evaluate':>18}{'defer':>8}")
    for name, table in rules(env).items():
        ret, sub, freq = per_subtype(table, args.episodes, args.seed)
        cols = "".join(f"{_fmt(ret[sub == k]):>18}" for k in range(len(names)))
        pol = DeferralPolicy(table, method=name.replace(" ", "_"))
        res = evaluate(env, u.target_policy, u.expert_policy, pol, n_episodes=args.episodes, seed=args.seed)
        ev = f"{res.value_mean:.2f} ± {res.value_se2:.2f}"
        print(f"{name:<24}{cols}{_fmt(ret):>24}{ev:>18}{freq:>8.3f}")


if __name__ == "__main__":
    main()
