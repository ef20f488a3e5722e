"""How far a computed similarity can be from the exact one, and exact arithmetic where that is too
far to tell: the precisions the matcher's products may run in (float32, bfloat16, float16), their
rounding-error bounds (Higham's gamma_n for a dot product of n terms in any summation order; for the
reduced types also the inputs' and the output's rounding, and float16's subnormals), which of them
this machine may run quicker (CPU flags of AMX / AVX-512 BF16 / FP16 units, or a GPU), the
descriptors as each precision sees them, and the exact argmax of a few entries (float64 products
of float32 values with each entry's own bound; the float64 values themselves where their sums are
exact; ``fractions.Fraction`` where neither can tell; exact ties to the lowest index).

May import: nothing of the package.
"""

from fractions import Fraction
from pathlib import Path

import numpy as np
import torch

PRECISIONS = ("auto", "float32", "bfloat16", "float16")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16, "float64": torch.float64}
UNIT_ROUNDOFF = {"float32": 2.0**-24, "bfloat16": 2.0**-8, "float16": 2.0**-11, "float64": 2.0**-53}
# CPU flags (/proc/cpuinfo) of units that make the reduced type's products quicker than float32's
CPU_FLAGS = {"bfloat16": ("amx_bf16", "avx512_bf16"), "float16": ("amx_fp16", "avx512_fp16")}
# Half the spacing of each type's subnormals: the absolute error of a value rounded into that range
# (an underflowing product or input), which no relative bound covers
# (bfloat16: float32's smallest normal, as AMX flushes bfloat16 subnormals to zero; float64: its
# smallest subnormal, as half of it is not a float64)
SUBNORMAL = {"float16": 2.0**-25, "bfloat16": 2.0**-126, "float32": 2.0**-150, "float64": 2.0**-1074}
SLACK = 1 + 2.0**-20  # float64 margins: room for their own rounding
# Norms below this are computed again in float64: their float32 squares may underflow
TINY_NORM = 2.0**-50


def gamma(n, u):
    return n * u / (1 - n * u)


def error_bound(precision, dim, accumulation=1.0):
    """(rel, abs): |computed - exact| <= rel |q| |m| + abs for one similarity of ``dim``-D vectors
    (of norms |q|, |m| <= 1 for the reduced types, which see descriptors scaled so), products in
    ``precision``, valid for every finite input. float32/float64: accumulation, and each of the
    ``dim`` products' underflow (an absolute error of half the smallest subnormal spacing: without
    it, products of subnormal size compare wrongly). Reduced: both inputs rounded (u each, and
    their subnormals an absolute error each), float32 accumulation (with its underflow), output
    rounded (u, and its subnormals). ``accumulation``: the accumulator's unit roundoff as a multiple
    of round-to-nearest's (a GPU's tensor cores need not round to nearest: 4 there)."""
    if precision in ("float32", "float64"):
        u = UNIT_ROUNDOFF[precision]
        rel = gamma(dim, u)
        return rel, dim * SUBNORMAL[precision] * (1 + rel) * (1 + u)
    u, g = UNIT_ROUNDOFF[precision], gamma(dim, accumulation * UNIT_ROUNDOFF["float32"])
    inputs = 2 * u + u * u
    accumulated = g * (1 + u) ** 2
    rel = inputs + accumulated + u * (1 + inputs + accumulated)
    tiny = SUBNORMAL[precision]
    # a subnormal input's error times the other vector's entries (sum of |entries| <= sqrt(dim)),
    # the accumulation's underflow, and the output's own subnormal rounding
    underflow = dim * SUBNORMAL["float32"] * (1 + g)
    return rel, tiny * (1 + u) * 2 * dim**0.5 * (1 + g) + dim * tiny * tiny + underflow * (1 + u) + tiny


def cpu_flags(path="/proc/cpuinfo"):
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def candidate_precisions(precision, device):
    """The precisions worth timing: float32 always; a reduced one on a GPU or where the CPU has units for it."""
    if precision != "auto":
        return [precision]
    if torch.device(device).type == "cuda":
        return ["float32", "bfloat16", "float16"]
    flags = cpu_flags()
    return ["float32"] + [p for p, names in CPU_FLAGS.items() if flags & set(names)]


def _norms(x):
    """Row norms as float64, each at least its exact value: float32 norms are within 128 x 2^-24
    of exact (relative), 2^-16 more covers them; rows whose float32 norm overflows (a damaged
    descriptor of huge values) or is so small that its squares may underflow (subnormal entries)
    are computed again in float64, where neither happens to float32 values."""
    norms = torch.linalg.vector_norm(x, dim=1).double()
    redo = ~torch.isfinite(norms) | (norms < TINY_NORM)
    if bool(redo.any()):
        norms[redo] = torch.linalg.vector_norm(x[redo].double(), dim=1)
    return norms * (1 + 2.0**-16)


class Descriptors:
    """Query and map descriptors: float32 on the host (for the exact decisions) and on the device,
    the reduced types (scaled to norms <= 1) on the device as needed; their norms."""

    def __init__(self, q_desc, m_desc, device):
        self.device = torch.device(device)
        self.host = {"q": np.asarray(q_desc, dtype=np.float32), "m": np.asarray(m_desc, dtype=np.float32)}
        self.q = {"float32": torch.as_tensor(self.host["q"]).to(self.device)}
        self.m = {"float32": torch.as_tensor(self.host["m"]).to(self.device)}
        self.q_norm = _norms(self.q["float32"])
        self.m_norm = _norms(self.m["float32"])
        self.scale = {"float32": (1.0, 1.0)}
        self.cache = {}

    def get(self, precision):
        if precision not in self.q:
            sq = 1.0 / max(float(self.q_norm.max()) if len(self.q_norm) else 1.0, 1e-30)
            sm = 1.0 / max(float(self.m_norm.max()) if len(self.m_norm) else 1.0, 1e-30)
            self.q[precision] = (self.q["float32"] * sq).to(DTYPES[precision])
            self.m[precision] = (self.m["float32"] * sm).to(DTYPES[precision])
            self.scale[precision] = (sq, sm)
        return self.q[precision], self.m[precision], self.scale[precision]

    def dots64(self, q_rows, m_rows):
        """Float64 dot products of query rows and map rows, pairwise (exact products, float64 sums),
        and the sums of the products' magnitudes (what their error bounds scale with)."""
        q, m = self.host["q"][q_rows].astype(np.float64), self.host["m"][m_rows].astype(np.float64)
        return np.einsum("ij,ij->i", q, m), np.einsum("ij,ij->i", np.abs(q), np.abs(m))

    def exact(self, q_row, m_row):
        """The exact dot product (a Fraction); equal descriptors are computed once."""
        qv, mv = self.host["q"][q_row], self.host["m"][m_row]
        key = (qv.tobytes(), mv.tobytes())
        if key not in self.cache:
            pairs = zip(qv.tolist(), mv.tolist())
            self.cache[key] = sum((Fraction(x) * Fraction(y) for x, y in pairs), Fraction(0))
        return self.cache[key]

    def exact64(self, q_rows, m_rows, size):
        """Whether ``dots64`` of each (query row, map row) is exact: every product is a multiple of
        2^L (L: the lowest set bit of the pair's products) and their absolute sum is below 2^(L+52),
        so that every partial sum, in any order, is representable (integer-valued descriptors,
        repeated values: the exact ties that would otherwise need Fractions). ``size``: dots64's
        sums of magnitudes (their own rounding is within the margin of 2^52 against 2^53)."""
        low = (lowest_bit(self.host["q"][q_rows]) + lowest_bit(self.host["m"][m_rows])).min(axis=1)
        return (size == 0) | (size < np.ldexp(1.0, np.minimum(low, 1000) + 52))


def lowest_bit(x):
    """The exponent of each float32's lowest set bit (x = odd integer × 2^e); large for zeros."""
    bits = np.ascontiguousarray(x, dtype=np.float32).view(np.int32) & 0x7FFFFFFF
    exponent, mantissa = bits >> 23, bits & 0x7FFFFF
    full = np.where(exponent > 0, mantissa | 0x800000, mantissa)
    trailing = np.log2((full & -full).clip(min=1)).astype(np.int64)  # a power of two: exact
    return np.where(full == 0, 1 << 20, np.maximum(exponent, 1).astype(np.int64) - 150 + trailing)


def exact_best(d, owners, q_rows, m_rows, n_owners, lowest):
    """For each owner, the entry (q_rows[k], m_rows[k]) of the exact maximum among its entries
    (exact ties: lowest ``lowest``); every owner has entries. From their float64 values and each
    one's own error bound (an outlying descriptor elsewhere does not widen it); where those cannot
    tell: the values themselves where they are exact (``Descriptors.exact64``), else Fractions."""
    values, size = d.dots64(q_rows, m_rows)
    bound = gamma(d.host["q"].shape[1], UNIT_ROUNDOFF["float64"]) * size * SLACK
    floor = np.full(n_owners, -np.inf)  # the exact maximum is at least this
    np.maximum.at(floor, owners, values - bound)
    near = values + bound >= floor[owners]
    count = np.bincount(owners[near], minlength=n_owners)
    pick = np.full(n_owners, -1, dtype=np.int64)
    single = np.flatnonzero(near & (count[owners] == 1))
    pick[owners[single]] = single
    tied = np.flatnonzero(near & (count[owners] > 1))
    if not len(tied):
        return pick
    exact = d.exact64(q_rows[tied], m_rows[tied], size[tied])
    all_exact = np.ones(n_owners, dtype=bool)
    np.logical_and.at(all_exact, owners[tied], exact)
    known = tied[all_exact[owners[tied]]]  # exact values: the largest, then the lowest index
    order = known[np.lexsort((lowest[known], -values[known], owners[known]))]
    first = order[np.r_[True, owners[order][1:] != owners[order][:-1]]] if len(order) else order
    pick[owners[first]] = first
    rest = tied[~all_exact[owners[tied]]]
    rest = rest[np.argsort(owners[rest], kind="stable")]
    cuts = np.flatnonzero(np.r_[True, owners[rest][1:] != owners[rest][:-1], True]) if len(rest) else [0]
    for a, b in zip(cuts[:-1], cuts[1:]):  # float64 cannot tell: exact arithmetic
        entries = rest[a:b]
        exact = [d.exact(q_rows[k], m_rows[k]) for k in entries]
        top = max(exact)
        pick[owners[entries[0]]] = min((lowest[k], k) for k, e in zip(entries, exact) if e == top)[1]
    return pick
