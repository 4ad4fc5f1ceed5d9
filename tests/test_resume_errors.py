"""--resume from a damaged run folder: one line on stderr naming the file, exit code 2, never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_prepare import make_fake_dataset

TINY = Path(__file__).resolve().parents[1] / "training" / "configs" / "tiny_test.json"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """(prepared corpus, a finished 3-step run with one checkpoint)."""
    from training.prepare_zeggs import prepare
    from training.train import load_config, train

    src = make_fake_dataset(tmp_path_factory.mktemp("zeggs_src_re"))
    prepared = tmp_path_factory.mktemp("prep_re") / "prepared"
    prepare(src, prepared, log=lambda *a: None)
    out = tmp_path_factory.mktemp("run_re") / "run"
    train(load_config(TINY, [f"data={json.dumps(str(prepared))}", f"out={json.dumps(str(out))}", "steps=3"]))
    assert json.loads((out / "latest.json").read_text())["prefix"] == "ckpt_0000003"
    return prepared, out


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


DAMAGE = {
    "latest_truncated": ("latest.json", _truncate, "cannot read the newest checkpoint's name"),
    "latest_not_object": ("latest.json", lambda p: p.write_text("[1, 2]"), "cannot read the newest checkpoint's name"),
    "latest_missing_prefix": ("latest.json", lambda p: p.write_text('{"prefix": "ckpt_0000099", "step": 99}'),
                              "ckpt_0000099.train.json is not in the run folder"),
    "latest_prefix_outside": ("latest.json", lambda p: p.write_text('{"prefix": "../elsewhere"}'),
                              "must name a checkpoint in the run folder"),
    "state_json_truncated": ("ckpt_0000003.train.json", _truncate, "cannot read training state"),
    "state_tensors_truncated": ("ckpt_0000003.train.safetensors", _truncate, "cannot read training state"),
    "state_json_keys_missing": ("ckpt_0000003.train.json", lambda p: p.write_text('{"step": 3}'),
                                "does not fit this run's model and config"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_resume_from_damaged_run_is_one_line(run_dir, tmp_path, case, capsys):
    from training.train import main

    prepared, good = run_dir
    out = tmp_path / "run"
    shutil.copytree(good, out)
    name, damage, words = DAMAGE[case]
    damage(out / name)
    capsys.readouterr()
    rc = main(["--config", str(TINY), "--resume", f"data={json.dumps(str(prepared))}", f"out={json.dumps(str(out))}"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert words in lines[0], lines[0]
    named = "ckpt_0000003.train" if name.startswith("ckpt") else "latest.json"
    assert str(out / named) in lines[0], lines[0]
