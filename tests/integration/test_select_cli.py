"""`dtcp-bench select`: closed-loop selection of a training run made outside a study (`make train`)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from conftest import tiny_student_checkpoint
from typer.testing import CliRunner

from dtcp_bench.cli import app
from dtcp_bench.study import SelectionSetup, choose_checkpoint


def _run_folder(root: Path) -> Path:
    """A training run with two top-k checkpoints and one periodic one (random narrow students)."""
    ckpt = root / "checkpoints"
    (ckpt / "every").mkdir(parents=True)
    tiny_student_checkpoint(ckpt / "epoch_002.pt", seed=2, model="tcp")
    tiny_student_checkpoint(ckpt / "epoch_003.pt", seed=3, model="tcp")
    tiny_student_checkpoint(ckpt / "every" / "epoch_001.pt", seed=1, model="tcp")
    top = [
        {"epoch": 3, "val_loss": 0.5, "file": "epoch_003.pt"},
        {"epoch": 2, "val_loss": 0.6, "file": "epoch_002.pt"},
    ]
    (ckpt / "index.json").write_text(json.dumps({"top": top, "every": ["epoch_001.pt"]}))
    metrics = [{"epoch": e, "val_metric": v} for e, v in ((1, 0.9), (2, 0.6), (3, 0.5))]
    (root / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    return root


def test_the_rule_prefers_ds_then_validation_loss_then_the_earlier_epoch(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run")
    setup = SelectionSetup(suite="smoke")

    def cand(epoch: int, file: str, ds: float, val: float) -> dict[str, object]:
        return {"epoch": epoch, "file": file, "global_ds": ds, "val_loss": val, "results": "x"}

    a = cand(3, "epoch_003.pt", 40.0, 0.5)
    b = cand(2, "epoch_002.pt", 55.0, 0.6)
    c = cand(1, "every/epoch_001.pt", 55.0, 0.6)
    assert choose_checkpoint(run, [a, b], setup)["selected"] == "epoch_002.pt"  # higher DS
    assert choose_checkpoint(run, [a, {**b, "global_ds": 40.0}], setup)["selected"] == "epoch_003.pt"  # val
    chosen = choose_checkpoint(run, [b, c], setup)  # same DS and val: the earlier epoch
    assert chosen["selected"] == "every/epoch_001.pt" and chosen["epoch"] == 1
    sha = hashlib.sha256((run / "checkpoints" / "every" / "epoch_001.pt").read_bytes()).hexdigest()
    assert hashlib.sha256((run / "selected.pt").read_bytes()).hexdigest() == sha == chosen["sha256"]
    on_disk = json.loads((run / "selection.json").read_text())
    assert [x["epoch"] for x in on_disk["candidates"]] == [1, 2]  # listed by epoch


@pytest.mark.slow
def test_select_drives_every_candidate_and_keeps_the_best(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run")
    args = ["select", str(run), "--suite", "smoke", "--max-routes", "1", "--every-epochs", "1"]
    result = CliRunner().invoke(app, [*args, "--workers", "1", "--no-progress", "--creep-after", "8"])
    assert result.exit_code == 0, result.output
    selection = json.loads((run / "selection.json").read_text())
    assert [c["epoch"] for c in selection["candidates"]] == [1, 2, 3]
    for cand in selection["candidates"]:  # each candidate's DS is its own results folder's global DS
        summary = json.loads((Path(cand["results"]) / "summary.json").read_text())
        assert cand["global_ds"] == summary["_checkpoint"]["global_record"]["scores"]["score_composed"]
    best = sorted(selection["candidates"], key=lambda c: (-c["global_ds"], c["val_loss"], c["epoch"]))[0]
    assert selection["selected"] == best["file"] and selection["controller"] == {"creep_after": 8.0}
    spec = (run / "selected.toml").read_text()
    assert 'checkpoint = "selected.pt"' in spec and "creep_after = 8.0" in spec
    assert f"selected {best['file']}" in result.output
    # re-running resumes: every candidate's route runs are found finished and the choice is the same
    again = CliRunner().invoke(app, [*args, "--workers", "1", "--no-progress", "--creep-after", "8"])
    assert again.exit_code == 0 and json.loads((run / "selection.json").read_text()) == selection


def test_a_folder_without_a_checkpoint_index_is_refused(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(app, ["select", str(tmp_path / "empty"), "--no-progress"])
    assert result.exit_code == 2
    assert "checkpoints/index.json" in result.output and "Traceback" not in result.output
