"""Ship a qualified Roach expert into ``agents/``: checkpoint, agent spec and a JSON of how it was made.

Run: ``python tools/ship_roach.py RUN_DIR --lav RESULTS_DIR [--checkpoint CKPT] [--heldout RESULTS_DIR]
[--out agents] [--max-mb 10]``.

``RUN_DIR`` is a ``dtcp-bench expert train`` folder whose ``roach_expert.zip`` (or ``--checkpoint``, one of
its ``checkpoints/ckpt_<steps>.zip``) has passed ``dtcp-bench expert qualify`` (its verdict
``<checkpoint>.qualification.json`` says ready); ``--heldout`` is an evaluation on the held-out gate's
suite, recorded beside the others when the verdict has none;
``RESULTS_DIR`` is an evaluation of it on ``lav`` (``dtcp-bench evaluate --agent RUN_DIR/roach_expert.toml
--suite lav --seeds 0 --out ...``). Writes

* ``agents/roach.zip``: the checkpoint without its optimizer state (``policy.optimizer.pth``: PPO's Adam
  moments, twice the weights' size, which an agent never reads), every other member byte for byte
  (refused above ``--max-mb``);
* ``agents/roach.toml``: its agent spec;
* ``agents/roach.json``: the training config (env, PPO, BC/DAgger), env steps, seeds, the warm start's
  statistics, the last stage's wall time (from its TensorBoard events), scores on ``train``, ``lav`` and
  the held-out gate (DS, RC, IP and per-km infractions), package versions, git SHA and the checkpoint's
  SHA-256;
* ``agents/roach.zip.qualification.json``: the qualification verdict, beside the checkpoint it judges.

Nothing is written unless every check passes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

from dtcp_bench.evaluate.expert_curve import read_training_scalars
from dtcp_bench.evaluate.qualify import QUALIFICATION_SUFFIX, global_driving_score
from dtcp_bench.experts.roach.agent import load_policy
from dtcp_bench.experts.roach.train import FINAL_NAME, write_agent_spec

NAME = "roach"
REPO = Path(__file__).resolve().parents[1]
OPTIMIZER_MEMBER = "policy.optimizer.pth"  # SB3's optimizer state in a saved model's zip
DESCRIPTION = "Roach-style expert (BEV, Beta policy) cloned with DAgger{ppo}; see roach.json."


def wall_seconds(tb_dir: Path) -> float | None:
    """Seconds between the first and the last TensorBoard event of a run's PPO logs (None: no logs)."""
    times = read_training_scalars(tb_dir)["wall_time"]
    return round(float(times.max() - times.min()), 1) if len(times) else None


def scores(results: Path) -> dict[str, Any]:
    """DS, RC, IP and the per-km infraction table of one evaluation's ``summary.json``."""
    summary = json.loads((results / "summary.json").read_text())
    record = summary["_checkpoint"]["global_record"]["scores"]
    return {
        "suite": summary["suite"]["name"],
        "suite_hash": summary["suite"]["hash"],
        "seeds": summary["seeds"],
        "routes": summary["suite"]["n_routes"],
        "driving_score": global_driving_score(summary),
        "route_completion": float(record["score_route"]),
        "infraction_penalty": float(record["score_penalty"]),
        "table": dict(zip(summary["labels"], summary["values"], strict=True)),
        "per_km_variant": summary["values_variant"],
        "results_dir": repo_relative(str(results)),
    }


def repo_relative(path: str | None) -> str | None:
    """``path`` relative to the repository when it lies inside it (runs/..., agents/...), else unchanged:
    the JSON ships with the repository, where this machine's absolute paths mean nothing."""
    if path is None or not Path(path).is_absolute():
        return path
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return path


def lineage(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The training stages behind a checkpoint, first to last, from its roach_meta's chain of parents."""
    stages = []
    node: dict[str, Any] | None = meta
    while node is not None:
        config, bc = node["config"], node["config"].get("bc") or {}
        stages.append(
            {
                "out": repo_relative(config["out"]),
                "seed": config["seed"],
                "init_policy": repo_relative(config.get("init_policy")),
                "bc_steps": bc.get("steps", 0),
                "dagger_rounds": bc.get("dagger_rounds", 0),
                "dagger_steps": bc.get("dagger_steps", 0),
                "ppo_steps": int(node.get("num_timesteps", 0)),
                "bc": bc,
                "warm_start": node.get("bc"),
            }
        )
        node = node.get("parent")
    return stages[::-1]


def copy_without_optimizer(src: Path, dst: Path) -> None:
    """``src`` (an SB3 zip) as ``dst`` without the optimizer state; the agent loads the policy alone."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            if item.filename != OPTIMIZER_MEMBER:
                zout.writestr(item, zin.read(item.filename))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="expert training folder (holds roach_expert.zip)")
    parser.add_argument("--lav", type=Path, required=True, help="evaluation results folder on lav")
    parser.add_argument("--checkpoint", type=Path, help="a checkpoint of RUN (default RUN/roach_expert.zip)")
    parser.add_argument("--heldout", type=Path, help="evaluation results folder on the held-out gate's suite")
    parser.add_argument("--out", type=Path, default=Path("agents"))
    parser.add_argument("--max-mb", type=float, default=10.0)
    args = parser.parse_args()

    checkpoint = args.checkpoint if args.checkpoint is not None else args.run / f"{FINAL_NAME}.zip"
    verdict_file = checkpoint.with_name(checkpoint.name + QUALIFICATION_SUFFIX)
    if not verdict_file.is_file():
        sys.exit(f"{verdict_file}: no qualification verdict; run dtcp-bench expert qualify first")
    verdict = json.loads(verdict_file.read_text())
    if not verdict.get("ready"):
        sys.exit(f"{verdict_file}: not qualified ({verdict.get('message')})")
    _, meta = load_policy(checkpoint)  # refuses anything but a trainer's checkpoint
    lav = scores(args.lav)
    if lav["suite"] != "lav":
        sys.exit(f"{args.lav}: an evaluation on {lav['suite']!r}, expected 'lav'")
    train = scores(Path(verdict["results_dir"]))
    held = verdict.get("heldout") or {}
    heldout_dir = Path(held["results_dir"]) if held.get("results_dir") else args.heldout
    heldout = scores(heldout_dir) if heldout_dir is not None else None

    with tempfile.TemporaryDirectory() as tmp:
        stripped = Path(tmp) / f"{NAME}.zip"
        copy_without_optimizer(checkpoint, stripped)
        size_mb = stripped.stat().st_size / 1e6
        if size_mb > args.max_mb:
            sys.exit(f"{checkpoint}: {size_mb:.1f} MB without its optimizer state > {args.max_mb} MB")
        load_policy(stripped)  # the agent still loads it
        args.out.mkdir(parents=True, exist_ok=True)
        shipped = args.out / f"{NAME}.zip"
        shutil.copyfile(stripped, shipped)
    ppo_steps = sum(st["ppo_steps"] for st in lineage(meta))
    description = DESCRIPTION.format(ppo=f", then {ppo_steps} PPO steps" if ppo_steps else "")
    spec = write_agent_spec(shipped, name=NAME, description=description)
    digest = hashlib.sha256(shipped.read_bytes()).hexdigest()
    git = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False)
    config = {**meta["config"], "out": repo_relative(meta["config"]["out"])}
    config["init_policy"] = repo_relative(config.get("init_policy"))
    stages = lineage(meta)
    info = {
        "name": NAME,
        "checkpoint": shipped.name,
        "sha256": digest,
        "size_mb": round(size_mb, 2),
        "how": (
            "the Roach network (BEV + measurements, Beta heads) trained by behaviour cloning of the "
            "rule-based expert (agents/rule_based.toml) inside RoachEnv and DAgger rounds labelled by it, "
            "then PPO with Roach's reward where a stage has PPO steps, in "
            f"{len(stages)} stage(s), each starting from the previous one's weights; PPO env steps: "
            f"{sum(st['ppo_steps'] for st in stages)}"
        ),
        "last_stage_wall_s": wall_seconds(args.run / "tb"),
        "stages": stages,
        "env_steps": {
            "bc_demonstrations": sum(st["bc_steps"] for st in stages),
            "dagger": sum(st["dagger_rounds"] * st["dagger_steps"] for st in stages),
            "ppo": sum(st["ppo_steps"] for st in stages),
        },
        "seeds": {
            "expert_training": [st["seed"] for st in stages],
            "qualification": verdict["seeds"],
            "lav": lav["seeds"],
        },
        "config": config,
        "warm_start": meta.get("bc"),
        "qualification": {k: verdict[k] for k in ("ready", "message", "global_ds", "threshold_ds")},
        "scores": {"train": train, "lav": lav, **({"heldout": heldout} if heldout else {})},
        "versions": meta["versions"],
        "git_sha": git.stdout.strip() or None,
        "trained_from": repo_relative(str(args.run)),
    }
    (args.out / f"{NAME}.json").write_text(json.dumps(info, indent=2) + "\n")
    verdict["agent"]["checkpoint"] = shipped.name
    verdict["agent"]["spec_path"] = spec.name
    verdict["results_dir"] = repo_relative(verdict.get("results_dir"))
    if isinstance(verdict.get("heldout"), dict):
        verdict["heldout"]["results_dir"] = repo_relative(verdict["heldout"].get("results_dir"))
    (shipped.with_name(shipped.name + QUALIFICATION_SUFFIX)).write_text(json.dumps(verdict, indent=2) + "\n")
    ds_train, ds_lav = train["driving_score"], lav["driving_score"]
    print(f"{spec}: DS {ds_train:.1f} on train, {ds_lav:.1f} on lav ({size_mb:.1f} MB)")


if __name__ == "__main__":
    main()
