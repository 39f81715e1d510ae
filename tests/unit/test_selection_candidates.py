"""The study's closed-loop selection candidates: the top-k by validation metric, plus periodic checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dtcp_bench.errors import ConfigError
from dtcp_bench.study import get_profile, selection_candidates, train_config


def _run(tmp_path: Path, every: list[int], metrics: dict[int, float]) -> Path:
    ckpt = tmp_path / "checkpoints"
    (ckpt / "every").mkdir(parents=True)
    top = [
        {"epoch": 10, "val_loss": 0.646, "file": "epoch_010.pt"},
        {"epoch": 13, "val_loss": 0.658, "file": "epoch_013.pt"},
    ]
    names = [f"epoch_{e:03d}.pt" for e in every]
    (ckpt / "index.json").write_text(json.dumps({"top": top, "every": names}))
    lines = [json.dumps({"epoch": e, "val_metric": v}) for e, v in sorted(metrics.items())]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_without_periodic_candidates_only_the_top_k_are_driven(tmp_path: Path) -> None:
    run = _run(tmp_path, [3, 6], {3: 0.79, 6: 0.70, 10: 0.646, 13: 0.658})
    assert [c["file"] for c in selection_candidates(run)] == ["epoch_010.pt", "epoch_013.pt"]


def test_periodic_checkpoints_join_the_top_k_once_each(tmp_path: Path) -> None:
    # kept every 3 epochs (a learning curve), selection every 6: epoch 6 and 12 join; 3 and 9 are not
    # multiples; a periodic epoch already in the top-k (none here) would not be driven twice
    run = _run(tmp_path, [3, 6, 9, 12], {e: 1.0 - e / 100 for e in range(1, 14)})
    got = selection_candidates(run, every_epochs=6)
    assert [(c["epoch"], c["file"]) for c in got] == [
        (10, "epoch_010.pt"),
        (13, "epoch_013.pt"),
        (6, "every/epoch_006.pt"),
        (12, "every/epoch_012.pt"),
    ]
    assert got[2]["val_loss"] == pytest.approx(0.94)
    # a top-k epoch that is also periodic stays a top-k entry only
    run2 = _run(tmp_path / "b", [5, 10], {5: 0.9, 10: 0.646, 13: 0.658})
    assert [c["file"] for c in selection_candidates(run2, every_epochs=5)] == [
        "epoch_010.pt",
        "epoch_013.pt",
        "every/epoch_005.pt",
    ]


def test_a_periodic_checkpoint_without_its_metric_line_is_refused(tmp_path: Path) -> None:
    run = _run(tmp_path, [6], {10: 0.646, 13: 0.658})
    with pytest.raises(ConfigError, match="epoch 6"):
        selection_candidates(run, every_epochs=6)


def test_the_paper_profile_selects_among_periodic_checkpoints_too() -> None:
    paper = get_profile("paper")
    assert paper.select_every_epochs == 10 and paper.curve_every_epochs == 10
    assert get_profile("quick").select_every_epochs == 0


def test_every_run_keeps_the_periodic_checkpoints_selection_drives() -> None:
    profile = get_profile("smoke", {"select_every_epochs": 2, "curve_every_epochs": 3})
    runs = profile.runs()
    first, other = runs[0], runs[1]
    # the curve run keeps what both need (gcd), the others what selection needs
    assert train_config(profile, Path("."), *first).keep_every_epochs == 1
    assert train_config(profile, Path("."), *other).keep_every_epochs == 2
    assert train_config(get_profile("smoke"), Path("."), *other).keep_every_epochs == 0
    with pytest.raises(ConfigError, match="select_every_epochs"):
        get_profile("smoke", {"select_every_epochs": -1})
