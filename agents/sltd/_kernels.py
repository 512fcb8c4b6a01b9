"""Optional numba kernels: fused, multi-threaded, exact posterior sampling.

A diabetes-sized SLTD fit needs about 4e8 gamma variates, which is where the time goes
(numpy's sampler costs about 25 ns a draw here). These kernels make it fast in three
ways, none of which changes the distribution sampled:

* **Ziggurat exponentials and normals.** Under the default prior every pseudo-count is an
  integer, and ``Gamma(m) = E_1 + ... + E_m`` for i.i.d. unit exponentials. Exponentials
  and normals come from Marsaglia & Tsang's 256-level ziggurats (a table look-up and a
  compare 99% of the time). Other shapes use Marsaglia & Tsang's gamma method (boosted by
  ``U^(1/a)`` below 1).
* **Fusion.** The planner only needs ``E_theta[V(s')] = sum_s' theta(s') V(s')`` for each
  sampled transition row ``theta ~ Dir(alpha)``, so rows are drawn, normalized and
  contracted with the next-step values on the fly; ``P`` is never materialized and the
  memory is O(G·K·S·A) for G value vectors per draw (the whole (c, tau) grid shares one
  draw).
* **Threads and counter-based streams.** Sample ``k`` of a step draws from its own
  splitmix64 stream whose seed is a hash of (fit seed, bootstrap, step, k), so results do
  not depend on the number of threads or on scheduling, and re-running a step (as the
  stationary variant does at every step) re-draws the same model exactly.

Rows whose pseudo-counts sum below :data:`LOG_SPACE_BELOW` (tiny priors, where every gamma of a
row can underflow to 0) are drawn in log space instead, exactly and without a retry loop.

``tests/test_sltd_sampling.py`` checks these kernels against the exact marginals and
against the numpy path.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is an optional extra ("sltd[fast]"); the numpy path is the fallback.
    import numba
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False


def _exp_ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tables of Marsaglia & Tsang (2000) for the unit exponential, 256 levels, 53-bit."""
    m = 2.0**53
    de = 7.697117470131487
    te = de
    ve = 3.949659822581572e-3
    ke = np.zeros(256, np.uint64)
    we = np.zeros(256)
    fe = np.zeros(256)
    q = ve / math.exp(-de)
    ke[0] = np.uint64((de / q) * m)
    we[0] = q / m
    we[255] = de / m
    fe[0] = 1.0
    fe[255] = math.exp(-de)
    for i in range(254, 0, -1):
        de = -math.log(ve / de + math.exp(-de))
        ke[i + 1] = np.uint64((de / te) * m)
        te = de
        fe[i] = math.exp(-de)
        we[i] = de / m
    return ke, we, fe


def _normal_ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tables of Marsaglia & Tsang (2000) for the half-normal, 256 levels, 53-bit."""
    m = 2.0**53
    dn = 3.6541528853610088
    tn = dn
    vn = 0.00492867323399
    kn = np.zeros(256, np.uint64)
    wn = np.zeros(256)
    fn = np.zeros(256)
    q = vn / math.exp(-0.5 * dn * dn)
    kn[0] = np.uint64((dn / q) * m)
    wn[0] = q / m
    wn[255] = dn / m
    fn[0] = 1.0
    fn[255] = math.exp(-0.5 * dn * dn)
    for i in range(254, 0, -1):
        dn = math.sqrt(-2.0 * math.log(vn / dn + math.exp(-0.5 * dn * dn)))
        kn[i + 1] = np.uint64((dn / tn) * m)
        tn = dn
        fn[i] = math.exp(-0.5 * dn * dn)
        wn[i] = dn / m
    return kn, wn, fn


KE, WE, FE = _exp_ziggurat_tables()
KN, WN, FN = _normal_ziggurat_tables()
_ZIG_R = 7.697117470131487  #: start of the exponential ziggurat's tail
_ZIG_NR = 3.6541528853610088  #: start of the normal ziggurat's tail
#: Dirichlet rows whose pseudo-counts sum below this are drawn in log space, as in
#: :func:`agents.sltd.posterior.log_space_dirichlet` (see ``LOG_SPACE_BELOW`` there).
LOG_SPACE_BELOW = 0.5

if HAVE_NUMBA:
    _GOLDEN = np.uint64(0x9E3779B97F4A7C15)
    _MIX1 = np.uint64(0xBF58476D1CE4E5B9)
    _MIX2 = np.uint64(0x94D049BB133111EB)
    _TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53
    _KN, _WN, _FN = KN, WN, FN  # global arrays are frozen into the compiled kernels

    @njit(inline="always", cache=True)
    def _next(state):
        state = state + _GOLDEN
        z = state
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        return state, z ^ (z >> np.uint64(31))

    @njit(inline="always", cache=True)
    def _uniform(state):
        state, z = _next(state)
        return state, (z >> np.uint64(11)) * _TO_UNIT  # in [0, 1)

    @njit(inline="always", cache=True)
    def _exponential(state, ke, we, fe):
        while True:
            state, z = _next(state)
            iz = z & np.uint64(255)  # low bits pick the layer, high bits the abscissa
            jz = z >> np.uint64(11)
            if jz < ke[iz]:
                return state, jz * we[iz]
            if iz == 0:
                state, u = _uniform(state)
                return state, _ZIG_R - math.log(1.0 - u)
            x = jz * we[iz]
            state, u = _uniform(state)
            if fe[iz] + u * (fe[iz - 1] - fe[iz]) < math.exp(-x):
                return state, x

    @njit(inline="always", cache=True)
    def _normal(state, ke, we, fe):
        # Normal ziggurat (256 levels): bits 0-7 pick the layer, bit 8 the sign and the top
        # 53 bits the abscissa; the tail uses Marsaglia's exponential method. The
        # exponential tables ride along so the tail needs no second set of arguments.
        while True:
            state, z = _next(state)
            iz = z & np.uint64(255)
            neg = (z >> np.uint64(8)) & np.uint64(1)
            jz = z >> np.uint64(11)
            x = jz * _WN[iz]
            if jz < _KN[iz]:
                return state, -x if neg else x
            if iz == 0:
                while True:
                    state, e1 = _exponential(state, ke, we, fe)
                    state, e2 = _exponential(state, ke, we, fe)
                    xt = e1 / _ZIG_NR
                    if e2 + e2 >= xt * xt:
                        break
                x = _ZIG_NR + xt
                return state, -x if neg else x
            state, u = _uniform(state)
            if _FN[iz] + u * (_FN[iz - 1] - _FN[iz]) < math.exp(-0.5 * x * x):
                return state, -x if neg else x

    @njit(inline="always", cache=True)
    def _gamma_mt(state, a, ke, we, fe):
        # Marsaglia & Tsang (2000), valid for a >= 1. Inlined: as a called function it cost
        # about 75 ns a variate against 10 ns inlined (measured), which made every
        # non-integer prior (e.g. 0.01, where every visited cell is count + 0.01) about 5x
        # slower than prior = 1; the arithmetic, hence every draw, is unchanged.
        d = a - 1.0 / 3.0
        c = 1.0 / math.sqrt(9.0 * d)
        while True:
            state, x = _normal(state, ke, we, fe)
            v = 1.0 + c * x
            if v <= 0.0:
                continue
            v = v * v * v
            state, u = _uniform(state)
            if u < 1.0 - 0.0331 * x * x * x * x:
                return state, d * v
            if math.log(u) < 0.5 * x * x + d * (1.0 - v + math.log(v)):
                return state, d * v

    @njit(inline="always", cache=True)
    def _gamma(state, a, ke, we, fe):
        if a == 1.0:  # the default prior's unvisited cells: one exponential
            return _exponential(state, ke, we, fe)
        m = int(a)
        if m == a and m <= 16:  # integer shape: a sum of m exponentials
            g = 0.0
            for _ in range(m):
                state, e = _exponential(state, ke, we, fe)
                g += e
            return state, g
        if a >= 1.0:
            return _gamma_mt(state, a, ke, we, fe)
        state, g = _gamma_mt(state, a + 1.0, ke, we, fe)
        state, u = _uniform(state)
        return state, g * (1.0 - u) ** (1.0 / a)

    @njit(inline="always", cache=True)
    def _row_sum(alpha, s, a):
        tot = 0.0
        for j in range(alpha.shape[2]):
            tot += alpha[s, a, j]
        return tot

    @njit(cache=True)
    def _log_dirichlet_row(state, alpha, s, a, buf, ke, we, fe):
        # buf <- an exact Dir(alpha[s, a]) row for any alpha > 0, drawn in log space:
        # log G(x) = log G(1 + x) + log(U) / x, normalised with logsumexp (no retry loop).
        # Where every log-gamma is -inf (pseudo-counts below ~1e-307) the row is one-hot on
        # its largest gamma, the smallest log(-log U) - log x.
        n = alpha.shape[2]
        zmax = -math.inf
        best = 0
        best_key = math.inf
        for j in range(n):
            x = alpha[s, a, j]
            state, g = _gamma(state, 1.0 + x, ke, we, fe)
            state, u = _uniform(state)
            e = -math.log1p(-u)  # -log U, U in (0, 1]
            z = math.log(g) - e / x
            buf[j] = z
            zmax = max(zmax, z)
            key = math.log(e) - math.log(x)
            if key < best_key:
                best_key = key
                best = j
        if zmax == -math.inf:
            for j in range(n):
                buf[j] = 1.0 if j == best else 0.0
            return state
        tot = 0.0
        for j in range(n):
            buf[j] = math.exp(buf[j] - zmax)
            tot += buf[j]
        for j in range(n):
            buf[j] /= tot
        return state

    @njit(inline="always", cache=True)
    def _dirichlet_row(state, alpha, s, a, buf, ke, we, fe):
        # One Dir(alpha[s, a]) row into buf, scaled: the row is buf / scale. Ordinary rows
        # leave their raw gammas (scale = their sum, so the division is the one of every
        # earlier version, bit for bit); tiny rows, and rows whose gammas all underflowed
        # (about 1e-150 likely above LOG_SPACE_BELOW), come normalised from log space.
        tot = 0.0
        if _row_sum(alpha, s, a) >= LOG_SPACE_BELOW:
            for j in range(alpha.shape[2]):
                state, g = _gamma(state, alpha[s, a, j], ke, we, fe)
                buf[j] = g
                tot += g
        if tot > 0.0:
            return state, tot
        return _log_dirichlet_row(state, alpha, s, a, buf, ke, we, fe), 1.0

    @njit(cache=True)
    def stream_seeds(base, b, t, n):
        """Seeds of ``n`` independent streams for (bootstrap ``b``, step tag ``t``)."""
        out = np.empty(n, np.uint64)
        st = np.uint64(base) ^ (np.uint64(b + 1) * np.uint64(0xD1B54A32D192ED03))
        st, z = _next(st)
        st = z ^ (np.uint64(t + 7) * np.uint64(0xABC98388FB8FAC03))
        st, z = _next(st)
        for k in range(n):
            s2, z2 = _next(z ^ (np.uint64(k + 1) * _MIX2))
            out[k] = z2
        return out

    @njit(parallel=True, cache=True)
    def dirichlet_expectations(alpha, values, seeds, out, ke, we, fe):
        """``out[g, k, s, a] = sum_j theta_k(j | s, a) * values[g, k, j]``, ``theta ~ Dir(alpha[s, a])``."""
        n_grid, n_k, n_next = values.shape
        n_s, n_a = alpha.shape[0], alpha.shape[1]
        for k in prange(n_k):
            st = seeds[k]
            buf = np.empty(n_next)
            for s in range(n_s):
                for a in range(n_a):
                    if n_grid == 1 and _row_sum(alpha, s, a) >= LOG_SPACE_BELOW:
                        # one value vector: contract on the fly, no buffer
                        tot = 0.0
                        acc1 = 0.0
                        for j in range(n_next):
                            st, g = _gamma(st, alpha[s, a, j], ke, we, fe)
                            tot += g
                            acc1 += g * values[0, k, j]
                        if tot > 0.0:
                            out[0, k, s, a] = acc1 / tot
                            continue
                        st = _log_dirichlet_row(st, alpha, s, a, buf, ke, we, fe)  # all underflowed
                        inv = 1.0
                    else:
                        st, tot = _dirichlet_row(st, alpha, s, a, buf, ke, we, fe)
                        inv = 1.0 / tot
                    for q in range(n_grid):
                        acc = 0.0
                        for j in range(n_next):
                            acc += buf[j] * values[q, k, j]
                        out[q, k, s, a] = acc * inv

    @njit(parallel=True, cache=True)
    def dirichlet_rows(alpha, seeds, out, ke, we, fe):
        """Materialized rows ``out[k, s, a, :] ~ Dir(alpha[s, a])`` from the same streams."""
        n_k = out.shape[0]
        n_s, n_a, n_next = alpha.shape
        for k in prange(n_k):
            st = seeds[k]
            buf = np.empty(n_next)
            for s in range(n_s):
                for a in range(n_a):
                    st, tot = _dirichlet_row(st, alpha, s, a, buf, ke, we, fe)
                    for j in range(n_next):
                        out[k, s, a, j] = buf[j] / tot

    @njit(parallel=True, cache=True)
    def dirichlet_policy_rows(alpha, policies, seeds, out, ke, we, fe):
        """``out[k, p, s, :] = sum_a policies[p, s, a] * theta_k(. | s, a)``, rows from the same streams.

        The draws are those of :func:`dirichlet_rows` (same streams, same order); each
        row is folded into the policy mixtures as soon as it is drawn, so only
        (K, P, S, J) is stored instead of (K, S, A, J).
        """
        n_k = out.shape[0]
        n_p = policies.shape[0]
        n_s, n_a, n_next = alpha.shape
        for k in prange(n_k):
            st = seeds[k]
            buf = np.empty(n_next)
            for p in range(n_p):
                for s in range(n_s):
                    for j in range(n_next):
                        out[k, p, s, j] = 0.0
            for s in range(n_s):
                for a in range(n_a):
                    st, tot = _dirichlet_row(st, alpha, s, a, buf, ke, we, fe)
                    inv = 1.0 / tot
                    for p in range(n_p):
                        w = policies[p, s, a] * inv
                        if w != 0.0:
                            for j in range(n_next):
                                out[k, p, s, j] += w * buf[j]

    @njit(parallel=True, cache=True)
    def batched_matmul(a, b, out):
        """``out[k] = a[k] @ b[k]`` for (K, R, J) and (K, J, G) arrays, one sample per thread.

        Many small products: OpenBLAS's threads cost more than the arithmetic here and
        collapse when the cores are shared (measured 50x slower than one thread under
        load), so the products run as plain loops, inner loop contiguous over G.
        """
        n_k, n_r, n_j = a.shape
        n_g = b.shape[2]
        for k in prange(n_k):
            for r in range(n_r):
                for g in range(n_g):
                    out[k, r, g] = 0.0
                for j in range(n_j):
                    x = a[k, r, j]
                    if x != 0.0:
                        for g in range(n_g):
                            out[k, r, g] += x * b[k, j, g]

    @njit(parallel=True, cache=True)
    def normal_gamma_means(mu, kappa, shape, rate, seeds, out, ke, we, fe):
        """``out[k, s, a] = mu_k`` with ``tau ~ Gamma(shape, rate)``, ``mu_k ~ N(mu, 1 / (kappa tau))``."""
        n_k = out.shape[0]
        n_s, n_a = mu.shape
        for k in prange(n_k):
            st = seeds[k]
            for s in range(n_s):
                for a in range(n_a):
                    st, g = _gamma(st, shape[s, a], ke, we, fe)
                    tau = max(g / rate[s, a], 1e-300)
                    st, z = _normal(st, ke, we, fe)
                    out[k, s, a] = mu[s, a] + z / math.sqrt(kappa[s, a] * tau)

    @njit(cache=True)
    def variates(kind, n, seed, a, ke, we, fe):
        """``n`` draws from one stream, for tests: unit exponentials, standard normals or Gamma(a, 1) (kind 0, 1, 2)."""
        out = np.empty(n)
        st = np.uint64(seed)
        for i in range(n):
            if kind == 0:
                st, out[i] = _exponential(st, ke, we, fe)
            elif kind == 1:
                st, out[i] = _normal(st, ke, we, fe)
            else:
                st, out[i] = _gamma(st, a, ke, we, fe)
        return out


if HAVE_NUMBA:
    # --- sparse (support="observed") kernels: rows on a CSR support, one stream per row ---
    _ROW = np.uint64(0xD6E8FEB86659FD93)

    @njit(inline="always", cache=True)
    def _row_stream(seed, r):
        # The stream of row r = s * A + a of sample k: a hash of (the sample's seed, r), so
        # a row's draws do not depend on which other rows are drawn (exact skipping).
        st, z = _next(seed ^ (np.uint64(r + 1) * _ROW))
        st, z = _next(z)
        return z

    #: A sparse row whose gammas sum below this is redrawn in log space. Exact: the
    #: normalised row of a Dirichlet is independent of the sum of its gammas, so a draw
    #: rejected on its sum alone leaves the distribution of the accepted rows unchanged.
    SPARSE_TINY_TOTAL = 1e-280

    @njit(cache=True)
    def _sparse_row(state, alpha, off, n, buf, ke, we, fe):
        # buf[:n] <- a normalised Dir(alpha[off:off + n]) row. Ordinary gammas first, for
        # every row however small its pseudo-counts; only a row whose gammas sum below
        # SPARSE_TINY_TOTAL (all near underflow: about 1e-6 likely for a row of two
        # pseudo-counts 0.01) is redrawn in log space, exactly (see SPARSE_TINY_TOTAL).
        tot = 0.0
        for i in range(n):
            state, g = _gamma(state, alpha[off + i], ke, we, fe)
            buf[i] = g
            tot += g
        if tot > SPARSE_TINY_TOTAL:
            inv = 1.0 / tot
            for i in range(n):
                buf[i] *= inv
            return state
        return _sparse_log_row(state, alpha, off, n, buf, ke, we, fe)

    @njit(cache=True)
    def _max_len(indptr):
        m = 1
        for s in range(len(indptr) - 1):
            m = max(m, indptr[s + 1] - indptr[s])
        return m

    @njit(parallel=True, cache=True)
    def sparse_rows(indptr, indices, alpha, n_a, seeds, out, ke, we, fe):
        """Dense ``out[k, s, a, j]`` (zeroed by the caller) from the sparse rows' streams."""
        n_k = out.shape[0]
        n_s = len(indptr) - 1
        width = _max_len(indptr)
        for k in prange(n_k):
            buf = np.empty(width)
            for s in range(n_s):
                lo = indptr[s]
                n = indptr[s + 1] - lo
                for a in range(n_a):
                    _sparse_row(_row_stream(seeds[k], s * n_a + a), alpha, n_a * lo + a * n, n, buf, ke, we, fe)
                    for i in range(n):
                        out[k, s, a, indices[lo + i]] = buf[i]

    @njit(parallel=True, cache=True)
    def sparse_expectations(indptr, indices, alpha, n_a, values, seeds, out, ke, we, fe):
        """``out[g, k, s, a] = sum_i theta_k(i | s, a) * values[g, k, indices[i]]`` on the support."""
        n_grid, n_k = values.shape[0], values.shape[1]
        n_s = len(indptr) - 1
        width = _max_len(indptr)
        for k in prange(n_k):
            buf = np.empty(width)
            for s in range(n_s):
                lo = indptr[s]
                n = indptr[s + 1] - lo
                for a in range(n_a):
                    _sparse_row(_row_stream(seeds[k], s * n_a + a), alpha, n_a * lo + a * n, n, buf, ke, we, fe)
                    for q in range(n_grid):
                        acc = 0.0
                        for i in range(n):
                            acc += buf[i] * values[q, k, indices[lo + i]]
                        out[q, k, s, a] = acc

    @njit(parallel=True, cache=True)
    def sparse_policy_rows(indptr, alpha, n_a, policies, seeds, out, skip, ke, we, fe):
        """``out[k, p, i] = sum_a policies[p, s, a] * theta_k(i | s, a)`` for support entry i of s.

        With ``skip``, rows (s, a) with probability 0 under every policy are not drawn: they
        add nothing, and every other row has its own stream, so the result is the same bits.
        """
        n_k = out.shape[0]
        n_p = policies.shape[0]
        n_s = len(indptr) - 1
        width = _max_len(indptr)
        for k in prange(n_k):
            buf = np.empty(width)
            for p in range(n_p):
                for i in range(out.shape[2]):
                    out[k, p, i] = 0.0
            for s in range(n_s):
                lo = indptr[s]
                n = indptr[s + 1] - lo
                for a in range(n_a):
                    if skip:
                        used = False
                        for p in range(n_p):
                            if policies[p, s, a] != 0.0:
                                used = True
                        if not used:
                            continue
                    _sparse_row(_row_stream(seeds[k], s * n_a + a), alpha, n_a * lo + a * n, n, buf, ke, we, fe)
                    for p in range(n_p):
                        w = policies[p, s, a]
                        if w != 0.0:
                            for i in range(n):
                                out[k, p, lo + i] += w * buf[i]

    @njit(parallel=True, cache=True)
    def sparse_policy_rewards(alpha, values, policies, seeds, out, ke, we, fe):
        """``out[p, k, s] = sum_a policies[p, s, a] * (w_k(s, a) . values)``, ``w ~ Dir(alpha[s, a])``.

        Categorical rewards per (s, a) cell (``alpha`` (S, A, V)), one stream per (k, s, a)
        as the sparse transition rows, and only the cells some policy uses are drawn.
        """
        n_p = policies.shape[0]
        n_k = seeds.shape[0]
        n_s, n_a, n_v = alpha.shape
        flat = alpha.reshape(n_s * n_a * n_v)
        for k in prange(n_k):
            buf = np.empty(n_v)
            for p in range(n_p):
                for s in range(n_s):
                    out[p, k, s] = 0.0
            for s in range(n_s):
                for a in range(n_a):
                    used = False
                    for p in range(n_p):
                        if policies[p, s, a] != 0.0:
                            used = True
                    if not used:
                        continue
                    _sparse_row_fast(
                        _row_stream(seeds[k], s * n_a + a), flat, (s * n_a + a) * n_v, n_v, buf, ke, we, fe
                    )
                    r = 0.0
                    for v in range(n_v):
                        r += buf[v] * values[v]
                    for p in range(n_p):
                        out[p, k, s] += policies[p, s, a] * r

    @njit(parallel=True, cache=True)
    def sparse_contract(indptr, indices, mixed, b, out):
        """``out[k, p, s, g] = sum_i mixed[k, p, i] * b[k, indices[i], g]`` over the support of s."""
        n_k, n_p = mixed.shape[0], mixed.shape[1]
        n_s = len(indptr) - 1
        n_g = b.shape[2]
        for k in prange(n_k):
            for p in range(n_p):
                for s in range(n_s):
                    for g in range(n_g):
                        out[k, p, s, g] = 0.0
                    for i in range(indptr[s], indptr[s + 1]):
                        x = mixed[k, p, i]
                        if x != 0.0:
                            j = indices[i]
                            for g in range(n_g):
                                out[k, p, s, g] += x * b[k, j, g]

    @njit(inline="always", cache=True)
    def _gamma_mt_dc(state, d, c, ke, we, fe):
        # _gamma_mt with its constants d = a - 1/3 and c = 1 / sqrt(9 d) given: the same loop.
        while True:
            state, x = _normal(state, ke, we, fe)
            v = 1.0 + c * x
            if v <= 0.0:
                continue
            v = v * v * v
            state, u = _uniform(state)
            if u < 1.0 - 0.0331 * x * x * x * x:
                return state, d * v
            if math.log(u) < 0.5 * x * x + d * (1.0 - v + math.log(v)):
                return state, d * v

    @njit(cache=True)
    def _sparse_row_fast(state, alpha, off, n, buf, ke, we, fe):
        # _sparse_row, bit for bit, with the constants of Marsaglia & Tsang's method (a square
        # root and two divisions a variate) computed once per run of equal pseudo-counts: a
        # row is mostly the bare prior, so they are computed about once a row.
        tot = 0.0
        a_prev = -1.0
        d = 0.0
        c = 0.0
        inv_a = 0.0
        for i in range(n):
            a = alpha[off + i]
            if a == 1.0:
                state, g = _exponential(state, ke, we, fe)
            else:
                m = int(a)
                if m == a and m <= 16:
                    g = 0.0
                    for _ in range(m):
                        state, e = _exponential(state, ke, we, fe)
                        g += e
                else:
                    if a != a_prev:
                        d = (a if a >= 1.0 else a + 1.0) - 1.0 / 3.0
                        c = 1.0 / math.sqrt(9.0 * d)
                        inv_a = 1.0 / a
                        a_prev = a
                    state, g = _gamma_mt_dc(state, d, c, ke, we, fe)
                    if a < 1.0:
                        state, u = _uniform(state)
                        g = g * (1.0 - u) ** inv_a
            buf[i] = g
            tot += g
        if tot > SPARSE_TINY_TOTAL:
            inv = 1.0 / tot
            for i in range(n):
                buf[i] *= inv
            return state
        # the rare log-space redraw: _sparse_row's, from the state after the ordinary gammas
        return _sparse_log_row(state, alpha, off, n, buf, ke, we, fe)

    @njit(cache=True)
    def _sparse_log_row(state, alpha, off, n, buf, ke, we, fe):
        # The log-space redraw of _sparse_row and _sparse_row_fast (see SPARSE_TINY_TOTAL).
        zmax = -math.inf
        best = 0
        best_key = math.inf
        for i in range(n):
            x = alpha[off + i]
            state, g = _gamma(state, 1.0 + x, ke, we, fe)
            state, u = _uniform(state)
            e = -math.log1p(-u)
            z = math.log(g) - e / x
            buf[i] = z
            zmax = max(zmax, z)
            key = math.log(e) - math.log(x)
            if key < best_key:
                best_key = key
                best = i
        if zmax == -math.inf:
            for i in range(n):
                buf[i] = 1.0 if i == best else 0.0
            return state
        tot = 0.0
        for i in range(n):
            buf[i] = math.exp(buf[i] - zmax)
            tot += buf[i]
        for i in range(n):
            buf[i] /= tot
        return state

    @njit(parallel=True, cache=True)
    def sparse_policy_step(indptr, indices, alpha, n_a, policies, seeds, b, inverse, out, skip, ke, we, fe):
        """The sparse planner step in one pass: :func:`sparse_policy_rows`, then :func:`sparse_contract`.

        ``out[p, g, k, s] = sum_i m_k(p, i) * b[k, indices[i], inverse[g]]`` over the support of
        ``s``, where ``m_k(p, i) = sum_a policies[p, s, a] * theta_k(i | s, a)`` is state ``s``'s
        slice of the policy mixtures. Each state's mixture is built in a thread-local (P, n)
        buffer, contracted with the (deduplicated) value columns ``b`` (K, J, G_unique) at
        once and written straight into the planner's (P, G, K, S) layout, column ``inverse[g]``
        as column ``g``: the (K, P, nnz) mixtures and the (K, P, S, G_unique) product are never
        materialized. The rows come from the same per-row streams, every sum is accumulated in
        the same order and with the same skips as the two kernels (``0.0`` plus ``w * x`` for
        the first term), so the result is bitwise theirs (tests/test_sltd_sparse.py checks it).
        """
        n_k = seeds.shape[0]
        n_p = policies.shape[0]
        n_s = len(indptr) - 1
        n_u = b.shape[2]
        n_grid = inverse.shape[0]
        width = _max_len(indptr)
        for k in prange(n_k):
            buf = np.empty(width)
            mix = np.empty((n_p, width))
            acc = np.empty(n_u)
            for s in range(n_s):
                lo = indptr[s]
                n = indptr[s + 1] - lo
                for p in range(n_p):
                    for i in range(n):
                        mix[p, i] = 0.0
                for a in range(n_a):
                    if skip:
                        used = False
                        for p in range(n_p):
                            if policies[p, s, a] != 0.0:
                                used = True
                        if not used:
                            continue
                    _sparse_row_fast(_row_stream(seeds[k], s * n_a + a), alpha, n_a * lo + a * n, n, buf, ke, we, fe)
                    for p in range(n_p):
                        w = policies[p, s, a]
                        if w != 0.0:
                            for i in range(n):
                                mix[p, i] += w * buf[i]
                for p in range(n_p):
                    for g in range(n_u):
                        acc[g] = 0.0
                    for i in range(n):
                        x = mix[p, i]
                        if x != 0.0:
                            j = indices[lo + i]
                            for g in range(n_u):
                                acc[g] += x * b[k, j, g]
                    for g in range(n_grid):
                        out[p, g, k, s] = acc[inverse[g]]

    @njit(parallel=True, cache=True)
    def sparse_plan_step(
        indptr,
        indices,
        alpha,
        n_a,
        policies,
        seeds,
        values,
        first,
        inverse,
        rewards,
        costs,
        tie_tol,
        one_step,
        skip,
        v_exp,
        below,
        ke,
        we,
        fe,
    ):
        """One bootstrap's share of a planner step, fused (see ``agents.sltd.planner.plan``).

        With ``e_p = sum_i m_k(p, i) * values[g, k, indices[i]]`` (the policy mixtures of
        :func:`sparse_policy_step`, contracted with the distinct value rows ``values[first]``,
        column ``inverse[g]`` as column ``g``), for the target (p = 0) and the expert (p = 1):
        ``V_tar = rewards[0, k, s] + e_0`` is written over ``values[g, k, s]`` (s < S: the
        planner keeps V_tar there until the step's decisions are known), ``V_0 = rewards[1, k,
        s] + e_1`` into ``v_exp[g, k, s]``, and ``below[g, k, s] = d_tar < rhs - tie_tol * (1 +
        |rhs|)`` with ``rhs = d_0 - costs[g]`` (``d`` the values, or the rewards alone with
        ``one_step``): the planner's deferral test. The same floating-point operations in the
        same order as the planner's numpy code, so the same bits. Sample ``k``'s value rows
        are copied into a thread-local (J, G_unique) block before any of them is overwritten.
        """
        n_k = seeds.shape[0]
        n_p = policies.shape[0]
        n_s = len(indptr) - 1
        n_j = values.shape[2]
        n_u = first.shape[0]
        n_grid = inverse.shape[0]
        width = _max_len(indptr)
        for k in prange(n_k):
            buf = np.empty(width)
            mix = np.empty((n_p, width))
            acc = np.empty((n_p, n_u))
            bk = np.empty((n_j, n_u))
            e = np.empty((n_p, n_u, n_s))  # sample k's expectations, written out grid point by grid point
            for u in range(n_u):
                for j in range(n_j):
                    bk[j, u] = values[first[u], k, j]
            for s in range(n_s):
                lo = indptr[s]
                n = indptr[s + 1] - lo
                for p in range(n_p):
                    for i in range(n):
                        mix[p, i] = 0.0
                for a in range(n_a):
                    if skip:
                        used = False
                        for p in range(n_p):
                            if policies[p, s, a] != 0.0:
                                used = True
                        if not used:
                            continue
                    _sparse_row_fast(_row_stream(seeds[k], s * n_a + a), alpha, n_a * lo + a * n, n, buf, ke, we, fe)
                    for p in range(n_p):
                        w = policies[p, s, a]
                        if w != 0.0:
                            for i in range(n):
                                mix[p, i] += w * buf[i]
                for p in range(n_p):
                    for u in range(n_u):
                        acc[p, u] = 0.0
                    for i in range(n):
                        x = mix[p, i]
                        if x != 0.0:
                            j = indices[lo + i]
                            for u in range(n_u):
                                acc[p, u] += x * bk[j, u]
                    for u in range(n_u):
                        e[p, u, s] = acc[p, u]
            # contiguous over s: the writes stream through (G, K, S) instead of striding by K * S
            for g in range(n_grid):
                u = inverse[g]
                c = costs[g]
                for s in range(n_s):
                    r_t = rewards[0, k, s]
                    r_0 = rewards[1, k, s]
                    vt = r_t + e[0, u, s]
                    v0 = r_0 + e[1, u, s]
                    if one_step:
                        rhs = r_0 - c
                        below[g, k, s] = r_t < rhs - (abs(rhs) + 1.0) * tie_tol
                    else:
                        rhs = v0 - c
                        below[g, k, s] = vt < rhs - (abs(rhs) + 1.0) * tie_tol
                    values[g, k, s] = vt
                    v_exp[g, k, s] = v0

    _HASH = np.uint64(0x9E3779B97F4A7C15)

    @njit(parallel=True, cache=True)
    def sparse_unique_rows(bits):
        """``(first, inverse)`` of the distinct rows of ``bits`` (G, L) uint64, as ``unique_value_rows``.

        The same contract as :func:`agents.sltd.posterior.unique_value_rows` (rows equal bit
        for bit, ``first`` in order of first appearance, ``bits[first[inverse[g]]] ==
        bits[g]``), without Python's per-row loop: a wrapping multiply-add hash per row (in
        parallel), then a bit-for-bit comparison with each earlier distinct row of equal hash.
        """
        n_g, n_l = bits.shape
        keys = np.empty(n_g, dtype=np.uint64)
        for g in prange(n_g):
            h = np.uint64(0)
            for i in range(n_l):
                h = h * _HASH + bits[g, i]
            keys[g] = h
        first = np.empty(n_g, dtype=np.intp)
        inverse = np.empty(n_g, dtype=np.intp)
        n_u = 0
        for g in range(n_g):
            found = -1
            for u in range(n_u):
                f = first[u]
                if keys[f] == keys[g]:
                    same = True
                    for i in range(n_l):
                        if bits[g, i] != bits[f, i]:
                            same = False
                            break
                    if same:
                        found = u
                        break
            if found < 0:
                first[n_u] = g
                inverse[g] = n_u
                n_u += 1
            else:
                inverse[g] = found
        return first[:n_u].copy(), inverse

    @njit(cache=True)
    def sparse_row_draws(alpha, offsets, seed, fast, out, ke, we, fe):
        """``out[r, :n_r]`` <- row ``r`` (``alpha[offsets[r]:offsets[r + 1]]``) from row ``r``'s stream of
        ``seed``, by ``_sparse_row_fast`` (``fast``) or ``_sparse_row``: tests check they are the same bits.
        """
        buf = np.empty(out.shape[1])
        for r in range(len(offsets) - 1):
            lo = offsets[r]
            n = offsets[r + 1] - lo
            st = _row_stream(seed, r)
            if fast:
                _sparse_row_fast(st, alpha, lo, n, buf, ke, we, fe)
            else:
                _sparse_row(st, alpha, lo, n, buf, ke, we, fe)
            for i in range(n):
                out[r, i] = buf[i]


def set_threads(n: int | None) -> None:
    """Use ``n`` numba threads (all cores when ``None``); a no-op without numba."""
    if HAVE_NUMBA:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else n)
