"""The ``dglmapsparse`` command: one subcommand per pipeline stage.

May import: io_utils.
"""

import argparse
import logging
import signal
import sys

from .io_utils import InputError, Terminated, sigterm_as_interrupt

# name -> (module, help); modules expose add_arguments(parser) and run(args)
COMMANDS = {
    "synth": ("synth", "write the synthetic long-term street benchmark as kapture"),
    "plot-world": ("plot_world", "bird's-eye figure of a synthetic slice (classes, sessions)"),
    "inspect": ("kapture_io", "summarize a kapture map (and localized queries) as the graph builder reads it"),
    "triangulate": ("triangulate", "build a kapture map with kapture-localization's mapping pipeline (COLMAP)"),
    "localize-reference": ("localize_reference", "localize queries with kapture-localization's COLMAP pipeline"),
    "pairs": ("pairs", "query-map image pairs from global features (kapture-localization's retrieval)"),
    "sparsify": ("sparsify", "write a kapture map holding only the selected points and their keypoints"),
    "localize": ("localize", "localize queries on a kapture map (fast in-process, or kapture-localization)"),
    "evaluate": ("evaluate", "localize queries on a map and write recall vs map size (results.json)"),
    "select": ("select_points", "choose the points to keep: random, ilp-map, ilp-query (K-Cover ILP) or gnn (scores)"),
    "label": ("labels", "ground-truth labels L_gt: K-Cover ILP on the training queries' visibility"),
    "graph": ("graph", "build the point/keypoint/image heterograph of a kapture map"),
    "sample": ("sampler", "print the four-hop subgraph of one map image"),
    "train": ("train", "train the GNN on graphs with labels (L_BCE + L_KC), validating each epoch"),
    "score": ("score", "score every point of a map graph with a trained GNN"),
}


def description(doc):
    """A module docstring for --help, without its 'May import:' paragraph (docs/architecture.md)."""
    return "\n\n".join(p for p in doc.strip().split("\n\n") if not p.startswith("May import:"))


def build_parser():
    parser = argparse.ArgumentParser(prog="dglmapsparse", description=description(__doc__))
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    import importlib

    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(f".{module}", __package__)
        p = sub.add_parser(name, help=help_text, description=description(mod.__doc__ or help_text))
        mod.add_arguments(p)
        p.set_defaults(run=getattr(mod, "run"))
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    with sigterm_as_interrupt():
        return _run(args)


def _run(args):
    try:
        args.run(args)
    except InputError as e:
        print(f"dglmapsparse {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"dglmapsparse {args.command}: failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        name = "SIGTERM" if isinstance(e, Terminated) else "SIGINT"
        kept = ("the finished epochs' checkpoints are kept: rerun with --resume" if args.command == "train"
                else "no partial output was kept")  # fmt: skip
        print(f"dglmapsparse {args.command}: interrupted by {name}; {kept}", file=sys.stderr)
        return 128 + (signal.SIGTERM if isinstance(e, Terminated) else signal.SIGINT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
