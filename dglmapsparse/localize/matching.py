"""The fast localizer's 2D-3D correspondences: mutual nearest neighbours of the query and map
keypoints over every retrieved image pair (batched torch products), deduplicated as
kapture-localization's default strategy does (``first_unique``).

May import: localize.inputs.
"""

from dataclasses import dataclass

import numpy as np

from .inputs import LocalizeConfig, MapIndex, Queries, _read_map_features, _read_query_features


def _stack(counts):
    start = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start


def mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m, max_scores):
    """Mutual nearest neighbours (dot product) for every (query, map image) pair, batched.

    Returns (pair index, query keypoint, map row) of every mutual match. Pairs are sorted by size
    so that each padded batch wastes little; a batch holds at most ``max_scores`` similarities, and
    at most as many gathered descriptor entries: with the few keypoints per image of a sparse map,
    the query descriptors gathered for a batch outgrow its similarities (2.4 GB for a paper-size
    slice sparsified to 2 %, when only similarities were bounded).
    """
    import torch

    dim = q_desc.shape[1]
    q_desc, m_desc = torch.from_numpy(q_desc), torch.from_numpy(m_desc)
    nq, nm = q_start[pair_q + 1] - q_start[pair_q], m_start[pair_m + 1] - m_start[pair_m]
    order = np.lexsort((nq, nm))
    out = []
    lo = 0
    while lo < len(order):
        hi, max_q = lo + 1, nq[order[lo]]
        while hi < len(order):
            lq, lm = max(max_q, nq[order[hi]]), nm[order[hi]]
            if (hi + 1 - lo) * max(lq * lm, (lq + lm) * dim) > max_scores:
                break
            max_q = lq
            hi += 1
        batch = order[lo:hi]
        lq, lm = int(nq[batch].max()), int(nm[batch].max())
        iq, im = torch.arange(lq), torch.arange(lm)
        valid_q = iq[None] < torch.from_numpy(nq[batch])[:, None]
        valid_m = im[None] < torch.from_numpy(nm[batch])[:, None]
        rows_q = torch.from_numpy(q_start[pair_q[batch]])[:, None] + iq[None]
        rows_m = torch.from_numpy(m_start[pair_m[batch]])[:, None] + im[None]
        dq = q_desc[torch.where(valid_q, rows_q, 0)]
        dm = m_desc[torch.where(valid_m, rows_m, 0)]
        sim = torch.bmm(dq, dm.transpose(1, 2))
        sim.masked_fill_(~valid_m[:, None, :], -torch.inf)
        sim.masked_fill_(~valid_q[:, :, None], -torch.inf)
        nn_qm = sim.max(dim=2)[1]
        nn_mq = sim.max(dim=1)[1]
        mutual = valid_q & (torch.gather(nn_mq, 1, nn_qm) == iq[None])
        b, k = torch.nonzero(mutual, as_tuple=True)
        out.append(np.stack([batch[b.numpy()], k.numpy(), rows_m[b, nn_qm[b, k]].numpy()], axis=1))
        lo = hi
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def first_unique(*keys):
    """Mask of the items kept by a greedy pass that accepts an item unless an accepted earlier item
    shares one of its keys (kapture-localization's ``ignore`` strategy), without a Python loop:
    an item first among the remaining ones for every key is accepted; items sharing a key with it
    are rejected; repeat."""
    n = len(keys[0])
    accepted = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        first = np.ones(len(idx), dtype=bool)
        for key in keys:
            _, pos = np.unique(key[idx], return_index=True)
            is_first = np.zeros(len(idx), dtype=bool)
            is_first[pos] = True
            first &= is_first
        accepted[idx[first]] = True
        alive[idx[first]] = False
        for key in keys:
            alive &= ~np.isin(key, key[idx[first]])
    return accepted


@dataclass
class Correspondences:
    """The fast localizer's deduplicated 2D-3D correspondences, sorted by query: query ``i``'s are
    rows ``bounds[i]:bounds[i + 1]`` (its keypoint index ``keypoint`` into ``xy[i]``, map point
    ``point``)."""

    query: np.ndarray
    keypoint: np.ndarray
    point: np.ndarray
    bounds: np.ndarray
    xy: list  # per query, its keypoints' pixel coordinates


def correspondences(m: MapIndex, q: Queries, pairs, conf: LocalizeConfig) -> Correspondences:
    map_index = {n: i for i, n in enumerate(m.names)}
    pair_q, pair_m, rank = [], [], []
    for qi, name in enumerate(q.names):
        for r, other in enumerate(pairs.get(name, [])):
            pair_q.append(qi), pair_m.append(map_index[other]), rank.append(r)
    pair_q, pair_m, rank = (np.asarray(a, dtype=np.int64) for a in (pair_q, pair_m, rank))
    # only the map images some query is paired with are read; pair_m becomes an index into them
    paired, pair_m_local = np.unique(pair_m, return_inverse=True)
    m_desc, m_point = _read_map_features(m, paired)
    m_start = _stack([len(d) for d in m_desc])
    q_xy, q_desc = _read_query_features(q)
    q_start = _stack([len(d) for d in q_desc])
    has_data = (m_start[pair_m_local + 1] > m_start[pair_m_local]) & (q_start[pair_q + 1] > q_start[pair_q])
    pair_q, pair_m, pair_m_local, rank = pair_q[has_data], pair_m[has_data], pair_m_local[has_data], rank[has_data]

    # rebinding drops the per-image arrays while matching runs: a paper-size slice's 700 query
    # images hold 1.3 GB of descriptors, which would otherwise be held twice
    q_desc, m_desc = np.concatenate(q_desc), np.concatenate(m_desc)
    matches = mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m_local, conf.max_scores)
    pair, kp, row = matches[:, 0], matches[:, 1], matches[:, 2]
    point = np.concatenate(m_point)[row]
    seen = point >= 0  # a match to a keypoint observing no point gives no 2D-3D correspondence
    pair, kp, row, point = pair[seen], kp[seen], row[seen], point[seen]
    query = pair_q[pair]
    # kapture lists a pair's matches by keypoint of the image whose name sorts first
    map_first = np.array([m.names[j] < q.names[i] for i, j in zip(pair_q, pair_m)], dtype=bool)
    within = np.where(map_first[pair], row - m_start[pair_m_local[pair]], kp)
    order = np.lexsort((within, rank[pair], query))
    query, kp, point = query[order], kp[order], point[order]
    base = np.int64(max(len(m.points_xyz), int(q_start[-1])) + 1)
    keep = first_unique(query * base + kp, query * base + point)
    query, kp, point = query[keep], kp[keep], point[keep]
    bounds = np.searchsorted(query, np.arange(len(q.names) + 1))
    return Correspondences(query, kp, point, bounds, q_xy)
