"""Exact mutual nearest neighbours (largest dot product) of query and map descriptors, at about the
cost of the similarity products themselves.

One product per (query, map image) pair into a reused buffer (no padding, no masking pass), then
value-only passes over it while it is in cache: row maxima, column maxima (as maxima of 16-row
groups, 4x quicker than torch's reduction along columns), and, with the few entries that can be
mutual set aside, the rows' and columns' second bests. No index-returning reduction is needed (they
cost more than the product): with E the products' rounding-error bound (Higham's gamma_n for n
terms in any order, times the norms), an exact mutual pair (i, j) has a computed value within 2E
of row i's maximum and within 2E of column j's, and so column j's maximum lies within 2E of row i's;
a sorted search of the column maxima finds those few (i, j), and their values are gathered. A pair
that is both maxima, alone in its row and column, with both second bests more than 2E below, is
mutual in exact arithmetic; a row with no such (i, j) is not. Every other row is decided from its
near entries (within 2E of the maxima, read from the buffer) in float64 (products of float32
values are exact there; each entry's own bound), and exactly where even float64 cannot tell (its
sums are exact for integer-valued or repeated descriptors; ``fractions.Fraction`` otherwise),
exact ties going to the lowest index. The result is the exact mutual nearest neighbours, whatever
the machine's summation order; float32 products in another order (another batch shape, another
BLAS kernel) can differ from it only where their own rounding decided a near tie.

The same certificate lets the products run in bfloat16 or float16 (inputs rounded, accumulated in
float32, output rounded: a larger bound, more rows decided again): where a CPU has matrix or
vector units for them (AMX, AVX-512 BF16/FP16) or on a GPU, ``precision="auto"`` times each
against float32 on a spread of batches (each warmed up first), checks that they give float32's
matches, and keeps the fastest; elsewhere it keeps float32. A precision that gives other matches
there means the certificate failed, and is an error (``CertificateFailed``), never a silent drop.
On CUDA, TF32 and cuBLAS's reduced-precision reductions are off while matching (and restored
after): both would break the bounds; tensor cores' float32 accumulation need not round to
nearest, so the reduced types' bound takes four times its unit roundoff there.

May import: localize.rounding.
"""

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from .rounding import DTYPES, PRECISIONS, Descriptors, candidate_precisions, error_bound, exact_best

CALIBRATION_BATCHES = 8
BLOCK = 2**20  # similarities per batch of small pairs (4 MB in float32); a pair above a quarter is alone
GROUP = 16  # rows per group in column maxima
# the accumulator's unit roundoff as a multiple of round-to-nearest's, per device type: tensor
# cores may truncate (rounding.error_bound)
ACCUMULATION = {"cuda": 4.0}
# torch's switches that would let a CUDA product leave the bounds (TF32 inputs, reduced-precision
# reductions inside float16 / bfloat16 GEMMs)
CUDA_FLAGS = ("allow_tf32", "allow_fp16_reduced_precision_reduction", "allow_bf16_reduced_precision_reduction")


class CertificateFailed(RuntimeError):
    """A reduced precision gave other matches than float32 on the calibration batches: the error
    bound did not hold for this device's products."""


@dataclass
class MatchStats:
    precision: str = "float32"
    pairs: int = 0
    crowded: int = 0  # pairs whose column maxima crowd together: matched by their rows' argmax
    product_seconds: float = 0.0  # the similarity products alone
    pass_seconds: float = 0.0  # the row and column maxima passes
    recheck_seconds: float = 0.0  # rows decided again
    seconds: float = 0.0
    rechecked: dict = field(default_factory=dict)  # rows decided again: {"float64": n, "exact": n}
    calibration: dict = field(default_factory=dict)  # seconds per precision on the first pairs


def merge_stats(stats, other):
    """Add ``other``'s counts and times into ``stats`` (a calibration's, into the run's)."""
    stats.pairs += other.pairs
    stats.crowded += other.crowded
    for name in ("product_seconds", "pass_seconds", "recheck_seconds"):
        setattr(stats, name, getattr(stats, name) + getattr(other, name))
    for k, v in other.rechecked.items():
        stats.rechecked[k] = stats.rechecked.get(k, 0) + v
    return stats


@contextmanager
def exact_cuda_products(device):
    """On a CUDA device: TF32 and the reduced-precision reductions off while inside, restored after
    (whatever they were, also on an error); elsewhere nothing to do."""
    if torch.device(device).type != "cuda":
        yield
        return
    matmul = torch.backends.cuda.matmul
    saved = {name: getattr(matmul, name) for name in CUDA_FLAGS}
    try:
        for name in CUDA_FLAGS:
            setattr(matmul, name, False)
        yield
    finally:
        for name, value in saved.items():
            setattr(matmul, name, value)


def group_max(s):
    """Maxima of groups of ``GROUP`` consecutive rows, per column, of (B, n, w) ``s``: (B, ceil(n / GROUP), w);
    their maximum is ``s.amax(1)``, 4x quicker than torch's reduction along columns."""
    b, n, w = s.shape
    whole = n - n % GROUP
    parts = [s[:, :whole].view(b, whole // GROUP, GROUP, w).amax(2)] if whole else []
    if whole < n:
        parts.append(s[:, whole:].amax(1, keepdim=True))
    return torch.cat(parts, 1) if len(parts) > 1 else parts[0]


class _Block:
    """One pair's similarities (n, w) on the device, read as numpy: gathers of entries, rows, columns."""

    def __init__(self, s):
        self.s, self.n, self.w = s, s.shape[0], s.shape[1]
        self.np = s.numpy() if s.device.type == "cpu" and s.dtype != torch.bfloat16 else None

    def at(self, rows, cols):
        if self.np is not None:
            return self.np[rows, cols].astype(np.float32)
        dev = self.s.device
        return self.s[torch.as_tensor(rows, device=dev), torch.as_tensor(cols, device=dev)].float().cpu().numpy()

    def rows(self, rows):
        return self.s[torch.as_tensor(rows, device=self.s.device)].float()

    def row_max_without(self, rows, cols, values=None):
        """Each row's maximum without its entry (row, col), ``values`` (set aside in place)."""
        dev = self.s.device
        rows_t, cols_t = torch.as_tensor(rows, device=dev), torch.as_tensor(cols, device=dev)
        kept = self.s[rows_t, cols_t] if values is None else torch.as_tensor(values, device=dev).to(self.s.dtype)
        self.s[rows_t, cols_t] = -torch.inf
        out = self.s.amax(1)[rows_t].float().cpu().numpy()
        self.s[rows_t, cols_t] = kept
        return out

    def cols(self, cols):
        return self.s[:, torch.as_tensor(cols, device=self.s.device)].float().cpu().numpy()


def _column_second(blk, groups, pr, r, c):
    """Column c's largest entry other than (r, c), for each (r, c) of pair ``pr`` (rows ``r`` of the
    block's flat rows, each pair's n_max rows in turn): the other groups' maxima, then the rest of
    r's own group."""
    n = blk.n // len(groups)
    local = r - pr * n
    g = local // GROUP
    if len(groups) == 1:  # (groups, P): a quicker gather than the batch's
        others = groups[0][:, c]
        others[g, np.arange(len(r))] = -np.inf
        others = others.max(0) if len(others) else np.full(len(r), -np.inf, np.float32)
    else:
        others = groups[pr[:, None], np.arange(groups.shape[1])[None, :], c[:, None]]  # (P, groups)
        others[np.arange(len(r)), g] = -np.inf
        others = others.max(1)
    mates = GROUP * g[:, None] + np.arange(GROUP)
    inside = blk.at(pr[:, None] * n + np.minimum(mates, n - 1), np.repeat(c[:, None], GROUP, axis=1))
    inside[(mates >= n) | (mates == local[:, None])] = -np.inf
    return np.maximum(others, inside.max(1))


def _decide_rows(d, blk, rows, q_lo, m_lo, rv, cm, e2, stats):
    """Exact decisions for ``rows`` of a pair's block (query rows q_lo + i, map rows m_lo + j) from
    their near entries: (rows, columns) of the mutual pairs among them."""
    stats.rechecked["float64"] = stats.rechecked.get("float64", 0) + len(rows)
    t = time.perf_counter()
    sub = blk.rows(rows).cpu().numpy()
    # the row's exact best is among these (written as "not below": an overflowed float32 value or
    # bound, NaN, leaves the entry among the candidates rather than dropping it)
    k, j = np.nonzero(~(sub < (rv[rows] - e2)[:, None]))
    i = rows[k]
    pick = exact_best(d, k, q_lo + i, m_lo + j, len(rows), j)
    best_j = j[pick]
    cols, inverse = np.unique(best_j, return_inverse=True)
    ci, cc = np.nonzero(~(blk.cols(cols) < (cm[cols] - e2)[None, :]))  # and the column's among these
    cpick = exact_best(d, cc, q_lo + ci, m_lo + cols[cc], len(cols), ci)
    mutual = ci[cpick][inverse] == rows
    stats.recheck_seconds += time.perf_counter() - t
    return rows[mutual], best_j[mutual]


def _match_by_index(d, blk, rv, groups, cm, q_lo, m_lo, e2, stats):
    """_match_batch for a pair whose column maxima crowd together: each row's argmax (torch's
    index-returning reduction, one more pass) is its one candidate; a row whose argmax is certain
    and far below its column's maximum is not mutual."""
    n = blk.n
    _, arg = blk.s.max(1)
    r, c = np.arange(n), arg.cpu().numpy()
    r2 = blk.row_max_without(r, c)
    row_sure = rv - r2 > e2
    near = cm[c] - rv <= e2  # the column's maximum is this row's value, or might be in exact arithmetic
    cand = np.flatnonzero(near)
    c2 = _column_second(blk, groups[None], np.zeros(len(cand), np.int64), cand, c[cand])
    alone = np.bincount(c[cand], minlength=blk.w)[c[cand]] == 1
    sure = row_sure[cand] & (rv[cand] == cm[c[cand]]) & alone & (cm[c[cand]] - c2 > e2)
    rows, cols = cand[sure], c[cand][sure]
    unsure = np.union1d(cand[~sure], np.flatnonzero(~near & ~row_sure))
    if len(unsure):
        more = _decide_rows(d, blk, unsure, q_lo, m_lo, rv, cm, e2, stats)
        rows, cols = np.concatenate([rows, more[0]]), np.concatenate([cols, more[1]])
    return rows, cols


def plan_batches(nq, nm, block, waste=0.25):
    """Pairs (indices into ``nq``, ``nm``) in batches for one padded product each: sorted by size,
    a batch takes the next pair while its real similarities so far are at most a quarter of
    ``block`` and, with that pair, its padded similarities fit ``block`` and pad at most ``waste`` of
    them (so a batch ends between a quarter and all of ``block``: large enough to be efficient, and
    its buffer stays within ``block``); a pair larger than a quarter of ``block`` is a batch of its
    own, unpadded (its product is large enough to be efficient alone)."""
    order = np.lexsort((nq, nm))
    batches, lo = [], 0
    while lo < len(order):
        hi, lq, lm, real = lo + 1, nq[order[lo]], nm[order[lo]], nq[order[lo]] * nm[order[lo]]
        while hi < len(order) and real * 4 <= block:
            k = order[hi]
            q2, m2 = max(lq, nq[k]), max(lm, nm[k])
            size = (hi + 1 - lo) * q2 * m2
            if size > block or size > (1 + waste) * (real + nq[k] * nm[k]):
                break
            lq, lm, real, hi = q2, m2, real + nq[k] * nm[k], hi + 1
        batches.append(order[lo:hi])
        lo = hi
    return batches


def _products(d, q_lo, q_hi, m_lo, m_hi, precision, buf):
    """The batch's similarities (B, n, w), padded entries -inf (for a batch of one: no padding, and
    no masking pass)."""
    q, m, _ = d.get(precision)
    nq, nm = q_hi - q_lo, m_hi - m_lo
    n, w, b = int(nq.max()), int(nm.max()), len(nq)
    out = buf[: b * n * w].view(b, n, w)
    if b == 1:
        torch.mm(q[q_lo[0] : q_hi[0]], m[m_lo[0] : m_hi[0]].T, out=out[0])
        return out
    dev = d.device
    valid_q = torch.arange(n, device=dev)[None] < torch.as_tensor(nq, device=dev)[:, None]
    valid_m = torch.arange(w, device=dev)[None] < torch.as_tensor(nm, device=dev)[:, None]
    rows_q = torch.as_tensor(q_lo, device=dev)[:, None] + torch.arange(n, device=dev)[None]
    rows_m = torch.as_tensor(m_lo, device=dev)[:, None] + torch.arange(w, device=dev)[None]
    qb, mb = q[torch.where(valid_q, rows_q, 0)], m[torch.where(valid_m, rows_m, 0)]
    torch.bmm(qb, mb.transpose(1, 2), out=out)
    out.masked_fill_(~(valid_q[:, :, None] & valid_m[:, None, :]), -torch.inf)
    return out


def _match_batch(d, q_lo, q_hi, m_lo, m_hi, norms, precision, buf, stats):
    """(pair in batch, query row, map row) arrays of the batch's exact mutual nearest neighbours
    (offsets in the images); ``norms``: (B, 2) the largest query and map descriptor norms of each pair."""
    q, _, (sq, sm) = d.get(precision)
    rel, tiny = error_bound(precision, q.shape[1], ACCUMULATION.get(d.device.type, 1.0))
    t = time.perf_counter()
    s = _products(d, q_lo, q_hi, m_lo, m_hi, precision, buf)
    if d.device.type == "cuda":
        torch.cuda.synchronize(d.device)
    stats.product_seconds += time.perf_counter() - t
    t = time.perf_counter()
    b, n, w = s.shape
    rv, groups = s.amax(2).float().cpu().numpy().ravel(), group_max(s).float().cpu().numpy()
    cm = groups.max(1)  # (B, w)
    stats.pass_seconds += time.perf_counter() - t
    # any computed entry is within E of exact (in the products' units); e2 = 2E, and room for the
    # float32 rounding of the comparisons (half an ulp of the largest possible |entry|, each)
    largest = norms[:, 0] * sq * norms[:, 1] * sm
    e2 = 2 * (rel * largest + tiny) + largest * 2.0**-20
    nq, nm = q_hi - q_lo, m_hi - m_lo
    pr = np.repeat(np.arange(b), n)  # each flat row's pair
    e2r = e2[pr]
    # column maxima of all pairs in one sorted list, pair p's shifted by p * shift (past the others)
    shift = 4 * (largest.max() + e2.max())
    keys = (cm + shift * np.arange(b)[:, None]).ravel()
    order = np.argsort(keys)
    keys = keys[order]
    needle = rv + shift * pr
    by_rv = np.argsort(needle)
    lo, count = np.empty(b * n, np.int64), np.empty(b * n, np.int64)
    lo[by_rv] = np.searchsorted(keys, needle[by_rv] - e2r[by_rv], "left")
    count[by_rv] = np.searchsorted(keys, needle[by_rv] + e2r[by_rv], "right")
    count -= lo
    count[(np.arange(b * n) - pr * n) >= nq[pr]] = 0  # padded rows
    per_pair = np.bincount(pr, weights=count, minlength=b)
    crowded = np.flatnonzero(per_pair > 4 * (nq + nm))  # column maxima crowd together (near-equal descriptors)
    stats.crowded += len(crowded)
    count[np.isin(pr, crowded)] = 0
    # every (r, c) whose column maximum is within 2E of row r's, then those within 2E of both maxima
    total = int(count.sum())
    r = np.repeat(np.arange(b * n), count)
    cf = order[np.arange(total) - np.repeat(np.cumsum(count) - count - lo, count)]  # flat: pair * w + column
    p, c = pr[r], cf % w
    blk = _Block(s.view(b * n, w))
    v = blk.at(r, c)
    keep = (v >= rv[r] - e2r[r]) & (v >= cm.ravel()[cf] - e2r[r])
    r, cf, p, c, v = r[keep], cf[keep], p[keep], c[keep], v[keep]
    r2 = blk.row_max_without(r, c, v)
    c2 = _column_second(blk, groups, p, r, c)
    alone = (np.bincount(r, minlength=b * n)[r] == 1) & (np.bincount(cf, minlength=b * w)[cf] == 1)
    margin = e2r[r]
    with np.errstate(invalid="ignore"):  # overflowed products (inf - inf): not sure, decided again
        sure = (v == rv[r]) & (v == cm.ravel()[cf]) & alone & (rv[r] - r2 > margin) & (cm.ravel()[cf] - c2 > margin)
    found = [(p[sure], r[sure] - p[sure] * n, c[sure])]
    unsure = np.unique(r[~sure])
    for k in np.union1d(np.unique(pr[unsure]), crowded):  # pairs with rows to decide again
        n_k, w_k = int(nq[k]), int(nm[k])
        pair = _Block(s[k, :n_k, :w_k])
        rv_k, cm_k, args = (
            rv[k * n : k * n + n_k],
            cm[k, :w_k],
            (int(q_lo[k]), int(m_lo[k]), float(e2[k])),
        )
        if k in crowded:
            i, j = _match_by_index(d, pair, rv_k, groups[k, :, :w_k], cm_k, *args, stats)
        else:
            i, j = _decide_rows(d, pair, unsure[pr[unsure] == k] - k * n, *args[:2], rv_k, cm_k, *args[2:], stats)
        found.append((np.full(len(i), k), i, j))
    return [np.concatenate(x).astype(np.int64) for x in zip(*found)]


def product_floor(q_desc, q_start, m_desc, m_start, pair_q, pair_m, device="cpu", block=BLOCK):
    """Seconds of the float32 products alone (plain mm / bmm of the same shapes, same batches, into
    one buffer): the floor that matching is measured against."""
    pair_q, pair_m = np.asarray(pair_q, dtype=np.int64), np.asarray(pair_m, dtype=np.int64)
    q_lo, q_hi, m_lo, m_hi = q_start[pair_q], q_start[pair_q + 1], m_start[pair_m], m_start[pair_m + 1]
    todo = np.flatnonzero((q_hi > q_lo) & (m_hi > m_lo))
    batches = [todo[k] for k in plan_batches((q_hi - q_lo)[todo], (m_hi - m_lo)[todo], block)]
    d = Descriptors(q_desc, m_desc, device)
    q, m = d.q["float32"], d.m["float32"]
    size = max([len(k) * int((q_hi - q_lo)[k].max() * (m_hi - m_lo)[k].max()) for k in batches], default=0)
    buf = torch.empty(size, device=d.device)
    padded = []
    for k in batches:  # the padded inputs are gathered beforehand: only the products are timed
        if len(k) == 1:
            padded.append((q[q_lo[k[0]] : q_hi[k[0]]], m[m_lo[k[0]] : m_hi[k[0]]].T))
            continue
        n, w = int((q_hi - q_lo)[k].max()), int((m_hi - m_lo)[k].max())
        rows_q = np.minimum(q_lo[k][:, None] + np.arange(n), len(q) - 1)
        rows_m = np.minimum(m_lo[k][:, None] + np.arange(w), len(m) - 1)
        rows_q, rows_m = torch.as_tensor(rows_q, device=d.device), torch.as_tensor(rows_m, device=d.device)
        padded.append((q[rows_q], m[rows_m].transpose(1, 2)))
    t = time.perf_counter()
    for a, bt in padded:
        out = buf[: a.numel() // a.shape[-1] * bt.shape[-1]].view(*a.shape[:-1], bt.shape[-1])
        (torch.mm if a.dim() == 2 else torch.bmm)(a, bt, out=out)
    if d.device.type == "cuda":
        torch.cuda.synchronize(d.device)
    return time.perf_counter() - t


def _same_rows(a, b):
    """Whether two batches' matches are the same set (each precision finds them in its own order)."""
    return np.array_equal(np.unique(a, axis=0), np.unique(b, axis=0))


def _image_max(norm, start):
    """The largest descriptor norm of each image (0 for images without descriptors)."""
    norm = norm.cpu().numpy()
    out = np.zeros(len(start) - 1)
    has = np.flatnonzero(np.diff(start) > 0)
    if len(has):
        out[has] = np.maximum.reduceat(norm, start[has])
    return out


def mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m, precision="auto", device="cpu", stats=None,
                   block=BLOCK):  # fmt: skip
    """Exact mutual nearest neighbours of every (query, map image) pair: rows (pair index, query
    keypoint, map descriptor row), sorted. ``stats`` (a MatchStats) receives the precision used
    and the times; ``block``: similarities per batch of small pairs."""
    stats = stats if stats is not None else MatchStats()
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose from {PRECISIONS}")
    t0 = time.perf_counter()
    pair_q, pair_m = np.asarray(pair_q, dtype=np.int64), np.asarray(pair_m, dtype=np.int64)
    q_lo, q_hi, m_lo, m_hi = q_start[pair_q], q_start[pair_q + 1], m_start[pair_m], m_start[pair_m + 1]
    todo = np.flatnonzero((q_hi > q_lo) & (m_hi > m_lo))
    batches = [todo[k] for k in plan_batches((q_hi - q_lo)[todo], (m_hi - m_lo)[todo], block)]
    d = Descriptors(q_desc, m_desc, device)
    size = max([len(k) * int((q_hi - q_lo)[k].max() * (m_hi - m_lo)[k].max()) for k in batches], default=0)
    norms = np.stack([_image_max(d.q_norm, q_start)[pair_q], _image_max(d.m_norm, m_start)[pair_m]], axis=1)
    bufs = {}

    def run(k, precision, st):
        if precision not in bufs:
            bufs[precision] = torch.empty(size, dtype=DTYPES[precision], device=d.device)
        pb, i, j = _match_batch(d, q_lo[k], q_hi[k], m_lo[k], m_hi[k], norms[k], precision, bufs[precision], st)
        return np.stack([k[pb], i, m_lo[k][pb] + j], axis=1)

    with exact_cuda_products(d.device):
        out = []
        candidates = candidate_precisions(precision, device)
        chosen = candidates[0]
        if len(candidates) > 1 and batches:  # on a spread of batches: the quickest, once all give float32's matches
            sample = sorted(set(range(0, len(batches), max(1, len(batches) // CALIBRATION_BATCHES))))
            results, calibration = {}, {}
            for p in candidates:
                run(batches[sample[0]], p, MatchStats())  # warm-up (kernels, buffers): not timed
                calibration[p] = MatchStats()
                t = time.perf_counter()
                results[p] = [run(batches[k], p, calibration[p]) for k in sample]
                stats.calibration[p] = time.perf_counter() - t
            wrong = [p for p in candidates if not all(map(_same_rows, results[p], results["float32"]))]
            if wrong:
                raise CertificateFailed(
                    f"{', '.join(wrong)} products on {d.device} gave other matches than float32 on the calibration"
                    " batches: their error bound does not hold on this device (use --matching-precision float32)"
                )
            chosen = min(candidates, key=stats.calibration.get)
            out += results[chosen]
            merge_stats(stats, calibration[chosen])
            batches = [k for n, k in enumerate(batches) if n not in set(sample)]
        stats.precision = chosen
        out += [run(k, chosen, stats) for k in batches]
    stats.pairs += len(todo)
    if d.cache:
        stats.rechecked["exact"] = stats.rechecked.get("exact", 0) + len(d.cache)  # Fraction sums
    stats.seconds += time.perf_counter() - t0
    if not out:
        return np.zeros((0, 3), dtype=np.int64)
    res = np.concatenate(out).astype(np.int64)
    return res[np.lexsort((res[:, 1], res[:, 0]))]
