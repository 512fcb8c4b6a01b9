"""The structural-zero posterior of ``SLTD(support="observed")``: sparse storage and sampling.

Prior. For each state ``s`` the *support* ``N(s)`` is the set of next states observed
from ``s`` in the whole dataset (under any action, at any step), plus the absorbing
terminal sink (index ``S``) when the data has terminations. Every row
``P_t(. | s, a)`` gets the Dirichlet prior ``prior`` on ``N(s)`` and a **structural zero**
elsewhere: a next state never seen from ``s`` is impossible in every sampled model. This
is a modelling assumption, not an approximation of the dense prior: it says "the logged
data show every transition that can happen", which holds for many real record sets
(a patient's next state is one of the few seen after the current one) and fails where the
data are too few to have shown every possible move. An action never logged at ``s``
*inherits* the support seen under the other actions (the support is per state), with the
bare prior on it. A state never left in the data (e.g. only seen as the last
observation of truncated episodes) has no observed next state: its support is the state
itself (a self-loop) plus the sink, so that its rows are well defined and cheap; its value
is then its own reward posterior repeated, a choice stated here because no data speak to
it. The support is counted once on the full dataset, so that every bootstrap resample's
posterior lives on the same support (as the terminal state, see :class:`agents.SLTD`).

Storage. The support is a CSR structure per state (``indptr`` (S + 1,), ``indices``
(nnz,), sorted, the sink last); the pseudo-counts are flat, ``alpha[m, A * indptr[s] +
a * n_s + i]`` for the ``i``-th support state of ``(s, a)`` with ``n_s = |N(s)|``, i.e.
the dense (s, a, j) order restricted to the support. Nothing of shape (S, S) per (t, s, a)
is ever formed, and gamma variates are drawn on the support only: ``A * nnz`` per step and
sample instead of ``A * S * (S + 1)``.

Sampling. :func:`sparse_dirichlet_rows` draws the support gammas of a set of rows with numpy
in that flat order, so for a fixed generator its gammas are exactly the dense sampler's
gammas of a dense prior that is 0 off the support (numpy's ``standard_gamma(0)`` is 0 and
consumes nothing). :class:`SparseNumpySampler` calls it row by row, each (model step, s, a)
row with a generator of its own, and :class:`SparseNumbaSampler` uses the fused kernels of
:mod:`agents.sltd._kernels` with one counter-based stream per (sample, state, action)
row; in both, a row that neither policy uses (probability 0 under the target and the expert)
can be skipped without changing any other row's draws (:data:`SKIP_UNUSED_ACTIONS`): its
transition never enters the DP, so skipping it is exact, bit for bit. Per-action
categorical rewards are drawn from per-row streams too, only in the cells some policy
uses (:meth:`SparseNumbaSampler.policy_rewards`). The numba rows are ordinary normalised
gammas for every pseudo-count; a row is redrawn in log space only when its gammas sum
below ``_kernels.SPARSE_TINY_TOTAL`` (1e-280), which is exact because a Dirichlet row
``g / sum(g)`` is independent of ``sum(g)`` (rejecting on the sum alone leaves the rows'
law unchanged). Tiny pseudo-counts thus cost one boosted gamma per entry (about 25 ns,
against 5 ns for a unit pseudo-count) instead of the log-space draw of every row below a
pseudo-count sum of 0.5 that the dense kernels use to keep 0.1.0's draws.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse

from agents.data import EpisodeDataset
from agents.sltd import _kernels
from agents.sltd.posterior import (
    LOG_SPACE_BELOW,
    CategoricalRewards,
    NormalGammaRewards,
    NumbaSampler,
    NumpySampler,
    StepPosterior,
    check_pseudo_counts,
    check_reward_inputs,
    log_space_dirichlet,
    reward_posterior,
    unique_value_rows,
)

#: Skip the transition rows of actions that neither policy uses (both sparse samplers; exact).
SKIP_UNUSED_ACTIONS = True
#: Fuse the sparse planner step (draw, mix by the policies, contract, deferral test) into one numba kernel (bitwise).
FUSED_STEP = True
#: The values of ``SLTD(support=...)``.
SUPPORTS = ("dense", "observed")


@dataclass(frozen=True)
class Support:
    """The observed next states of every state, as CSR (see the module docstring).

    Attributes:
        indptr: (S + 1,) row pointers.
        indices: (nnz,) next-state indices in ``[0, n_next)``, sorted within a row.
        n_next: S, or S + 1 with the terminal sink.
    """

    indptr: np.ndarray
    indices: np.ndarray
    n_next: int

    @property
    def n_states(self) -> int:
        """S."""
        return len(self.indptr) - 1

    @property
    def nnz(self) -> int:
        """Total support size, summed over states."""
        return int(self.indptr[-1])

    def lengths(self) -> np.ndarray:
        """(S,) support size of each state."""
        return np.diff(self.indptr)

    def dense_mask(self) -> np.ndarray:
        """(S, n_next) bool, True on the support (tests and diagnostics)."""
        mask = np.zeros((self.n_states, self.n_next), dtype=bool)
        rows = np.repeat(np.arange(self.n_states), self.lengths())
        mask[rows, self.indices] = True
        return mask

    @classmethod
    def observed(cls, data: EpisodeDataset, terminal: bool) -> Support:
        """The support of ``data``: next states seen from each state, the sink if ``terminal``.

        Args:
            data: Episodes with Discrete observations (the full dataset, not a resample).
            terminal: Whether the terminal sink (index S) is modeled; it is then in every
                state's support.
        """
        S = data.n_states
        tr = data.transitions()
        s = np.asarray(tr["obs"] - data.observation_space.start, dtype=np.int64)
        s2 = np.asarray(tr["next_obs"] - data.observation_space.start, dtype=np.int64)
        if terminal:
            s2 = np.where(tr["terminated"], S, s2)
        n_next = S + 1 if terminal else S
        mask = np.zeros((S, n_next), dtype=bool)
        mask[s, s2] = True
        empty = ~mask.any(axis=1)
        mask[np.flatnonzero(empty), np.flatnonzero(empty)] = True  # never left: a self-loop
        if terminal:
            mask[:, S] = True
        indptr = np.concatenate([[0], np.cumsum(mask.sum(axis=1))]).astype(np.int64)
        indices = np.nonzero(mask)[1].astype(np.int64)  # row-major: sorted within each row
        return cls(indptr=indptr, indices=indices, n_next=n_next)


@dataclass(frozen=True)
class SparsePosterior(StepPosterior):
    """The conjugate posterior of :class:`agents.sltd.TabularPosterior` on a :class:`Support`.

    Attributes:
        support: The CSR support.
        alpha: Flat pseudo-counts, shape (Tm, A * nnz), in the order of the module docstring.
        n_actions_: A.
        rewards, horizon, stationary, reward_inputs: As in ``TabularPosterior``.
    """

    _cells = "rewards"
    support: Support
    alpha: np.ndarray
    n_actions_: int
    rewards: CategoricalRewards | NormalGammaRewards
    horizon: int
    stationary: bool
    reward_inputs: str = "state_action"

    def __post_init__(self) -> None:
        check_pseudo_counts(self.alpha, "transition pseudo-counts")
        check_reward_inputs(self.reward_inputs)
        if self.alpha.shape[1] != self.n_actions_ * self.support.nnz:
            raise ValueError("alpha must have A * nnz columns")

    @property
    def n_states(self) -> int:
        """S."""
        return self.support.n_states

    @property
    def n_actions(self) -> int:
        """A."""
        return self.n_actions_

    @property
    def n_next(self) -> int:
        """S, or S + 1 with the absorbing terminal sink."""
        return self.support.n_next

    def row_offsets(self) -> np.ndarray:
        """(S * A + 1,) offsets of the (s, a) rows in the flat ``alpha``."""
        n = np.repeat(self.support.lengths(), self.n_actions)
        return np.concatenate([[0], np.cumsum(n)]).astype(np.int64)

    def dense_alpha(self, m: int, fill: float = 0.0) -> np.ndarray:
        """(S, A, n_next) pseudo-counts of model ``m``, ``fill`` off the support (tests)."""
        S, A, sup = self.n_states, self.n_actions, self.support
        out = np.full((S, A, sup.n_next), fill)
        for s in range(S):
            lo, hi = sup.indptr[s], sup.indptr[s + 1]
            n = hi - lo
            out[s, :, sup.indices[lo:hi]] = self.alpha[m, A * lo : A * hi].reshape(A, n).T
        return out

    def mean_transitions(self, t: int) -> np.ndarray:
        """Posterior-mean ``P_t``, shape (S, A, n_next) (0 off the support)."""
        a = self.dense_alpha(self.model_step(t))
        return a / a.sum(axis=-1, keepdims=True)

    def mean_rewards(self, t: int) -> np.ndarray:
        """Posterior-mean expected rewards, shape (S, A) (see ``TabularPosterior.mean_rewards``)."""
        r = self.rewards.mean(self.model_step(t))
        if self.reward_inputs == "next_state":
            return self.mean_transitions(t) @ r[:, 0]
        return r

    @classmethod
    def from_dataset(
        cls,
        data: EpisodeDataset,
        support: Support,
        *,
        prior: float = 1.0,
        reward_prior: float | str | None = None,
        reward_model: str = "auto",
        stationary: bool = False,
        reward_inputs: str = "state_action",
    ) -> SparsePosterior:
        """Count ``data`` on ``support`` (counted on the full dataset) and add ``prior`` there.

        Raises:
            ValueError: for a transition outside ``support`` (a support that was not
                counted on a superset of ``data``), or as ``TabularPosterior.from_dataset``.
        """
        check_reward_inputs(reward_inputs)
        T, S, A = data.horizon, data.n_states, data.n_actions
        if support.n_states != S:
            raise ValueError(f"the support has {support.n_states} states, the data {S}")
        tr = data.transitions()
        t = tr["t"]
        s = tr["obs"] - data.observation_space.start
        a = tr["action"] - data.action_space.start
        s2 = tr["next_obs"] - data.observation_space.start
        has_terminal = support.n_next == S + 1
        s2 = np.where(tr["terminated"], S, s2) if has_terminal else s2
        Tm = 1 if stationary else T
        m = np.zeros_like(t) if stationary else t
        lo, hi = support.indptr[s], support.indptr[s + 1]
        # position of each s2 in its state's support row; an (S, n_next) index map, once per posterior
        posmap = np.full((S, support.n_next), -1, dtype=np.int64)
        posmap[np.repeat(np.arange(S), support.lengths()), support.indices] = np.arange(support.nnz)
        pos = posmap[s, s2]
        if np.any(pos < 0):
            raise ValueError("a transition of the data lies outside the support; count the support on the full data")
        n_s = hi - lo
        flat = A * lo + a * n_s + (pos - lo)
        alpha = np.full((Tm, A * support.nnz), float(prior))
        np.add.at(alpha, (m, flat), 1.0)
        if reward_inputs == "next_state":
            cells, shape = (m, s2, np.zeros_like(a)), (Tm, support.n_next, 1)
        else:
            cells, shape = (m, s, a), (Tm, S, A)
        rewards = reward_posterior(
            tr["reward"], cells, shape, reward_prior, reward_model, pool_actions=reward_inputs != "state_action"
        )
        return cls(
            support=support,
            alpha=alpha,
            n_actions_=A,
            rewards=rewards,
            horizon=T,
            stationary=stationary,
            reward_inputs=reward_inputs,
        )


def sparse_dirichlet_rows(
    rng: np.random.Generator, rng_tiny: np.random.Generator, alpha: np.ndarray, offsets: np.ndarray, n_samples: int
) -> np.ndarray:
    """(K, len(alpha)) Dirichlet rows, the row ``r`` being ``alpha[offsets[r]:offsets[r + 1]]``.

    Gammas come from ``rng`` in the flat order (see the module docstring); rows whose
    pseudo-counts sum below :data:`LOG_SPACE_BELOW`, or whose gammas all underflowed, are
    redrawn exactly in log space from ``rng_tiny``.
    """
    g = rng.standard_gamma(np.broadcast_to(alpha, (n_samples, len(alpha))))
    starts = offsets[:-1]
    tot = np.add.reduceat(g, starts, axis=1)  # every row has at least one entry
    asum = np.add.reduceat(alpha, starts)
    lengths = np.diff(offsets)
    p = g / np.repeat(tot, lengths, axis=1)
    need = (asum[None] < LOG_SPACE_BELOW) | (tot == 0)
    if np.any(need):
        ks, rows = np.nonzero(need)
        for n in np.unique(lengths[rows]):  # one log-space draw per row length
            sel = lengths[rows] == n
            cols = starts[rows[sel]][:, None] + np.arange(n)
            p[ks[sel][:, None], cols] = log_space_dirichlet(rng_tiny, alpha[cols])
    return p


class SparseNumpySampler(NumpySampler):
    """Exact draws from a :class:`SparsePosterior` with numpy (the fallback and the oracle's source).

    Every (model step, s, a) row has a generator of its own, spawned from the sampler's
    seed with the key ``(5, m, s * A + a)``, which draws that row's ``K`` samples (gammas on
    the support, then any log-space redraw, :func:`sparse_dirichlet_rows`). A row's draws
    thus do not depend on which other rows are drawn, so :meth:`policy_expected_next` skips
    the rows of actions that neither policy uses (:data:`SKIP_UNUSED_ACTIONS`) exactly, as the
    numba sampler does: the result is bit for bit the result without skipping. Drawn rows of
    the stationary model are cached (the one model serves every step, each step drawing
    only the rows its policies use and not yet drawn).
    """

    posterior: SparsePosterior

    def _row_rng(self, m: int, r: int) -> np.random.Generator:
        """The generator of flat row ``r = s * A + a`` of model step ``m``."""
        return np.random.default_rng(
            np.random.SeedSequence(self._seed.entropy, spawn_key=(*self._seed.spawn_key, 5, m, r))
        )

    def _flat_rows(self, t: int, used: np.ndarray | None = None) -> np.ndarray:
        """(K, A * nnz) drawn rows of step ``t``: those with ``used[s * A + a]`` (all if None), 0 elsewhere."""
        post = self.posterior
        m = post.model_step(t)
        offsets = post.row_offsets()
        n_rows = len(offsets) - 1
        key = ("Psparse", m)
        if key in self._cache:
            p, drawn = self._cache[key]
        else:
            p, drawn = np.zeros((self.n_samples, post.alpha.shape[1])), np.zeros(n_rows, dtype=bool)
            if post.stationary:
                self._cache[key] = (p, drawn)
        want = np.ones(n_rows, dtype=bool) if used is None else np.asarray(used, dtype=bool)
        alpha = post.alpha[m]
        for r in np.flatnonzero(want & ~drawn):
            lo, hi = offsets[r], offsets[r + 1]
            rng = self._row_rng(m, int(r))
            p[:, lo:hi] = sparse_dirichlet_rows(rng, rng, alpha[lo:hi], np.array([0, hi - lo]), self.n_samples)
        drawn |= want
        return p

    def transitions(self, t: int) -> np.ndarray:
        """(K, S, A, n_next) dense drawn rows, 0 off the support (tests, small problems)."""
        post = self.posterior
        S, A, sup = post.n_states, post.n_actions, post.support
        rows = self._flat_rows(t)
        out = np.zeros((self.n_samples, S, A, sup.n_next))
        for s in range(S):
            lo, hi = sup.indptr[s], sup.indptr[s + 1]
            out[:, s][:, :, sup.indices[lo:hi]] = rows[:, A * lo : A * hi].reshape(-1, A, hi - lo)
        return out

    def _entry_rows(self) -> np.ndarray:
        """(A * nnz,) the flat (s, a) row, ``s * A + a``, of every entry."""
        post = self.posterior
        offsets = post.row_offsets()
        return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` expected next values from ``values`` (G, K, n_next)."""
        post = self.posterior
        rows = self._flat_rows(t)
        col = _flat_columns(post)
        starts = post.row_offsets()[:-1]
        out = np.empty((values.shape[0], self.n_samples, post.n_states, post.n_actions))
        for g in range(values.shape[0]):
            out[g] = np.add.reduceat(rows * values[g][:, col], starts, axis=1).reshape(
                self.n_samples, post.n_states, post.n_actions
            )
        return out

    def policy_expected_next(self, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
        """``(P, G, K, S)`` policy-averaged expected next values, on the support only.

        Only the rows that some policy uses are drawn (with :data:`SKIP_UNUSED_ACTIONS`).
        """
        post = self.posterior
        used = np.any(policies != 0.0, axis=0).reshape(-1) if SKIP_UNUSED_ACTIONS else None
        rows = self._flat_rows(t, used)  # unused rows are 0 and weigh 0: the same products
        S, sup = post.n_states, post.support
        row_of = self._entry_rows()  # (A * nnz,) flat (s, a) row of each entry
        pos = _flat_positions(post)  # support position (in [0, nnz)) of each entry
        gather = scipy.sparse.csr_matrix((np.ones(len(pos)), (np.arange(len(pos)), pos)), shape=(len(pos), sup.nnz))
        out = np.empty((policies.shape[0], values.shape[0], self.n_samples, S))
        for p in range(policies.shape[0]):
            w = policies[p].reshape(-1)[row_of]  # pi(a | s) of each entry
            mixed = np.asarray(gather.T @ (rows * w).T).T  # (K, nnz)
            for g in range(values.shape[0]):
                out[p, g] = np.add.reduceat(mixed * values[g][:, sup.indices], sup.indptr[:-1], axis=1)
        return out


def _flat_columns(post: SparsePosterior) -> np.ndarray:
    """(A * nnz,) next-state index of every flat entry."""
    sup, A = post.support, post.n_actions
    return np.concatenate(
        [np.tile(sup.indices[sup.indptr[s] : sup.indptr[s + 1]], A) for s in range(post.n_states)]
    ).astype(np.int64)


def _flat_positions(post: SparsePosterior) -> np.ndarray:
    """(A * nnz,) support position (in [0, nnz)) of every flat entry."""
    sup, A = post.support, post.n_actions
    return np.concatenate(
        [np.tile(np.arange(sup.indptr[s], sup.indptr[s + 1]), A) for s in range(post.n_states)]
    ).astype(np.int64)


class SparseNumbaSampler(NumbaSampler):
    """The :class:`SparsePosterior` draws from fused numba kernels, one stream per (k, s, a) row.

    Rewards are drawn as by :class:`agents.sltd.NumbaSampler` (they are (S, A), never the
    cost); transition rows only on the support, and only for actions that the policies of
    the DP use when :data:`SKIP_UNUSED_ACTIONS` is on.
    """

    posterior: SparsePosterior

    def _args(self, t: int) -> tuple:
        post = self.posterior
        m = post.model_step(t)
        return (
            post.support.indptr,
            np.ascontiguousarray(post.alpha[m]),
            post.n_actions,
            self._seeds(0, m),
        )

    def transitions(self, t: int) -> np.ndarray:
        """(K, S, A, n_next) materialized draws from the same streams (tests, diagnostics)."""
        post = self.posterior
        indptr, alpha, A, seeds = self._args(t)
        out = np.zeros((self.n_samples, post.n_states, A, post.n_next))
        _kernels.sparse_rows(indptr, post.support.indices, alpha, A, seeds, out, _kernels.KE, _kernels.WE, _kernels.FE)
        return out

    def expected_next(self, t: int, values: np.ndarray) -> np.ndarray:
        """``(G, K, S, A)`` from ``values`` (G, K, n_next), rows drawn on the support."""
        post = self.posterior
        indptr, alpha, A, seeds = self._args(t)
        vals = np.ascontiguousarray(values, dtype=np.float64)
        out = np.empty((values.shape[0], self.n_samples, post.n_states, A))
        _kernels.sparse_expectations(
            indptr, post.support.indices, alpha, A, vals, seeds, out, _kernels.KE, _kernels.WE, _kernels.FE
        )
        return out

    def _per_row_rewards(self) -> bool:
        """Whether rewards are drawn per (k, s, a) row (categorical, one model per action)."""
        rw = self.posterior.rewards
        return isinstance(rw, CategoricalRewards) and not rw.pooled and self.posterior.reward_inputs == "state_action"

    def rewards(self, t: int) -> np.ndarray:
        """(K, S, A) expected-reward draws: for per-action categorical rewards from the per-row
        streams of :meth:`policy_rewards` (every cell), else as :class:`agents.sltd.NumbaSampler`.
        """
        if not self._per_row_rewards():
            return super().rewards(t)
        A = self.posterior.n_actions
        S = self.posterior.n_states
        one_hot = np.ascontiguousarray(np.broadcast_to(np.eye(A)[:, None, :], (A, S, A)))
        return np.transpose(self._policy_rewards(t, one_hot), (1, 2, 0))

    def policy_rewards(self, t: int, policies: np.ndarray) -> np.ndarray:
        """``(P, K, S)`` policy-averaged expected rewards, drawing only the cells some policy uses."""
        if not self._per_row_rewards():
            return np.einsum("ksa,psa->pks", self.rewards(t), policies)
        return self._policy_rewards(t, np.ascontiguousarray(policies, dtype=np.float64))

    def _policy_rewards(self, t: int, policies: np.ndarray) -> np.ndarray:
        rw = self.posterior.rewards
        m = self.posterior.model_step(t)
        out = np.empty((policies.shape[0], self.n_samples, self.posterior.n_states))
        _kernels.sparse_policy_rewards(
            np.ascontiguousarray(rw.alpha[m]),
            np.ascontiguousarray(rw.values, dtype=np.float64),
            policies,
            self._seeds(1, m),
            out,
            _kernels.KE,
            _kernels.WE,
            _kernels.FE,
        )
        return out

    def policy_expected_next(self, t: int, values: np.ndarray, policies: np.ndarray) -> np.ndarray:
        """``(P, G, K, S)``: each drawn row folded into the P mixtures, then one sparse contraction.

        Distinct value vectors of the grid are contracted once (every output column is a
        loop of its own, so copying a column back is bitwise the full contraction). With
        :data:`FUSED_STEP` (the default) both happen in one kernel,
        :func:`agents.sltd._kernels.sparse_policy_step`, state by state, writing the
        planner's layout directly; else the mixtures (K, P, nnz) and the product are
        materialized by two kernels (the reference the fused one is tested against, bitwise).
        """
        post = self.posterior
        indptr, alpha, A, seeds = self._args(t)
        pol = np.ascontiguousarray(policies, dtype=np.float64)
        G = values.shape[0]
        inverse = None
        if G > 1:
            first, inverse = _unique_rows(values) if FUSED_STEP else unique_value_rows(values)
            if len(first) < G:
                values = values[first]
            else:
                inverse = None
        b = np.ascontiguousarray(np.transpose(values, (1, 2, 0)), dtype=np.float64)  # (K, J, G_unique)
        skip = bool(SKIP_UNUSED_ACTIONS)
        if FUSED_STEP:
            inv = np.arange(G, dtype=np.intp) if inverse is None else np.ascontiguousarray(inverse, dtype=np.intp)
            out = np.empty((pol.shape[0], G, self.n_samples, post.n_states))
            _kernels.sparse_policy_step(
                indptr,
                post.support.indices,
                alpha,
                A,
                pol,
                seeds,
                b,
                inv,
                out,
                skip,
                _kernels.KE,
                _kernels.WE,
                _kernels.FE,
            )
            return out
        mixed = np.empty((self.n_samples, pol.shape[0], post.support.nnz))
        _kernels.sparse_policy_rows(indptr, alpha, A, pol, seeds, mixed, skip, _kernels.KE, _kernels.WE, _kernels.FE)
        prod = np.empty((self.n_samples, pol.shape[0], post.n_states, b.shape[2]))
        _kernels.sparse_contract(indptr, post.support.indices, mixed, b, prod)
        if inverse is not None:
            prod = np.take(prod, inverse, axis=3)
        return np.transpose(prod, (1, 3, 0, 2))

    def fused_plan_step(
        self,
        t: int,
        values: np.ndarray,
        policies: np.ndarray,
        rewards: np.ndarray,
        costs: np.ndarray,
        tie_tol: float,
        one_step: bool,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The planner's per-bootstrap work of step ``t`` in one kernel (the hook of :func:`plan`).

        :func:`agents.sltd._kernels.sparse_plan_step`: draw, mix by the two policies, contract
        with the distinct rows of ``values`` and apply the deferral test, without the
        (P, G, K, S) expectations or any (G, K, S) temporary of the numpy step. ``values``
        (G, K, n_next), C-contiguous, is overwritten in place: its first S columns become
        ``V_tar`` (what the planner stores there). Bitwise the planner's numpy step on
        :meth:`policy_expected_next` (tests/test_sltd_sparse.py).

        Args:
            t: Step.
            values: V_mix(t + 1), (G, K, n_next) float64, C-contiguous; overwritten.
            policies: (2, S, A) target and expert at ``t``.
            rewards: (2, K, S) their expected rewards (:meth:`policy_rewards`).
            costs: (G,) deferral costs.
            tie_tol: The planner's relative tie tolerance.
            one_step: Decide on the rewards alone (``variant="one_step"``).

        Returns:
            ``(V_0, below)``, each (G, K, S): the expert's values and the deferral test; or
            None where the fused step does not apply (:data:`FUSED_STEP` off, another layout),
            and the planner takes its numpy step.
        """
        post = self.posterior
        if not FUSED_STEP or policies.shape[0] != 2 or not values.flags.c_contiguous or values.dtype != np.float64:
            return None
        indptr, alpha, A, seeds = self._args(t)
        G, S = values.shape[0], post.n_states
        first, inverse = _unique_rows(values)
        v_exp = np.empty((G, self.n_samples, S))
        below = np.empty((G, self.n_samples, S), dtype=bool)
        _kernels.sparse_plan_step(
            indptr,
            post.support.indices,
            alpha,
            A,
            np.ascontiguousarray(policies, dtype=np.float64),
            seeds,
            values,
            first,
            inverse,
            np.ascontiguousarray(rewards, dtype=np.float64),
            np.ascontiguousarray(costs, dtype=np.float64),
            float(tie_tol),
            bool(one_step),
            bool(SKIP_UNUSED_ACTIONS),
            v_exp,
            below,
            _kernels.KE,
            _kernels.WE,
            _kernels.FE,
        )
        return v_exp, below


def _unique_rows(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`agents.sltd.posterior.unique_value_rows` of ``values`` (G, ...), by a numba kernel."""
    bits = np.ascontiguousarray(values, dtype=np.float64).reshape(values.shape[0], -1).view(np.uint64)
    return _kernels.sparse_unique_rows(bits)


def gamma_variates(posterior: Any, n_samples: int, n_bootstraps: int) -> int:
    """The number of transition gamma variates of a fit, the up-front estimate of its cost.

    Per bootstrap and model step: ``K * A * S * n_next`` for a dense posterior, ``K * A *
    nnz`` for a sparse one (an upper bound there: rows of actions that neither policy uses
    are skipped).
    """
    Tm = 1 if posterior.stationary else posterior.horizon
    if isinstance(posterior, SparsePosterior):
        per = posterior.n_actions * posterior.support.nnz
    else:
        per = posterior.n_actions * posterior.n_states * posterior.n_next
    return int(per) * int(Tm) * int(n_samples) * int(n_bootstraps)


#: The pseudo-counts ``prior="eb"`` chooses among: 10^k for k = -3, ..., 1.
EB_GRID = (0.001, 0.01, 0.1, 1.0, 10.0)


def transition_cells(data: EpisodeDataset, stationary: bool, terminal: bool) -> tuple[np.ndarray, np.ndarray]:
    """The (m, s, a) row and the next-state index (``S`` for a termination) of every transition."""
    S, A = data.n_states, data.n_actions
    tr = data.transitions()
    s = np.asarray(tr["obs"] - data.observation_space.start, dtype=np.int64)
    a = np.asarray(tr["action"] - data.action_space.start, dtype=np.int64)
    s2 = np.asarray(tr["next_obs"] - data.observation_space.start, dtype=np.int64)
    if terminal:
        s2 = np.where(tr["terminated"], S, s2)
    m = np.zeros_like(s) if stationary else np.asarray(tr["t"], dtype=np.int64)
    return (m * S + s) * A + a, s2


def log_evidence(
    data: EpisodeDataset, prior: float, *, stationary: bool, terminal: bool, support: Support | None = None
) -> float:
    """Log marginal likelihood of the logged next states under ``Dir(prior)`` rows.

    Each row (model step m, s, a) with counts ``n_j`` over its ``J`` cells (``S_next`` for
    the dense prior, ``|N(s)|`` for the observed support) contributes the Dirichlet-
    multinomial evidence of its sequence of next states,
    ``lgamma(J x) - lgamma(J x + N) + sum_j [lgamma(x + n_j) - lgamma(x)]``; only the
    logged (row, next state) pairs are touched, so the dense (S, S) table is never formed.

    Args:
        data: The full dataset.
        prior: The pseudo-count x > 0 per cell.
        stationary: Pool the steps (the stationary variant's rows), else one row per step.
        terminal: Whether terminations go to the sink.
        support: The observed support (None: the dense prior).
    """
    from scipy.special import gammaln

    rows, s2 = transition_cells(data, stationary, terminal)
    if len(rows) == 0:
        return 0.0
    S, A = data.n_states, data.n_actions
    n_next = S + 1 if terminal else S
    _, n_j = np.unique(rows * n_next + s2, return_counts=True)
    row_ids, N = np.unique(rows, return_counts=True)
    if support is None:
        J = np.full(len(row_ids), float(n_next))
    else:
        J = support.lengths()[(row_ids // A) % S].astype(float)
    x = float(prior)
    return float(np.sum(gammaln(J * x) - gammaln(J * x + N)) + np.sum(gammaln(x + n_j) - gammaln(x)))


def empirical_bayes_prior(
    data: EpisodeDataset,
    *,
    stationary: bool,
    terminal: bool,
    support: Support | None = None,
    grid: tuple[float, ...] = EB_GRID,
) -> tuple[float, dict[float, float]]:
    """The pseudo-count of ``grid`` with the largest :func:`log_evidence`, and every evidence.

    Ties go to the larger pseudo-count (the more cautious prior).
    """
    ev = {float(x): log_evidence(data, x, stationary=stationary, terminal=terminal, support=support) for x in grid}
    best = max(ev, key=lambda x: (ev[x], x))
    return best, ev
