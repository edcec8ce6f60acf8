"""The `vinn` command."""
from __future__ import annotations

import argparse
import json
import sys
import time


def _preprocess(a: argparse.Namespace) -> None:
    from model.dataset import format_summary, preprocess
    from model.config import FeatureConfig

    t = time.time()
    data = preprocess(a.data_dir, FeatureConfig(), workers=a.workers)
    data.save(a.output)
    print(format_summary(data.meta))
    print(f"wrote {a.output} in {time.time() - t:.1f} s")


def _train(a: argparse.Namespace) -> None:
    from model.config import load_model_config
    from model.dataset import Dataset
    from model.train import train

    cfg = load_model_config(a.config)
    if a.epochs:
        cfg.train.epochs = a.epochs
    if a.name:
        cfg.name = a.name
    if a.threads:
        cfg.train.threads = a.threads
    train(cfg, Dataset.load(a.data), a.out, resume=a.resume, max_epochs=a.stop_after)


def _fit_report(a: argparse.Namespace) -> None:
    from model.checkpoint import load_checkpoint
    from model.fit_report import fit_report, format_report, model_dataset

    model = load_checkpoint(a.model)
    data = model_dataset(model, a.data, progress=not a.json)
    clips = None
    if a.split != "all":
        val = set(model.meta.get("split", {}).get("val_clips", []))
        clips = val if a.split == "val" else set(data.meta["clips"]) - val
    r = fit_report(model, data, clips)
    print(json.dumps(r) if a.json else format_report(r))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vinn", description="VINN locomotion synthesis")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("preprocess", help="BVH folder -> training pairs (.npz)")
    s.add_argument("data_dir")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--workers", type=int, default=2)
    s.set_defaults(func=_preprocess)

    s = sub.add_parser("train", help="train a network from preprocessed pairs")
    s.add_argument("--config", required=True, help="TOML file (see model/configs/)")
    s.add_argument("--data", required=True, help="features .npz from `vinn preprocess`")
    s.add_argument("--out", required=True, help="checkpoint folder")
    s.add_argument("--resume", action="store_true", help="continue from the last epoch in --out")
    s.add_argument("--epochs", type=int, help="override the config's epoch count")
    s.add_argument("--stop-after", type=int, help="stop after this epoch (resume later)")
    s.add_argument("--name", help="override the model name")
    s.add_argument("--threads", type=int, default=0)
    s.set_defaults(func=_train)

    s = sub.add_parser("fit-report", help="one-step prediction error on BVH clips")
    s.add_argument("--model", default="vinn-var1n2n3", help="shipped name or checkpoint folder")
    s.add_argument("--data", required=True, help="folder of BVH files")
    s.add_argument("--split", choices=("all", "train", "val"), default="all",
                   help="only the model's validation (or training) clips found in --data")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_fit_report)
    return p


def main(argv: list[str] | None = None) -> None:
    a = parser().parse_args(argv)
    try:
        a.func(a)
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"vinn {a.command}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
