"""training.fetch_ast: the download helper's file handling, on snapshots the test makes (tests never download)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_configs import PAPER_SMALL, make_hf_snapshot

REPO = Path(__file__).resolve().parents[1]


def _small_paper_config(tmp_path) -> Path:
    """paper_gpu.json with the shrunk model of the config smoke test (its AST is the fake snapshot's size)."""
    cfg = json.loads((REPO / "training" / "configs" / "paper_gpu.json").read_text())
    for ov in PAPER_SMALL:
        key, value = ov.split("=", 1)
        cfg["model"][key.split(".", 1)[1]] = json.loads(value)
    path = tmp_path / "paper_small.json"
    path.write_text(json.dumps(cfg))
    return path


def test_fetch_checks_the_download_fits_the_model_and_says_how_to_train(tmp_path, monkeypatch, capsys):
    from training import fetch_ast

    calls = []

    def fake_download(repo_id, out, revision):
        calls.append((repo_id, Path(out), revision))
        make_hf_snapshot(Path(out))
        return Path(out)

    monkeypatch.setattr(fetch_ast, "hf_download", fake_download)
    config = _small_paper_config(tmp_path)
    assert fetch_ast.main(["--out", str(tmp_path / "ast"), "--config", str(config)]) == 0
    assert calls == [(fetch_ast.REPO_ID, tmp_path / "ast", None)]
    out = capsys.readouterr().out
    assert str(tmp_path / "ast" / "model.safetensors") in out and f"ast_weights={tmp_path / 'ast'}" in out


@pytest.mark.parametrize("sizes, needle", [({"num_hidden_layers": 3}, "num_hidden_layers is 3"),
                                           ({"num_mel_bins": 64}, "num_mel_bins is 64")])
def test_fetch_refuses_weights_of_another_model(tmp_path, monkeypatch, capsys, sizes, needle):
    from training import fetch_ast

    monkeypatch.setattr(fetch_ast, "hf_download", lambda repo_id, out, revision: (make_hf_snapshot(Path(out), **sizes), out)[1])
    assert fetch_ast.main(["--out", str(tmp_path / "ast"), "--config", str(_small_paper_config(tmp_path))]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config.json" in err and needle in err


def test_fetch_without_network_is_one_line(tmp_path, monkeypatch, capsys):
    """huggingface_hub's own error (offline here) becomes one line naming the model id, exit 2."""
    pytest.importorskip("huggingface_hub")
    from training import fetch_ast

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    rc = fetch_ast.main(["--out", str(tmp_path / "ast"), "--config", str(_small_paper_config(tmp_path)),
                         "--repo", "no-such-user/no-such-model"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "no-such-user/no-such-model" in err
