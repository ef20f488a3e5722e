"""Per-image four-hop subgraphs, and the full-graph equivalent for scoring a whole map.

Seeded at one image, DGL samples from the output backwards, so the blocks come out as
(input -> output):

    blocks[0]  keypoints of kNN points -> kNN points   (visibility: g1 aggregates descriptors)
    blocks[1]  kNN points -> points of the image        (knn + self-loops: g2)
    blocks[2]  points of the image -> its keypoints     (rev_visibility)
    blocks[3]  its keypoints -> the image               (rev_containing)

The GNN runs g1 on blocks[0] and g2 on blocks[1]; blocks[1]'s destination points are exactly
the points that image observes, i.e. the ones that get a score. Only map-side edge types
exist in the graph, so nothing of the query set can be sampled.

May import: graph, io_utils, schema.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional

from .schema import KNN, REV_CONTAINING, REV_VISIBILITY, VISIBILITY

HOPS = (VISIBILITY, KNN, REV_VISIBILITY, REV_CONTAINING)  # input layer first, as DGL wants
# the last three: what remains to sample when g1's sums over keypoints are taken once per map
POINT_HOPS = HOPS[1:]


@dataclass
class SamplerConfig:
    # -1 = full neighbourhood. Fan-outs per hop, named by the edge type walked.
    fanouts: Dict[str, int] = field(default_factory=lambda: {et[1]: -1 for et in HOPS})


def sample_blocks(sampler, g, seeds, seed=0):
    """``sampler.sample(g, seeds)``'s blocks, the same on every call with the same ``seed``.

    Even taking every neighbour, DGL's sampler lists edges in an order drawn from per-thread
    RNGs, and that order changes float sums downstream; seeded and on one thread, the blocks (and
    a training run, resumed or not, and its scores) are bit-exact."""
    import dgl

    threads = dgl.utils.get_num_threads()
    dgl.utils.set_num_threads(1)
    try:
        dgl.seed(seed)
        return sampler.sample(g, seeds)[2]
    finally:
        dgl.utils.set_num_threads(threads)


def image_sampler(g, conf: Optional[SamplerConfig] = None, hops=HOPS):
    """A MultiLayerNeighborSampler that walks only the hop's edge type at each layer (``hops``:
    ``HOPS``, or ``POINT_HOPS``, whose first block is the kNN block)."""
    import dgl

    conf = conf or SamplerConfig()
    layers = []
    for hop in hops:
        # Every canonical type needs an entry; 0 switches the others off for this hop.
        layer = {et: 0 for et in g.canonical_etypes}
        layer[hop] = conf.fanouts.get(hop[1], -1)
        layers.append(layer)
    return dgl.dataloading.MultiLayerNeighborSampler(layers)


@dataclass
class ImageSubgraph:
    image: int
    blocks: List  # four DGL blocks, see the module docstring

    def _nid(self, block, side, ntype):
        import dgl

        data = block.srcnodes[ntype].data if side == "src" else block.dstnodes[ntype].data
        return data[dgl.NID]

    @property
    def points(self):
        """Global ids of the points this image observes (the scored points)."""
        return self._nid(self.blocks[1], "dst", "point")

    @property
    def knn_points(self):
        """Points and their kNN neighbours (g2's inputs; the points come first)."""
        return self._nid(self.blocks[1], "src", "point")

    @property
    def keypoints(self):
        """Keypoint nodes feeding g1: every keypoint of every kNN-neighbourhood point."""
        return self._nid(self.blocks[0], "src", "keypoint")


def sample_image(g, image: int, sampler=None) -> ImageSubgraph:
    import torch

    blocks = sample_blocks(sampler or image_sampler(g), g, {"image": torch.tensor([image], dtype=g.idtype)})
    return ImageSubgraph(image, blocks)


def image_loader(g, images, sampler=None, shuffle=True, batch_size=1, **kwargs):
    """DataLoader over image seeds, for training: yields (input_nodes, output_nodes, blocks)."""
    import dgl
    import torch

    sampler = sampler or image_sampler(g)
    return dgl.dataloading.DataLoader(
        g,
        {"image": torch.as_tensor(images, dtype=g.idtype)},
        sampler,
        batch_size=batch_size,
        shuffle=shuffle,
        drop_last=False,
        **kwargs,
    )


def full_blocks(g):
    """Two blocks over the whole map, of the same types as ``ImageSubgraph.blocks[:2]``: g1
    over all visibility edges into every point, then g2 over all kNN edges. Scores every point
    at once with the same model code."""
    import dgl
    import torch

    layers = [{et: (-1 if et == hop else 0) for et in g.canonical_etypes} for hop in HOPS[:2]]
    sampler = dgl.dataloading.MultiLayerNeighborSampler(layers)
    return sample_blocks(sampler, g, {"point": torch.arange(g.num_nodes("point"), dtype=g.idtype)})


def add_arguments(parser):
    parser.add_argument("--graph", required=True, help="graph folder written by `dglmapsparse graph`")
    parser.add_argument("--image", required=True, help="map image name or index")
    for et in HOPS:
        parser.add_argument(
            f"--fanout-{et[1].replace('_', '-')}",
            type=int,
            default=-1,
            dest=f"fanout_{et[1]}",
            help=f"neighbours sampled along {et[1]} ({et[0]}->{et[2]}); -1 = all",
        )


def run(args):
    from .graph import load_graph
    from .io_utils import InputError

    g, meta = load_graph(args.graph)
    names = meta["image_names"]
    if args.image in names:
        image = names.index(args.image)
    elif args.image.isdigit() and int(args.image) < len(names):
        image = int(args.image)
    else:
        raise InputError(args.graph, f"no map image {args.image!r}")
    conf = SamplerConfig({et[1]: getattr(args, f"fanout_{et[1]}") for et in HOPS})
    sub = sample_image(g, image, image_sampler(g, conf))
    print(
        f"image {image} ({names[image]}): {len(sub.points)} observed points, "
        f"{len(sub.knn_points)} points with kNN neighbours, {len(sub.keypoints)} keypoints feeding g1"
    )
    for i, block in enumerate(sub.blocks):
        edges = {et[1]: block.num_edges(et) for et in block.canonical_etypes if block.num_edges(et)}
        src = {nt: block.num_src_nodes(nt) for nt in block.srctypes if block.num_src_nodes(nt)}
        dst = {nt: block.num_dst_nodes(nt) for nt in block.dsttypes if block.num_dst_nodes(nt)}
        print(f"  block {i}: {src} -> {dst} along {edges}")


__all__ = [
    "HOPS",
    "ImageSubgraph",
    "POINT_HOPS",
    "SamplerConfig",
    "full_blocks",
    "image_loader",
    "image_sampler",
    "sample_blocks",
    "sample_image",
]
