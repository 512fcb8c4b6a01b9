"""Per-subtype diagnostics of the HIV Case II design (target, expert, simple deferral rules).

Under the paper's roles (the default, ``--roles paper``) every Case II patient is subtype
M (= our B): the target is the subtype-C first line 3TC+AZT+LPV/r, the expert the
subtype-M first line TDF+FTC+DRV/r, so the table has one subtype column. Under sltd
0.1.0's roles (``--roles 0.1.0``: target = B first line, expert = C first line, 60% B and
40% C) Case II was meant to be a deferral problem between two subtypes: the target's
first line should be the better policy for subtype-B patients, the expert's for subtype-C
patients, and the hidden subtype should show in the response, so that "target, expert in
the cells that reveal the target failing" beats both; the 0.1.0 design (the 60/40 mix)
was chosen from these numbers, before any SLTD fit.

Printed: per-subtype Monte-Carlo returns of the target, the expert and two simple rules,
from one batched rollout of the native vector env with grid observations (the subtype is
read from ``info["subtype"]``; subtypes with no patients are left out), and the overall
values of the same deferral policies by :func:`agents.evaluate` on
``gym.make("sltd/HIV-CaseII-v0", observation="grid")``, as the reproduction reports them.

Rules: "failing" defers in cells with viral load ≥ 1000 copies/mL at every visit;
"failing after visit 0" leaves the untreated visit 0 to the target.

Run:
    python examples/hiv_case2_diagnostics.py                 # 1000 episodes, ~1-2 min on 2 shared cores
    python examples/hiv_case2_diagnostics.py --episodes 200  # quick look
    python examples/hiv_case2_diagnostics.py --roles 0.1.0   # the 0.1.0 design (B/C mix)
"""

from __future__ import annotations

import argparse

import gymnasium as gym

import sltd_envs  # noqa: F401  (registers the envs)
from agents.deferral import DeferralPolicy
from agents.evaluation import evaluate
from agents.experiments.hiv import ENV_IDS, case2_diagnostics, case2_rules


def _fmt(value: tuple[float, float]) -> str:
    return f"{value[0]:.2f} ± {value[1]:.2f}"


def main(argv: list[str] | None = None) -> None:
    """Print the per-subtype table and the agents.evaluate values."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--roles", choices=("paper", "0.1.0"), default="paper")
    args = parser.parse_args(argv)
    env = gym.make(ENV_IDS["II"], observation="grid", roles=args.roles)
    u = env.unwrapped
    subtypes = [(k, sub.name, p) for k, (sub, p) in enumerate(u.case.subtypes) if p > 0]
    head = "".join(f"{f'subtype {name} ({p:.0%})':>18}" for _, name, p in subtypes)
    print(f"HIV Case II ({args.roles} roles: target {u.target_policy.name}, expert {u.expert_policy.name}),")
    print(f"{args.episodes} episodes, seed {args.seed}, grid observations (value ± 2 s.e.)")
    print(f"{'policy':<24}{head}{'all':>16}{'agents.evaluate':>18}{'defer':>8}")
    diag = case2_diagnostics(args.episodes, args.seed, roles=args.roles)
    for name, table in case2_rules(u.horizon, u.discretizer).items():
        d = diag[name]
        present = [k for k, _, _ in subtypes if (d.subtype == k).sum() >= 2]
        cols = "".join(f"{_fmt(d.value(k)) if k in present else 'n/a':>18}" for k, _, _ in subtypes)
        pol = DeferralPolicy(table, method=name.replace(" ", "_"))
        res = evaluate(env, u.target_policy, u.expert_policy, pol, n_episodes=args.episodes, seed=args.seed)
        ev = f"{res.value_mean:.2f} ± {res.value_se2:.2f}"
        print(f"{name:<24}{cols}{_fmt(d.value()):>16}{ev:>18}{d.defer_frequency:>8.3f}")


if __name__ == "__main__":
    main()
