"""Write this folder: a checkpoint of checkpoint format 1, a scene, and the predictions it gives on it.

NEVER RUN THIS AGAIN once the checkpoint format (``gamdtp.checkpoint_format.CHECKPOINT_FORMAT``), the network or
the feature pipeline has changed: the point of the folder is to keep the file an older gamdtp wrote, so that
``tests/test_checkpoint_format.py`` proves every later version still loads it and reproduces its predictions.
A new format gets a new folder (``checkpoint_format<N>/``) written by that version; this one stays.

What it does: it generates two Argoverse 2 training scenes and one validation scene (``tests/synthetic_av2.py``),
trains a tiny GAMDTP for two steps with ``gamdtp fit`` (``configs/av2.yaml`` + ``configs/cpu_tiny.yaml``,
``hidden_dim`` 8), keeps the run's ``last.ckpt`` as ``model.ckpt`` (300 kB once its optimiser state is removed)
and the validation scene as ``av2/val/``, and saves the predictions of the checkpoint loaded back
(``GAMDTPModule.load_from_checkpoint``) on that scene as ``expected.pt`` (plain tensors:
``tests/checkpoint_fixture.py``). The committed files were written by gamdtp 0.1.0.dev0 at commit f7a29b6, before
checkpoints recorded their format (so ``model.ckpt`` has no ``gamdtp_format`` key, like every checkpoint of that
time)::

    python tests/data/checkpoint_format1/make.py
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
REPOSITORY = HERE.parents[2]
SCENE_SEED = 11
OPTIMISER_STATE = ("optimizer_states", "lr_schedulers")
"""Removed from ``last.ckpt`` (two thirds of its 900 kB; only a resumed ``fit`` reads them)."""


def main() -> None:
    sys.path[:0] = [str(REPOSITORY), str(REPOSITORY / "tests")]
    from checkpoint_fixture import CHECKPOINT, EXPECTED, SCENES, predictions, scene_batch
    from synthetic_av2 import write_av2_scenario

    from gamdtp.cli import main as gamdtp
    from gamdtp.model import GAMDTPModule

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as work:
        root = Path(work) / "av2"
        for seed in (1, 2):
            write_av2_scenario(root / "train", seed=seed, num_other_agents=4, split="train")
        write_av2_scenario(root / "val", seed=SCENE_SEED, num_other_agents=4, split="val")
        configs = REPOSITORY / "configs"
        status = gamdtp(
            [
                "fit",
                *("--config", str(configs / "av2.yaml"), "--config", str(configs / "cpu_tiny.yaml")),
                *("--data.root", str(root), "--data.cache_dir", str(Path(work) / "cache")),
                *("--trainer.default_root_dir", str(Path(work) / "run"), "--trainer.max_epochs", "2"),
                *("--model.init_args.hidden_dim", "8", "--model.init_args.warmup_epochs", "1"),
            ]
        )
        if status != 0:
            raise SystemExit(f"gamdtp fit failed with status {status}")
        (last,) = (Path(work) / "run").glob("**/checkpoints/last.ckpt")
        shutil.rmtree(SCENES, ignore_errors=True)
        shutil.copytree(root / "val", SCENES / "val")
        checkpoint = torch.load(last, map_location="cpu", weights_only=True)
        for key in OPTIMISER_STATE:
            del checkpoint[key]
        torch.save(checkpoint, CHECKPOINT)
    module = GAMDTPModule.load_from_checkpoint(CHECKPOINT, map_location="cpu", weights_only=True)
    torch.save(predictions(module, scene_batch()), EXPECTED)
    sizes = ", ".join(
        f"{path.relative_to(HERE)} {path.stat().st_size // 1024} kB" for path in sorted(HERE.rglob("*.*"))
    )
    print(f"wrote {sizes}")


if __name__ == "__main__":
    main()
