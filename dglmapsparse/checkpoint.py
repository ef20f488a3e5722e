"""Training checkpoints: the document ``train`` saves after every epoch (weights, optimizer state,
metrics, the training config, the seed), saved atomically, and read back as a model ready to score
(``model_from_checkpoint``, what ``score`` reads). A file that is not a checkpoint, or whose
weights do not fit its config, is an InputError naming it.

May import: config, io_utils, model.
"""

from dataclasses import asdict
from pathlib import Path

import torch

from .config import override
from .io_utils import InputError, atomic_file
from .model import MapSparsifier, ModelConfig

CHECKPOINT_FORMAT = "dglmapsparse-checkpoint/1"


def checkpoint_doc(model, opt, epoch, metrics, conf, seed, in_width, best):
    return dict(
        format=CHECKPOINT_FORMAT, epoch=epoch, seed=seed, in_width=in_width, config=asdict(conf),
        model=model.state_dict(), optimizer=opt.state_dict(), metrics=metrics, best=best,
    )  # fmt: skip


def save_checkpoint(doc, path):
    with atomic_file(path) as tmp:
        torch.save(doc, tmp)


def load_checkpoint(path):
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint")
    try:
        doc = torch.load(path, map_location="cpu")
    except Exception as e:  # torch raises many types for a file that is not its own
        raise InputError(path, f"not a checkpoint ({type(e).__name__})") from e
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "not a dglmapsparse checkpoint")
    return doc


def model_from_checkpoint(path):
    doc = load_checkpoint(path)
    try:
        conf = override(ModelConfig(), doc["config"]["model"], path)
        model = MapSparsifier(int(doc["in_width"]), conf)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"a checkpoint without a usable model config ({type(e).__name__}: {e})") from e
    try:
        model.load_state_dict(doc["model"])
    except (KeyError, RuntimeError) as e:  # weights of another architecture or width than its config says
        first = str(e).strip().splitlines()[-1].strip()[:160]
        raise InputError(path, f"its weights do not fit its model config ({first})") from e
    return model.eval(), doc
