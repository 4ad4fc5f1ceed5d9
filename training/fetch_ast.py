"""Download the pretrained AudioSet AST (the paper's frequency stream) for training:
``python -m training.fetch_ast --out DIR [--config training/configs/paper_gpu.json]``.

For users who are online, with ``huggingface_hub`` installed (``pip install huggingface_hub``). It fetches
``model.safetensors`` and ``config.json`` of the MIT AudioSet AST into DIR (a snapshot folder in the Hugging Face
layout), checks that they load into the AST of the config's model, and prints the ``ast_weights=DIR`` override to
train with. Nothing else in the project downloads: training and generation read local files only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gesture_core.errors import ConfigError, GestureError

REPO_ID = "MIT/ast-finetuned-audioset-10-10-0.4593"
FILES = ["model.safetensors", "config.json"]
DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "paper_gpu.json"


def hf_download(repo_id: str, out: Path, revision: str | None) -> Path:
    """snapshot_download of the two files into out; the folder it wrote."""
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise ConfigError("python -m training.fetch_ast needs huggingface_hub: pip install huggingface_hub") from None
    try:
        return Path(snapshot_download(repo_id, revision=revision, local_dir=str(out), allow_patterns=FILES))
    except Exception as e:  # offline, unknown id, interrupted: one line, not a traceback
        why = " ".join(str(e).split())
        raise ConfigError(f"cannot download {repo_id} into {out}: {type(e).__name__}: {why}") from None


def fetch(out, config=DEFAULT_CONFIG, repo_id: str = REPO_ID, revision: str | None = None, download=None) -> str:
    """Download into out and check the weights load into the AST of the training config's model; returns the
    weights file. ``download(repo_id, out, revision) -> folder`` is replaceable (tests hand a local one)."""
    from gesture_core.models.ast import load_pretrained_ast
    from gesture_core.models.audio_encoder import ast_for
    from training.train import build_model_config, load_config

    mcfg = build_model_config(load_config(config))
    if not mcfg.ast_pretrained:
        raise ConfigError(f"{config}: its model has its own small AST (model.ast_pretrained is false): nothing to fetch")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folder = (download or hf_download)(repo_id, out, revision)
    return load_pretrained_ast(ast_for(mcfg), folder)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.fetch_ast", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder to download into (a Hugging Face snapshot folder)")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="training config whose model the weights must fit")
    ap.add_argument("--repo", default=REPO_ID, help=f"Hugging Face model id (default {REPO_ID})")
    ap.add_argument("--revision", default=None, help="a branch, tag or commit of it")
    args = ap.parse_args(argv)
    try:
        file = fetch(args.out, args.config, args.repo, args.revision)
    except GestureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{file}: loads into the AST of {args.config}'s model")
    print(f"train with: python -m training.train --config {args.config} ast_weights={Path(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
