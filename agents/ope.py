"""Off-policy evaluation (OPE) of deferral policies from logged episodes.

Given episodes logged by a behaviour policy ``mu`` (by default the expert: the data a
clinic records), :func:`estimate` estimates the value ``E[sum_t r_t]`` of the *evaluated*
policy: the composition of a deferral rule ``g(s, t)`` with the expert (where it defers)
and the acting policy (the target, or the rule's own ``acting_policy``), without a
simulator. Six estimators, all over the finite, undiscounted horizon T of the dataset:

* ``"is"``, ``"wis"``: trajectory-wise importance sampling, plain and self-normalised;
* ``"pdis"``, ``"pdwis"``: per-decision importance sampling, plain and self-normalised
  per step (Precup et al. 2000);
* ``"dr"``: the per-decision doubly robust estimator of Jiang & Li (2016),
  ``V_DR = sum_t w_t (r_t - Q(x_t, a_t)) + w_{t-1} V(x_t)``, with ``Q``/``V`` from a
  tabular model fitted to the data (:ref:`the fallback <fallback>` below), cross-fitted:
  with ``folds=K`` (2 by default) the episodes of each fold are corrected with the model
  fitted on the other folds. A tabular model fitted on the very episodes it corrects
  cancels the correction: for the behaviour policy itself in-sample DR equals FQE exactly,
  bias included;
* ``"wdr"``: weighted (self-normalised per step) DR, Thomas & Brunskill (2016), with the
  ``"pdwis"`` normalisers and the same cross-fitted model: consistent rather than
  unbiased, far less variable where the weights are heavy-tailed;
* ``"fqe"``: fitted Q evaluation with one tabular cell per (t, s, a), i.e. the value of
  the evaluated policy in the fitted model (the direct method).

Here ``w_t = prod_{k<=t} pi(a_k | x_k) / mu(a_k | t, s_k)``. Undiscounted, as the
paper's values are.

**Permanent hand-over rules.** After a permanent rule's first deferral the expert acts
for the rest of the episode, so the evaluated policy depends on the history. Because the
rule's decisions are deterministic, the hand-over flag ``m_t`` ("deferred before t") is
a function of the logged states: IS methods read ``pi(a | x_t)`` at the augmented state
``x_t = (t, s_t, m_t)`` exactly, and DR and FQE plan on the augmented state space
(S states x 2 flags). A per-step rule has one flag value and ``x_t = (t, s_t)``.

**Terminal states and episode ends.** An episode that terminates enters an absorbing
zero-reward sink (as in :func:`sltd_envs.core.tabular_model`): in the sink every policy
agrees with ``mu`` (ratio 1) and collects nothing, so a terminated episode keeps its
final weight in the per-step normalisers of ``"pdwis"`` (the standard padding). An
episode that ends before the horizon *without* terminating is censored: its remaining
return is unknown and no estimator here can use it without bias, so it is refused.

.. _fallback:

**The fitted model (DR, FQE).** Maximum likelihood per (t, s, a): the logged next states
(the sink for terminations) and the mean logged reward. A cell never logged at step t
falls back, in order, to (s, a) pooled over all steps (the dynamics are assumed
stationary there), to s pooled over steps and actions (the unlogged action is assumed to
act like the logged ones: the same assumption as SLTD's ``support="observed"``), and for
a state never logged at all to ending the episode with reward 0 (the model claims
nothing). DR stays unbiased whatever the fallback, where ``mu`` covers the evaluated
policy; FQE inherits the fallback's bias (on Taxi, where an unlogged illegal pick-up
costs 10 points and the logged moves 1, the action fallback is optimistic). Both report :attr:`OPEResult.coverage`, the
share of the evaluated policy's action mass (its expected steps under the fitted model)
that falls on (t, s, a) cells logged at least once, and refuse nothing. With
``model="stationary"`` the per-step level is skipped: every step uses (s, a) pooled over
steps (the MLE of time-homogeneous dynamics), then the same fallback.

**Intervals.** A percentile bootstrap over whole episodes (``n_boot`` resamples, 2000 by
default): every resample refits the model (DR, WDR, FQE; an episode's copies stay in its
cross-fitting fold) and, with
``behavior_policy="estimate"``, the behaviour policy, so the interval includes their
estimation error. Resample ``b`` is drawn by its own generator, spawned from ``seed``,
so a replicate does not depend on how the work is chunked. Self-normalised estimates
are refused (ValueError) when every logged episode has weight 0; a *resample* whose
episodes all have weight 0 at a step adds 0 for that step (0/0 read as "no evidence"),
which only happens when the full-data ESS is tiny. All resamples and policies are
evaluated in vectorized chunks (a Python loop runs over the horizon, never over
resamples).

**When the weights are heavy-tailed, no resampling interval is calibrated.** The
estimators stay unbiased (IS, PDIS, DR) or consistent (WIS, PDWIS, WDR), but the
bootstrap can only show the weights that the sample holds. Where the episodes that carry
the value are rarer than one in N, a typical dataset holds none of them: the
self-normalised estimates and their intervals fall below the value, and DR is right on
average only through rare huge corrections. Measured on FrozenLake (slippery 4x4, T = 100,
an ε-soft expert logger with ε = 0.2, a target wrong in 6 states; the declared study of
``tests/test_ope.py``): ``E_mu[W^2]`` is 4.9e75 for the never-defer rule; 96% of its value
comes from episodes with ``W > 17``, which the expert logs with probability 4.4e-4; of
1000-episode datasets PDWIS intervals cover 0.59 (every miss below the value), and normal,
basic and bias-corrected intervals from the same replicates do no better (0.56, 0.49,
0.58). DR and WDR intervals covered there (0.96), DR's errors being heavy-tailed. Read
:attr:`OPEResult.ess`: an ESS of a few episodes out of N says the interval is not to be
trusted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from gymnasium import spaces

from sltd_envs.core.checks import check_count, check_real, check_seed
from sltd_envs.core.policies import SB3Policy, is_sb3_model, tabulate
from sltd_envs.core.tabular import validate_policy_table

#: The estimators :func:`estimate` knows.
METHODS = ("is", "wis", "pdis", "pdwis", "dr", "wdr", "fqe")
#: The importance-weighted ones, which need the behaviour policy to cover the evaluated one.
IS_METHODS = ("is", "wis", "pdis", "pdwis")
#: At most this many float64 entries in one chunk's largest working array (about 40 MB).
CHUNK_ENTRIES = 5_000_000


@dataclass(frozen=True)
class OPEResult:
    """An off-policy estimate of a deferral policy's value, with its bootstrap interval.

    Attributes:
        value: The estimate on the logged data.
        low, high: The percentile-bootstrap interval at :attr:`level`.
        method: The estimator (one of :data:`METHODS`).
        ess: Kish's effective sample size of the trajectory importance weights,
            ``(sum w)^2 / sum w^2`` (0 when every weight is 0); for DR and FQE too, as a
            diagnostic of how far the evaluated policy is from the behaviour policy.
        coverage: Share of the evaluated policy's expected steps, under the fitted model,
            whose (t, s, a) was logged at least once (1 when the data cover it fully).
        coverage_pooled: The same share, with (s, a) logged at any step counting as covered.
        n_episodes: Logged episodes N.
        n_boot: Bootstrap resamples.
        level: Confidence level of ``[low, high]``.
        se: Standard deviation of the bootstrap replicates (a standard error).
        behavior: ``"expert"``, ``"estimate"`` or ``"given"``: where ``mu`` came from.
        replicates: The ``n_boot`` bootstrap estimates, in resample order.
    """

    value: float
    low: float
    high: float
    method: str
    ess: float
    coverage: float
    coverage_pooled: float
    n_episodes: int
    n_boot: int
    level: float
    se: float
    behavior: str
    replicates: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def __str__(self) -> str:
        return format_ope(self)


def format_ope(result: OPEResult) -> str:
    """One line: the estimate, its interval and the diagnostics.

    Example: ``dr 0.412 [0.388, 0.437] 95% (2000 resamples, se 0.013) ESS 812.3/5000 coverage 0.970``.
    """
    return (
        f"{result.method} {result.value:.4g} [{result.low:.4g}, {result.high:.4g}] {100 * result.level:g}% "
        f"({result.n_boot} resamples, se {result.se:.3g}) ESS {result.ess:.1f}/{result.n_episodes} "
        f"coverage {result.coverage:.3f}"
    )


# --- inputs ---------------------------------------------------------------------------
def policy_table_for(policy: Any, name: str, shape: tuple[int, int, int], start: int = 0) -> np.ndarray:
    """The (T, S, A) probability table of a policy in any of the accepted forms.

    Accepted: an object with a ``.table`` (a :class:`~sltd_envs.core.policies.TabularPolicy`),
    a (T, S, A) array, an (S, A) array (a stationary policy, tiled over T), an object with
    ``action_probs(obs, t)`` or a callable ``f(obs, t) -> probabilities`` (tabulated at
    every step and state; ``obs = start + s``), or a stable-baselines3 model (its action
    distribution, or a greedy one-hot for DQN; :class:`~sltd_envs.core.policies.SB3Policy`).

    Raises:
        TypeError: for anything else.
        ValueError: for a table that is no policy, or whose horizon, state or action
            count differs from ``shape`` (the dataset's).
    """
    T, S, A = shape
    if is_sb3_model(policy) or isinstance(policy, SB3Policy):
        policy = tabulate(policy, T, S, start=start, name=name)  # one batched forward pass
    table = getattr(policy, "table", policy)
    if isinstance(table, np.ndarray | list):
        table = np.asarray(table, dtype=np.float64)
        if table.ndim == 2:
            table = np.broadcast_to(table, (T, *table.shape))
    else:
        fn = getattr(policy, "action_probs", None)
        if fn is None and callable(policy):
            fn = policy  # a bare f(obs, t) -> probabilities
        if not callable(fn):
            raise TypeError(
                f"{name} must be a TabularPolicy, a (T, S, A) or (S, A) array, or have action_probs(obs, t); "
                f"got {type(policy).__name__}"
            )
        table = np.array([[np.asarray(fn(start + s, t), dtype=np.float64) for s in range(S)] for t in range(T)])
    if table.ndim != 3:
        raise ValueError(f"{name} must have shape (T, S, A) or (S, A), got {table.shape}")
    for what, got, want in zip(("horizon", "state count", "action count"), table.shape, shape, strict=True):
        if got != want:
            raise ValueError(f"the dataset's {what} is {want} but the {name}'s is {got}")
    return validate_policy_table(table, name)


def _decisions(deferral_policy: Any, shape: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """The (T, S) deferral probabilities of a rule (its ``.decisions``, or an array) and its mode."""
    permanent = bool(getattr(deferral_policy, "permanent", False))
    g = getattr(deferral_policy, "decisions", deferral_policy)
    if not isinstance(g, np.ndarray | list):
        raise TypeError(
            f"deferral_policy must be a DeferralPolicy or a (T, S) array, got {type(deferral_policy).__name__}"
        )
    g = np.asarray(g, dtype=np.float64)
    if g.ndim != 2:
        raise ValueError(f"deferral decisions must have shape (T, S), got {g.shape}")
    for what, got, want in zip(("horizon", "state count"), g.shape, shape, strict=True):
        if got != want:
            raise ValueError(f"the dataset's {what} is {want} but the deferral_policy's is {got}")
    if not np.all(np.isfinite(g)) or np.any(g < 0) or np.any(g > 1):
        raise ValueError("deferral decisions must lie in [0, 1]")
    if permanent and not np.all((g == 0) | (g == 1)):
        # A stochastic hand-over would make the flag a latent variable: IS could not read it.
        raise ValueError("a permanent deferral rule must have 0/1 decisions")
    return g, permanent


@dataclass
class _Evaluated:
    """The evaluated policies: ``pi[p, t, s, m, a]`` at flag ``m`` and the next flag ``nxt[p, t, s, m]``."""

    pi: np.ndarray  # (P, T, S, M, A)
    nxt: np.ndarray  # (P, T, S, M) int
    permanent: np.ndarray  # (P,) bool


def evaluated_policies(
    rules: list[Any], target: np.ndarray, expert: np.ndarray, start: int = 0
) -> tuple[_Evaluated, np.ndarray]:
    """The mixture tables of every rule; also the (P, T, S) deferral probabilities.

    Flag 1 (handed over for good) exists only for permanent rules; per-step rules never
    reach it (their next flag is always 0) and their flag-1 row is the flag-0 row.
    """
    T, S, A = target.shape
    P = len(rules)
    M = 2 if any(bool(getattr(r, "permanent", False)) for r in rules) else 1
    pi = np.empty((P, T, S, M, A))
    nxt = np.zeros((P, T, S, M), dtype=np.int64)
    gs = np.empty((P, T, S))
    perm = np.zeros(P, dtype=bool)
    for p, rule in enumerate(rules):
        g, permanent = _decisions(rule, (T, S))
        acting = getattr(rule, "acting_policy", None)
        act = target if acting is None else policy_table_for(acting, "acting_policy", (T, S, A), start)
        mix = g[..., None] * expert + (1 - g[..., None]) * act
        pi[p] = mix[:, :, None, :]
        if permanent:
            pi[p, :, :, 1] = expert  # handed over: the expert acts whatever g says
            nxt[p, :, :, 0] = g.astype(np.int64)
            nxt[p, :, :, 1] = 1
        gs[p], perm[p] = g, permanent
    return _Evaluated(pi, nxt, perm), gs


@dataclass
class _Logged:
    """The logged transitions ordered by step, with the sparse count structures of the model."""

    T: int
    S: int
    A: int
    N: int
    ep: np.ndarray  # (n,) episode of each transition
    t: np.ndarray
    s: np.ndarray
    a: np.ndarray
    r: np.ndarray
    s2: np.ndarray  # next state, S for the sink
    bounds: np.ndarray  # (T + 1,) transitions of step t are [bounds[t], bounds[t + 1])
    s0: np.ndarray  # (N,) start states
    key_counts: sp.csr_matrix  # (T * S * A, N): visits of (t, s, a) per episode
    key_rewards: sp.csr_matrix  # (T * S * A, N): reward sums
    cells1: list[tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]]  # per t: (cell counts (C, N), (SA, C), s2)
    cells2: tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]  # (s, a, s2) pooled over t
    cells3: tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]  # (s, s2) pooled over t and a


def _cells(key: np.ndarray, s2: np.ndarray, ep: np.ndarray, n_keys: int, n_eps: int, S1: int) -> tuple:
    """Sparse structures of the distinct (key, s2) cells: counts per episode, key incidence, s2."""
    cell, inv = np.unique(key * S1 + s2, return_inverse=True)
    C = len(cell)
    counts = sp.csr_matrix((np.ones(len(key)), (inv, ep)), shape=(C, n_eps))
    incidence = sp.csr_matrix((np.ones(C), (cell // S1, np.arange(C))), shape=(n_keys, C))
    return counts, incidence, (cell % S1).astype(np.int64)


def _logged(dataset: Any) -> _Logged:
    """Check a dataset for OPE and build its policy-independent structures."""
    if not all(hasattr(dataset, k) for k in ("observation_space", "action_space", "horizon", "transitions")):
        raise TypeError(f"dataset must be an EpisodeDataset, got {type(dataset).__name__}")
    if not isinstance(dataset.observation_space, spaces.Discrete):
        raise ValueError("off-policy evaluation needs Discrete observations; discretize continuous states first")
    T, S, A, N = dataset.horizon, int(dataset.observation_space.n), int(dataset.action_space.n), dataset.n_episodes
    tr = dataset.transitions()
    lengths = np.asarray(dataset.episode_lengths)
    last = np.cumsum(lengths) - 1
    early = np.flatnonzero((lengths < T) & ~np.asarray(tr["terminated"])[last])
    if early.size:
        i = int(early[0])
        raise ValueError(
            f"episode {i} ends at step {lengths[i]} < horizon {T} without terminating ({early.size} such episodes): "
            "OPE of the T-step value needs whole episodes, terminated or run to the horizon"
        )
    ep = np.repeat(np.arange(N), lengths)
    o0, a0 = int(dataset.observation_space.start), int(dataset.action_space.start)
    t = np.asarray(tr["t"], dtype=np.int64)
    order = np.argsort(t, kind="stable")  # by step, episodes in order within a step
    ep, t = ep[order], t[order]
    s = np.asarray(tr["obs"], dtype=np.int64)[order] - o0
    a = np.asarray(tr["action"], dtype=np.int64)[order] - a0
    r = np.asarray(tr["reward"], dtype=np.float64)[order]
    s2 = np.where(np.asarray(tr["terminated"])[order], S, np.asarray(tr["next_obs"], dtype=np.int64)[order] - o0)
    bounds = np.searchsorted(t, np.arange(T + 1))
    key = (t * S + s) * A + a
    n = len(t)
    key_counts = sp.csr_matrix((np.ones(n), (key, ep)), shape=(T * S * A, N))
    key_rewards = sp.csr_matrix((r, (key, ep)), shape=(T * S * A, N))
    cells1 = []
    for k in range(T):
        sl = slice(bounds[k], bounds[k + 1])
        cells1.append(_cells(s[sl] * A + a[sl], s2[sl], ep[sl], S * A, N, S + 1))
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]]) + np.arange(N)  # each episode's first observation row
    s0 = np.asarray(dataset.observations, dtype=np.int64)[first] - o0
    return _Logged(
        T, S, A, N, ep, t, s, a, r, s2, bounds, s0, key_counts, key_rewards,
        cells1, _cells(s * A + a, s2, ep, S * A, N, S + 1), _cells(s, s2, ep, S, N, S + 1),
    )  # fmt: skip


def _flags(log: _Logged, ev: _Evaluated, gs: np.ndarray) -> np.ndarray:
    """(P, n) hand-over flag m_j of every logged transition: deferred at an earlier step (permanent rules)."""
    P = len(ev.permanent)
    m = np.zeros((P, len(log.t)), dtype=np.int64)
    if not ev.permanent.any():
        return m
    state = np.zeros((P, log.N), dtype=np.int64)
    for k in range(log.T):
        sl = slice(log.bounds[k], log.bounds[k + 1])
        e = log.ep[sl]
        m[:, sl] = state[:, e]
        state[:, e] = np.where(ev.permanent[:, None], state[:, e] | (gs[:, k, log.s[sl]] > 0), 0)
    return m


def _behavior(behavior_policy: Any, expert: np.ndarray, shape: tuple[int, int, int], start: int) -> tuple:
    """The behaviour table (``None`` for ``"estimate"``) and its label."""
    if behavior_policy is None:
        return expert, "expert"
    if isinstance(behavior_policy, str):
        if behavior_policy != "estimate":
            raise ValueError(f"behavior_policy must be None, 'estimate' or a policy, got {behavior_policy!r}")
        return None, "estimate"
    return policy_table_for(behavior_policy, "behavior_policy", shape, start), "given"


def _check_behavior(log: _Logged, mu: np.ndarray) -> None:
    """Refuse a behaviour policy that gives a logged action probability 0."""
    zero = np.flatnonzero(mu[log.t, log.s, log.a] <= 0)
    if zero.size:
        j = zero[0]
        raise ValueError(
            f"behavior policy probabilities are 0 on {zero.size} logged actions, e.g. episode {log.ep[j]} step "
            f"{log.t[j]} (state {log.s[j]}, action {log.a[j]}): the data cannot come from this behaviour policy"
        )


def _check_support(log: _Logged, ev: _Evaluated, m: np.ndarray, mu: np.ndarray, method: str) -> None:
    """Refuse IS where the evaluated policy puts mass on an action ``mu`` never takes at a logged state."""
    for p in range(len(ev.permanent)):
        pi = ev.pi[p, log.t, log.s, m[p]]  # (n, A)
        bad = (pi > 0) & (mu[log.t, log.s] <= 0)
        if bad.any():
            rows, acts = np.nonzero(bad)
            cells = sorted({(int(log.t[j]), int(log.s[j]), int(b)) for j, b in zip(rows, acts, strict=True)})
            shown = ", ".join(f"(t={t}, s={s}, a={b})" for t, s, b in cells[:5])
            more = f" and {len(cells) - 5} more" if len(cells) > 5 else ""
            raise ValueError(
                f"method {method!r}: the evaluated policy puts mass on actions the behaviour policy never takes, "
                f"in {len(cells)} (t, s, a) cells at logged states: {shown}{more}. Importance weights cannot "
                "correct for them; use method='dr' or 'fqe', which report the covered share"
            )


# --- the vectorized core ----------------------------------------------------------------
def _chunk_size(log: _Logged, P: int, M: int, n_boot: int, fixed: bool) -> int:
    """Resamples per chunk, so that the largest working array stays within :data:`CHUNK_ENTRIES`."""
    n = len(log.t)
    per_resample = max(
        log.T * log.S * log.A,  # the (t, s, a) counts
        log.S * log.A * M * P * 3,  # Q, with up to three reward tables
        min(n, log.T * log.S * M * log.A) * P if fixed else 3 * n * P,  # aggregated or per-resample weights
        log.N * P,
    )
    return int(max(1, min(n_boot, CHUNK_ENTRIES // per_resample)))


def _select(n1: np.ndarray, n2: np.ndarray, n3: np.ndarray, x1: np.ndarray, x2: np.ndarray, x3: np.ndarray):
    """The fallback: x1 / n1 where n1 > 0, else x2 / n2, else x3 / n3, else 0 (broadcast)."""
    out = np.zeros(np.broadcast_shapes(x1.shape, x2.shape, x3.shape))
    for n, x in ((n3, x3), (n2, x2), (n1, x1)):  # finest last, so it wins
        mask = np.broadcast_to(n > 0, out.shape)
        np.divide(np.broadcast_to(x, out.shape), np.broadcast_to(n, out.shape), out=out, where=mask)
    return out


def _pi_logged(log: _Logged, ev: _Evaluated, m: np.ndarray) -> np.ndarray:
    """(n, P) probability of each logged action under each evaluated policy."""
    return ev.pi[np.arange(len(ev.permanent))[:, None], log.t, log.s, m, log.a].T


class _FixedWeights:
    """Importance weights of a known behaviour policy: the same on every resample.

    Every per-step sum the estimators need is linear in the episode multiplicities, so it
    is a sparse matrix (rows: step x policy, or logged augmented cells) times the (N, B)
    multiplicities: one pass in compiled code per chunk, whatever the number of resamples.
    """

    def __init__(self, log: _Logged, ev: _Evaluated, m: np.ndarray, mu: np.ndarray) -> None:
        T, S, A, N = log.T, log.S, log.A, log.N
        P, M = len(ev.permanent), ev.pi.shape[3]
        rho = _pi_logged(log, ev, m) / mu[log.t, log.s, log.a][:, None]
        w, wprev, state = np.empty_like(rho), np.empty_like(rho), np.ones((N, P))
        for k in range(T):
            sl = slice(log.bounds[k], log.bounds[k + 1])
            e = log.ep[sl]
            wprev[sl] = state[e]
            state[e] = state[e] * rho[sl]
            w[sl] = state[e]
        self.W = state  # (N, P): a terminated episode keeps its final weight (the sink's ratio is 1)
        G = np.bincount(log.ep, weights=log.r, minlength=N)
        self.WG = state * G[:, None]
        self.Gw = np.zeros((N, P))
        np.add.at(self.Gw, log.ep, w * log.r[:, None])
        ep = np.repeat(log.ep, P)
        rows = (log.t[:, None] * P + np.arange(P)).ravel()
        self.num = sp.csr_matrix(((w * log.r[:, None]).ravel(), (rows, ep)), shape=(T * P, N))
        self.dden = sp.csr_matrix(((w - state[log.ep]).ravel(), (rows, ep)), shape=(T * P, N))
        # Logged augmented cells (t, p, s, m, a), sorted by t and then p: the DR sums.
        key = (((log.t[:, None] * P + np.arange(P)) * S + log.s[:, None]) * M + m.T) * A + log.a[:, None]
        cells, inv = np.unique(key.ravel(), return_inverse=True)
        self.zq = sp.csr_matrix((w.ravel(), (inv, ep)), shape=(len(cells), N))
        self.zv = sp.csr_matrix((wprev.ravel(), (inv, ep)), shape=(len(cells), N))
        self.a_k, rest = cells % A, cells // A
        self.m_k, rest = rest % M, rest // M
        self.s_k, rest = rest % S, rest // S
        self.p_k, self.t_k = rest % P, rest // P
        self.cell_bounds = np.searchsorted(self.t_k, np.arange(T + 1))
        self.P, self.T = P, T

    def chunk(self, C: np.ndarray) -> None:
        """Multiply the sparse sums by this chunk's multiplicities (N, B)."""
        B = C.shape[1]
        self.numC = (self.num @ C).reshape(self.T, self.P, B)
        self.denC = (self.dden @ C).reshape(self.T, self.P, B) + (self.W.T @ C)[None]
        self.C = C

    def set_eval(self, Ce: np.ndarray) -> None:
        """The multiplicities (N, B) of the episodes whose DR terms the next :meth:`cell_sums` add."""
        self._zq, self._zv, self._B = self.zq @ Ce, self.zv @ Ce, Ce.shape[1]

    def den(self, k: int) -> np.ndarray:
        """(P, B) normaliser sum_i c_i w_ik of step k (terminated episodes keep their final weight)."""
        return self.denC[k]

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P, B) sums of c_i W_i G_i, c_i W_i and c_i sum_t w_it r_it."""
        return self.WG.T @ self.C, self.W.T @ self.C, self.Gw.T @ self.C

    def step(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Step k: the sum of c w r and the normaliser sum_i c_i w_ik, (P, B) each."""
        return self.numC[k], self.denC[k]

    def cell_sums(self, k: int, Q: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step k's DR sums c w_t Q(x, a) and c w_{t-1} V(x) over the evaluation episodes, (P, B) each.

        ``Q`` is (S, M, P, A, B) and ``V`` (S, M, P, B).
        """
        lo, hi = self.cell_bounds[k], self.cell_bounds[k + 1]
        out = np.zeros((2, self.P, self._B))
        if lo < hi:
            s, mm, p, a = self.s_k[lo:hi], self.m_k[lo:hi], self.p_k[lo:hi], self.a_k[lo:hi]
            terms = np.stack([Q[s, mm, p, a] * self._zq[lo:hi], V[s, mm, p] * self._zv[lo:hi]])
            first = np.flatnonzero(np.r_[True, p[1:] != p[:-1]])  # cells are sorted by p within a step
            out[:, p[first]] = np.add.reduceat(terms, first, axis=1)
        return out[0], out[1]


class _ResampledWeights:
    """Importance weights of a behaviour policy estimated by counts per (t, s), refitted per resample."""

    def __init__(self, log: _Logged, ev: _Evaluated, m: np.ndarray) -> None:
        self.log, self.P = log, len(ev.permanent)
        self.pi_log = _pi_logged(log, ev, m)
        self.m = m

    def chunk(self, C: np.ndarray, n1: np.ndarray) -> None:
        log, P, B = self.log, self.P, C.shape[1]
        T, S, A = log.T, log.S, log.A
        flat = n1.reshape(T * S, A, B)
        ts = log.t * S + log.s
        hit, total = flat[ts, log.a], flat[ts].sum(axis=1)  # (n, B)
        # A transition a resample leaves out may meet 0/0; its multiplicity 0 drops it.
        mu_hat = np.divide(hit, total, out=np.ones_like(hit), where=hit > 0)
        self.c = C[log.ep]  # (n, B) multiplicity of each transition's episode
        self.w, self.wprev = np.empty((len(log.t), P, B)), np.empty((len(log.t), P, B))
        state = np.ones((log.N, P, B))
        for k in range(T):
            sl = slice(log.bounds[k], log.bounds[k + 1])
            e = log.ep[sl]
            self.wprev[sl] = state[e]
            state[e] = state[e] * (self.pi_log[sl][:, :, None] / mu_hat[sl][:, None, :])
            self.w[sl] = state[e]
        self.W = state
        self.C = C
        self.den_t = np.empty((T, P, B))
        den = np.broadcast_to(C.sum(axis=0), (P, B)).copy()
        for k in range(T):
            sl = slice(log.bounds[k], log.bounds[k + 1])
            den = den + np.einsum("jb,jpb->pb", self.c[sl], self.w[sl] - self.wprev[sl])
            self.den_t[k] = den

    def den(self, k: int) -> np.ndarray:
        """(P, B) normaliser sum_i c_i w_ik of step k (terminated episodes keep their final weight)."""
        return self.den_t[k]

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        log = self.log
        G = np.bincount(log.ep, weights=log.r, minlength=log.N)
        cw = np.einsum("ib,ipb->pb", self.C, self.W)
        return np.einsum("ib,ipb,i->pb", self.C, self.W, G), cw, np.einsum("jb,jpb,j->pb", self.c, self.w, log.r)

    def step(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        log = self.log
        sl = slice(log.bounds[k], log.bounds[k + 1])
        return np.einsum("jb,jpb,j->pb", self.c[sl], self.w[sl], log.r[sl]), self.den_t[k]

    def set_eval(self, Ce: np.ndarray) -> None:
        self.c_eval = Ce[self.log.ep]

    def cell_sums(self, k: int, Q: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        log = self.log
        sl = slice(log.bounds[k], log.bounds[k + 1])
        c = self.c_eval[sl]
        s, a, mm = log.s[sl][:, None], log.a[sl][:, None], self.m[:, sl].T
        p = np.arange(self.P)[None, :]
        q = np.einsum("jb,jpb,jpb->pb", c, self.w[sl], Q[s, mm, p, a])
        v = np.einsum("jb,jpb,jpb->pb", c, self.wprev[sl], V[s, mm, p])
        return q, v


def _run(
    log: _Logged,
    ev: _Evaluated,
    m: np.ndarray,
    weights: _FixedWeights | _ResampledWeights | None,
    method: str,
    C: np.ndarray,
    reward: tuple[np.ndarray, ...] | None = None,
    folds: np.ndarray | None = None,
    n_folds: int = 1,
    stationary: bool = False,
) -> np.ndarray:
    """The (P, B) estimates of ``method`` for episode multiplicities ``C`` (N, B).

    ``folds`` (N,) assigns each episode to one of ``n_folds`` cross-fitting folds (DR, WDR).

    ``reward`` replaces the fitted rewards of the FQE pass by fixed (T, S, A) tables
    (one estimate per table, stacked on the first axis; for the coverage shares).
    ``stationary`` pools the fitted model over steps (``model="stationary"``).
    """
    T, S, A = log.T, log.S, log.A
    P, B = len(ev.permanent), C.shape[1]
    n1 = (log.key_counts @ C).reshape(T, S, A, B)
    if weights is not None:
        if isinstance(weights, _ResampledWeights):
            weights.chunk(C, n1)
        else:
            weights.chunk(C)
    n_total = C.sum(axis=0)  # N on every resample
    if method in IS_METHODS:
        if method in ("is", "wis", "pdis"):
            wg, cw, pd = weights.trajectory()
            if method == "is":
                return wg / n_total
            if method == "pdis":
                return pd / n_total
            return np.divide(wg, cw, out=np.zeros_like(wg), where=cw > 0)  # 0/0 only off the full data
        total = np.zeros((P, B))
        for k in range(T):
            num, den = weights.step(k)
            total += np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        return total

    if method in ("dr", "wdr"):
        # Cross-fitting: fold f's DR terms use the model fitted on the other folds, so that the
        # model is independent of the episodes it corrects (with one fold: the same episodes).
        total = np.zeros((P, B))
        for f in range(n_folds):
            held = (folds == f)[:, None] if n_folds > 1 else np.ones((log.N, 1), dtype=bool)
            weights.set_eval(C * held)
            Cm = C * ~held if n_folds > 1 else C
            for k, Q, Vk in _backward(log, ev, Cm, None, stationary):
                num, den = weights.step(k)
                q, v = weights.cell_sums(k, Q[..., 0, :], Vk[0])
                if f > 0:
                    num = np.zeros_like(num)  # the reward sums over all episodes: counted once
                if method == "dr":
                    total += (num - q + v) / n_total
                else:
                    # Weighted DR: w_t normalised by sum_i w_it (den_t), w_{t-1} by den_{t-1} (N at t = 0).
                    den_before = weights.den(k - 1) if k > 0 else np.broadcast_to(n_total, (P, B))
                    total += np.divide(num - q, den, out=np.zeros_like(num), where=den > 0)
                    total += np.divide(v, den_before, out=np.zeros_like(v), where=den_before > 0)
        return total
    for k, _, Vk in _backward(log, ev, C, reward, stationary):
        if k == 0:
            start = Vk[:, log.s0, 0]  # (R, N, P, B) at flag 0
    values = (C[None, :, None, :] * start).sum(axis=1) / n_total  # (R, P, B)
    return values if reward is not None else values[0]


def _backward(
    log: _Logged, ev: _Evaluated, C: np.ndarray, reward: tuple[np.ndarray, ...] | None, stationary: bool = False
):
    """The backward pass on the model fitted with multiplicities ``C`` (N, B): yields (k, Q, V_k) for k = T-1..0.

    ``Q`` is (S, M, P, A, R, B) and ``V_k`` (R, S, M, P, B), R reward tables (1: the fitted rewards).
    ``stationary`` skips the per-step level of the fallback: every step uses (s, a) pooled over steps.
    """
    T, S, A = log.T, log.S, log.A
    P, B = len(ev.permanent), C.shape[1]
    n1 = (log.key_counts @ C).reshape(T, S, A, B)
    rs1 = (log.key_rewards @ C).reshape(T, S, A, B)
    n2, rs2 = n1.sum(axis=0), rs1.sum(axis=0)  # (S, A, B): pooled over steps
    n3, rs3 = n2.sum(axis=1), rs2.sum(axis=1)  # (S, B): pooled over steps and actions
    cnt2 = log.cells2[0] @ C
    cnt3 = log.cells3[0] @ C
    M = ev.pi.shape[3]
    n_rewards = 1 if reward is None else len(reward)
    V = np.zeros((n_rewards, S + 1, M, P, B))  # V_{t+1}; the sink's row stays 0
    iS, iP = np.arange(S)[:, None, None], np.arange(P)[None, None, :]

    def expect(cells: tuple, cnt: np.ndarray, Vn: np.ndarray, n_keys: int) -> np.ndarray:
        """Sum over cells of count * V(s2), per key: (n_keys, n_rewards, M, P, B)."""
        _, inc, s2 = cells
        X = cnt[:, None, None, None, :] * Vn[:, s2].transpose(1, 0, 2, 3, 4)  # (C, R, M, P, B)
        return (inc @ X.reshape(len(s2), n_rewards * M * P * B)).reshape(n_keys, n_rewards, M, P, B)

    for k in range(T - 1, -1, -1):
        E2 = expect(log.cells2, cnt2, V, S * A).reshape(S, A, n_rewards, M, P, B)
        E3 = expect(log.cells3, cnt3, V, S)[:, None]
        if stationary:
            E1, n1k = E2, np.zeros_like(n1[k])  # no per-step level: (s, a) pooled over steps wins
        else:
            cells1 = log.cells1[k]
            E1, n1k = expect(cells1, cells1[0] @ C, V, S * A).reshape(S, A, n_rewards, M, P, B), n1[k]
        shape = (S, A, 1, 1, 1, B)
        nn1, nn2, nn3 = n1k.reshape(shape), n2.reshape(shape), n3[:, None].reshape(S, 1, 1, 1, 1, B)
        E = _select(nn1, nn2, nn3, E1, E2, E3)  # (S, A, R, M', P, B)
        if reward is None:
            Rk = _select(n1k, n2, n3[:, None], rs1[k], rs2, rs3[:, None])[:, :, None]  # (S, A, 1, B)
        else:
            Rk = np.stack([rw[k] for rw in reward], axis=-1)[:, :, :, None]  # (S, A, R, 1)
        # Q[s, m, p, a, r, b]: the next flag depends on (p, t, s, m).
        nxt = ev.nxt[:, k].transpose(1, 2, 0)  # (S, M, P)
        Enext = E.transpose(0, 3, 4, 1, 2, 5)[iS, nxt, iP]  # (S, M, P, A, R, B)
        Q = Rk[:, None, None] + Enext  # (S, 1, 1, A, R, B) + (S, M, P, A, R, B)
        Vk = np.einsum("smpa,smparb->rsmpb", ev.pi[:, k].transpose(1, 2, 0, 3), Q)
        yield k, Q, Vk
        V[:, :S] = Vk


def _resample_counts(seed: int, first: int, size: int, N: int) -> np.ndarray:
    """(N, size) episode multiplicities of resamples ``first .. first + size - 1`` (one generator each)."""
    children = np.random.SeedSequence(seed).spawn(first + size)[first:]
    idx = np.stack([np.random.default_rng(c).integers(0, N, size=N) for c in children])
    return np.stack([np.bincount(row, minlength=N) for row in idx], axis=1).astype(np.float64)


def resample_indices(seed: int, n_boot: int, n_episodes: int) -> np.ndarray:
    """The (n_boot, N) episode indices of the bootstrap resamples :func:`estimate` draws for ``seed``.

    With ``folds=1`` (and for the non-DR methods), ``estimate(...).replicates[b]`` is the
    estimate on ``dataset.select(resample_indices(...)[b])``.
    """
    children = np.random.SeedSequence(seed).spawn(n_boot)
    return np.stack([np.random.default_rng(c).integers(0, n_episodes, size=n_episodes) for c in children])


@dataclass
class _Prepared:
    log: _Logged
    ev: _Evaluated
    m: np.ndarray
    mu: np.ndarray | None
    behavior: str


def _prepare(
    dataset: Any, target_policy: Any, expert_policy: Any, rules: list[Any], behavior_policy: Any, method: str
) -> _Prepared:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    log = _logged(dataset)
    shape = (log.T, log.S, log.A)
    start = int(dataset.observation_space.start)
    target = policy_table_for(target_policy, "target_policy", shape, start)
    expert = policy_table_for(expert_policy, "expert_policy", shape, start)
    ev, gs = evaluated_policies(rules, target, expert, start)
    m = _flags(log, ev, gs)
    mu, behavior = _behavior(behavior_policy, expert, shape, start)
    if mu is not None:
        _check_behavior(log, mu)
    if method in IS_METHODS:
        if mu is None:
            counts = np.asarray(log.key_counts.sum(axis=1)).reshape(shape)
            mu_support = counts
        else:
            mu_support = mu
        _check_support(log, ev, m, mu_support, method)
    return _Prepared(log, ev, m, mu, behavior)


def crossfit_folds(n_episodes: int, n_folds: int, seed: int) -> np.ndarray:
    """The (N,) cross-fitting fold of every episode: a seeded balanced assignment (all 0 for one fold)."""
    if n_folds == 1:
        return np.zeros(n_episodes, dtype=np.int64)
    return np.random.default_rng([seed, 0x5EED]).permutation(n_episodes) % n_folds


def _results(
    prep: _Prepared, method: str, seed: int, n_boot: int, level: float, n_folds: int, stationary: bool = False
) -> list[OPEResult]:
    """The :class:`OPEResult` of every evaluated policy (common resamples)."""
    log, ev, m, mu = prep.log, prep.ev, prep.m, prep.mu
    P, N = len(ev.permanent), log.N
    ones = np.ones((N, 1))
    W = _trajectory_weights(log, ev, m, mu)  # (N, P) on the full data
    if method in ("wis", "pdwis", "wdr") and not np.all(W.max(axis=0) > 0):
        p = int(np.flatnonzero(~(W.max(axis=0) > 0))[0])
        raise ValueError(
            f"method {method!r}: every logged episode has importance weight 0 under evaluated policy {p} "
            "(each takes an action the evaluated policy never takes), so the self-normalised estimate is 0/0; "
            "use method='dr' or 'fqe', or log with a behaviour policy closer to the evaluated one"
        )
    if method == "fqe":
        weights = None
    elif mu is not None:
        weights = _FixedWeights(log, ev, m, mu)
    else:
        weights = _ResampledWeights(log, ev, m)
    if n_folds > N:
        raise ValueError(f"folds must be <= the number of episodes {N}, got {n_folds}")
    folds = crossfit_folds(N, n_folds, seed)
    point = _run(log, ev, m, weights, method, ones, folds=folds, n_folds=n_folds, stationary=stationary)[:, 0]
    if not np.all(np.isfinite(point)):
        raise ValueError(f"method {method!r} gave a non-finite estimate (importance weights overflow)")
    ess = np.where(np.any(W > 0, axis=0), W.sum(axis=0) ** 2 / np.maximum((W**2).sum(axis=0), 1e-300), 0.0)
    # Coverage: expected covered steps / expected steps under the fitted model.
    logged1 = (np.asarray(log.key_counts.sum(axis=1)).reshape(log.T, log.S, log.A) > 0).astype(np.float64)
    logged2 = np.broadcast_to(logged1.any(axis=0), logged1.shape).astype(np.float64)
    cov_rewards = (np.ones_like(logged1), logged1, logged2)
    steps, cov1, cov2 = _run(log, ev, m, None, "fqe", ones, reward=cov_rewards, stationary=stationary)[..., 0]
    coverage = np.divide(cov1, steps, out=np.ones(P), where=steps > 0)
    coverage_pooled = np.divide(cov2, steps, out=np.ones(P), where=steps > 0)
    reps = np.empty((P, n_boot))
    chunk = _chunk_size(log, P, ev.pi.shape[3], n_boot, fixed=not isinstance(weights, _ResampledWeights))
    for b0 in range(0, n_boot, chunk):
        size = min(chunk, n_boot - b0)
        counts = _resample_counts(seed, b0, size, N)
        reps[:, b0 : b0 + size] = _run(
            log, ev, m, weights, method, counts, folds=folds, n_folds=n_folds, stationary=stationary
        )
    if not np.all(np.isfinite(reps)):
        raise ValueError(f"method {method!r} gave non-finite bootstrap estimates (importance weights overflow)")
    alpha = (1 - level) / 2
    lows, highs = np.quantile(reps, [alpha, 1 - alpha], axis=1)
    se = reps.std(axis=1, ddof=1) if n_boot > 1 else np.zeros(P)
    return [
        OPEResult(
            value=float(point[p]),
            low=float(lows[p]),
            high=float(highs[p]),
            method=method,
            ess=float(ess[p]),
            coverage=float(coverage[p]),
            coverage_pooled=float(coverage_pooled[p]),
            n_episodes=N,
            n_boot=n_boot,
            level=level,
            se=float(se[p]),
            behavior=prep.behavior,
            replicates=reps[p].copy(),
        )
        for p in range(P)
    ]


def _trajectory_weights(log: _Logged, ev: _Evaluated, m: np.ndarray, mu: np.ndarray | None) -> np.ndarray:
    """(N, P) full-trajectory importance weights on the logged data."""
    P = len(ev.permanent)
    pi_log = ev.pi[np.arange(P)[:, None], log.t, log.s, m, log.a].T  # (n, P)
    if mu is None:
        counts = np.asarray(log.key_counts.sum(axis=1)).reshape(log.T, log.S, log.A)
        mu_log = counts[log.t, log.s, log.a] / counts[log.t, log.s].sum(axis=1)
    else:
        mu_log = mu[log.t, log.s, log.a]
    W = np.ones((log.N, P))
    np.multiply.at(W, log.ep, pi_log / mu_log[:, None])
    return W


#: The fitted models of DR, WDR and FQE (the ``model`` argument of :func:`estimate`).
MODELS = ("per_step", "stationary")


def _check_model(model: Any) -> bool:
    """``True`` for the stationary model; a ValueError for an unknown one."""
    if not isinstance(model, str) or model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    return model == "stationary"


def _check_run_args(n_boot: Any, level: Any, seed: Any) -> tuple[int, float, int]:
    level = check_real(level, "level")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    n_boot = check_count(n_boot, "n_boot")
    need = int(np.ceil(2 / (1 - level)))
    if n_boot < need:
        # Fewer resamples leave no replicate beyond a percentile of the interval.
        raise ValueError(f"n_boot must be >= {need} for a {100 * level:g}% interval, got {n_boot}")
    return n_boot, level, check_seed(seed)


def estimate(
    dataset: Any,
    target_policy: Any,
    expert_policy: Any,
    deferral_policy: Any,
    method: str = "dr",
    behavior_policy: Any = None,
    seed: int = 0,
    n_boot: int = 2000,
    *,
    level: float = 0.95,
    folds: int = 2,
    model: str = "per_step",
) -> OPEResult:
    """Estimate a deferral policy's value from logged episodes, with a bootstrap interval.

    The evaluated policy acts, at step t in state s, with the expert where the rule
    defers and with the acting policy (``deferral_policy.acting_policy`` when the rule has
    one, else the target) elsewhere; after a permanent rule's first deferral, with the
    expert for good. See the module docstring for the estimators, the fitted model and
    the interval.

    Args:
        dataset: An :class:`agents.EpisodeDataset` with Discrete observations, logged by
            the behaviour policy; every episode terminates or runs to the horizon.
        target_policy, expert_policy: A :class:`~sltd_envs.core.policies.TabularPolicy`,
            a (T, S, A) or (S, A) array, or an object with ``action_probs(obs, t)``, with
            the dataset's horizon, states and actions.
        deferral_policy: A :class:`agents.DeferralPolicy` (or a (T, S) array of decisions,
            or of deferral probabilities for a stochastic per-step rule).
        method: One of :data:`METHODS`; ``"dr"`` by default.
        behavior_policy: The logging policy ``mu``: ``None`` (the expert's probabilities),
            ``"estimate"`` (counts per (t, s), refitted on every resample) or a policy.
        seed: Seeds the bootstrap resamples.
        n_boot: Bootstrap resamples, at least ``2 / (1 - level)`` (40 at 95%).
        level: Confidence level of the interval.
        folds: Cross-fitting folds of DR and WDR (ignored by the others): each fold's
            correction terms use the model fitted on the other folds, which keeps DR
            unbiased under a known behaviour policy (a model fitted on the very episodes
            it corrects cancels the correction: evaluating the behaviour policy, in-sample
            tabular DR equals FQE exactly). Episodes are assigned by a permutation seeded
            with ``seed``; on a resample an episode's copies share its fold. ``folds=1``
            fits and corrects on the same episodes.
        model: The fitted model of DR, WDR and FQE (and of the coverage shares):
            ``"per_step"`` (default) fits every (t, s, a) on its own, with the fallback of
            the module docstring; ``"stationary"`` pools (s, a) over all steps, the maximum
            likelihood model where the dynamics do not depend on t. DR stays unbiased under
            a known ``mu`` with either (its cross-fitted model is independent of the episodes
            it corrects); the stationary model has far fewer cells to estimate, so its
            Bellman residuals, which the importance weights multiply, are smaller where the
            env is time-homogeneous, and biased where it is not (measured on the declared
            studies of ``tests/test_ope.py``: FrozenLake DR RMSE 0.130 against 0.276 per step;
            on the time-dependent Synthetic-v0 FQE's intervals cover 0.37 against 0.93).

    Returns:
        An :class:`OPEResult`.

    Raises:
        TypeError: for a dataset, policy or rule of an unknown kind.
        ValueError: for an unknown method, model or behaviour, a policy or rule whose horizon,
            states or actions differ from the dataset's, behaviour probabilities of 0 on a
            logged action, (IS methods) evaluated-policy mass on actions the behaviour
            policy never takes at a logged state (the cells are named), a censored
            episode, or too few resamples.
    """
    n_boot, level, seed = _check_run_args(n_boot, level, seed)
    folds = check_count(folds, "folds")
    stationary = _check_model(model)
    prep = _prepare(dataset, target_policy, expert_policy, [deferral_policy], behavior_policy, method)
    return _results(prep, method, seed, n_boot, level, folds, stationary)[0]


def estimate_many(
    dataset: Any,
    target_policy: Any,
    expert_policy: Any,
    deferral_policies: list[Any],
    method: str = "dr",
    behavior_policy: Any = None,
    seed: int = 0,
    n_boot: int = 2000,
    *,
    level: float = 0.95,
    folds: int = 2,
    model: str = "per_step",
) -> list[OPEResult]:
    """:func:`estimate` for several rules at once, on common resamples (one vectorized pass).

    ``estimate_many(..., rules, ...)[j]`` equals ``estimate(..., rules[j], ...)`` (up to
    floating-point summation order); the rules share every resample, so their
    differences are paired.
    """
    n_boot, level, seed = _check_run_args(n_boot, level, seed)
    folds = check_count(folds, "folds")
    stationary = _check_model(model)
    rules = list(deferral_policies)
    if not rules:
        raise ValueError("deferral_policies must hold at least one rule")
    prep = _prepare(dataset, target_policy, expert_policy, rules, behavior_policy, method)
    return _results(prep, method, seed, n_boot, level, folds, stationary)
