"""How much does DTCP's diversity loss move the encoder? λ_div's scale on this network, measured.

The paper's λ_div = 5e-5 was set for a 512 × 8 × 29 layer-4 map, where L_div spans [−232, −1]; this
network's map is 128 × 8 × 8, so L_div spans [−64, −1]. For every kept checkpoint of a training run, on
fixed training batches (no augmentation, float32), this prints:

- L_div and the future-step L_div, unweighted;
- the gradient norms on the image encoder (``perception``, where the diversity term and the driving terms
  meet) of the diversity terms (unweighted) and of every other term together, their cosine, and the
  diversity term's share of the encoder gradient, λ‖∇L_div‖ / ‖∇L_rest‖, for the paper's λ and for λ scaled
  to this map's range (5e-5 × 232 / 64);
- the same share at the run's own λ_div (``share_run``, and ``adam_share_run`` of Adam's step), where the
  run set one (``diversity_weight``);
- the λ at which the diversity gradient would be 10 % of the rest's;
- the same norms and share on the attention MLPs (``init_att`` and ``wp_att``), which the diversity terms
  also reach through the attention-weighted maps (``attention`` in the JSON);
- the shares of Adam's step (``adam_share``, encoder and attention): Adam divides each gradient element by
  the root of its running second moment, so a term that is small in norm can still move the elements the
  other terms leave nearly still. With the checkpoint's own optimizer state (bias-corrected ``v``), the
  share is ``λ‖g_div / (√v + ε)‖ / ‖g_rest / (√v + ε)‖``.

    .venv/bin/python tools/diversity_share.py runs/exp/long_dtcp --batches 4 --out runs/exp/long_dtcp/div.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dtcp_bench.data.dataset import collate_frames
from dtcp_bench.models.checkpoint import load_checkpoint
from dtcp_bench.models.config import DTCP_DIVERSITY_WEIGHT, LossWeights
from dtcp_bench.models.losses import compute_losses, feature_diversity_loss
from dtcp_bench.train.loop import _Run, split_episodes

PAPER_RANGE = 232  # min(512, 8 × 29): the paper's L_div spans [−232, −1]
DIVERSITY_TERMS = ("diversity", "future_diversity")


def _flat_grad(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> torch.Tensor:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return torch.cat(
        [(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params, strict=True)]
    )


def _group_figures(
    g_div: torch.Tensor, g_rest: torch.Tensor, batches: int, lambda_run: float | None
) -> dict[str, float]:
    """Gradient norms (mean over batches), cosine and shares of one parameter group."""
    n_div, n_rest = float(g_div.norm() / batches), float(g_rest.norm() / batches)
    figures = {
        "grad_div": n_div,
        "grad_rest": n_rest,
        "cosine": float(torch.nn.functional.cosine_similarity(g_div, g_rest, dim=0)),
        "share_paper": DTCP_DIVERSITY_WEIGHT * n_div / n_rest,
        "lambda_for_10pct": 0.1 * n_rest / n_div if n_div > 0 else float("inf"),
    }
    if lambda_run is not None:
        figures["share_run"] = lambda_run * n_div / n_rest
    return figures


def _adam_scale(
    model: torch.nn.Module, payload: dict, params: list[torch.nn.Parameter]
) -> torch.Tensor | None:
    """1 / (√v̂ + ε) of Adam's state in the checkpoint for ``params``, flattened (None: no optimizer state)."""
    optimizer = payload.get("optimizer")
    if not optimizer or not optimizer.get("state"):
        return None
    group = optimizer["param_groups"][0]
    beta2, eps = group["betas"][1], group["eps"]
    index = {id(p): i for i, p in enumerate(model.parameters())}  # the optimiser's order (one group)
    scales = []
    for param in params:
        state = optimizer["state"][index[id(param)]]
        step = float(state["step"])
        v_hat = state["exp_avg_sq"] / (1.0 - beta2**step)
        scales.append((1.0 / (v_hat.sqrt() + eps)).flatten())
    return torch.cat(scales)


def measure(run_dir: Path, batches: int, batch_size: int, seed: int) -> dict[str, object]:
    config_data = json.loads((run_dir / "train_config.json").read_text())
    ckpts = sorted((run_dir / "checkpoints").glob("epoch_*.pt")) + sorted(
        (run_dir / "checkpoints" / "every").glob("epoch_*.pt")
    )
    ckpts = sorted({p.name: p for p in ckpts}.values(), key=lambda p: p.name)
    if not ckpts:
        raise SystemExit(f"{run_dir}/checkpoints: no epoch_*.pt checkpoint")
    model, _ = load_checkpoint(ckpts[0])
    semantic_size = None
    if float(config_data.get("semantic_weight", 0.0)) > 0:
        semantic_size = tuple(model.config.semantic_size)
    dataset = _Run._dataset(Path(config_data["data"]), semantic_size)  # type: ignore[arg-type]
    train_ids, _ = split_episodes([e.episode_id for e in dataset.episodes], 0.1, int(config_data["seed"]))
    rows = _Run._rows(dataset, set(train_ids), int(config_data.get("frame_stride", 1)))
    rng = np.random.default_rng(seed)
    picks = [rng.choice(rows, batch_size, replace=False).tolist() for _ in range(batches)]
    fixed = [collate_frames(dataset.__getitems__(p)) for p in picks]

    weights = LossWeights.for_model("dtcp")
    if float(config_data.get("semantic_weight", 0.0)) > 0:
        weights = replace(weights, semantic=float(config_data["semantic_weight"]))
    with torch.no_grad():
        shape = model.eval()(
            fixed[0].image[:1], fixed[0].speed[:1], fixed[0].target_point[:1], fixed[0].command[:1]
        )
    _, c, h, w = shape.weighted_map.shape
    span = min(c, h * w)  # L_div spans [−span, −1] on this network
    scaled = DTCP_DIVERSITY_WEIGHT * PAPER_RANGE / span
    lambda_run = config_data.get("diversity_weight")  # None: the preset's (5e-5 for DTCP, 0 for TCP)
    results: list[dict[str, object]] = []
    out: dict[str, object] = {
        "run": str(run_dir),
        "batches": batches,
        "batch_size": batch_size,
        "seed": seed,
        "lambda_paper": DTCP_DIVERSITY_WEIGHT,
        "lambda_scaled": scaled,
        "lambda_run": lambda_run,
        "map_shape": [c, h, w],
        "l_div_span": [-span, -1],
        "checkpoints": results,
    }
    for path in ckpts:
        model, payload = load_checkpoint(path)
        model.train()  # batch statistics, as in training; dropout off below for a noiseless gradient
        for module in model.modules():
            if isinstance(module, torch.nn.Dropout):
                module.eval()
        groups = {
            "encoder": [p for p in model.perception.parameters() if p.requires_grad],
            "attention": [
                p for m in (model.init_att, model.wp_att) for p in m.parameters() if p.requires_grad
            ],
        }
        params = [p for group in groups.values() for p in group]
        sizes = [sum(p.numel() for p in group) for group in groups.values()]
        g_div_sum = g_rest_sum = None
        l_div, l_fut, totals = [], [], []
        for batch in fixed:
            outputs = model(batch.image, batch.speed, batch.target_point, batch.command)
            terms = compute_losses(outputs, batch, replace(weights, diversity=1.0))
            div = terms["diversity"] + terms["future_diversity"]
            rest = torch.stack([v for k, v in terms.items() if k not in (*DIVERSITY_TERMS, "total")]).sum()
            g_div, g_rest = _flat_grad(div, params), _flat_grad(rest, params)
            g_div_sum = g_div if g_div_sum is None else g_div_sum + g_div
            g_rest_sum = g_rest if g_rest_sum is None else g_rest_sum + g_rest
            l_div.append(float(feature_diversity_loss(outputs.weighted_map.detach())))
            l_fut.append(float(terms["future_diversity"].detach()))
            totals.append(float(rest.detach()))
        assert g_div_sum is not None and g_rest_sum is not None
        split = {
            name: (d, r)
            for name, d, r in zip(groups, g_div_sum.split(sizes), g_rest_sum.split(sizes), strict=True)
        }
        figures = {name: _group_figures(d, r, batches, lambda_run) for name, (d, r) in split.items()}
        scales = {name: _adam_scale(model, payload, group) for name, group in groups.items()}
        adam_share: dict[str, float] | None = None
        if all(scale is not None for scale in scales.values()):
            adam_share = {
                name: DTCP_DIVERSITY_WEIGHT * float((d * scales[name]).norm() / (r * scales[name]).norm())
                for name, (d, r) in split.items()
            }
        enc, att = figures["encoder"], figures["attention"]
        row: dict[str, Any] = {
            "checkpoint": str(path.relative_to(run_dir)),
            "epoch": int(payload.get("epoch", 0)),
            "l_div": float(np.mean(l_div)),
            "l_future_div": float(np.mean(l_fut)),
            "loss_rest": float(np.mean(totals)),
            **enc,
            "share_scaled": scaled * enc["grad_div"] / enc["grad_rest"],
            "attention": att,
            "adam_share": adam_share,
        }
        if adam_share is not None and lambda_run is not None:  # the share is linear in λ
            row["adam_share_run"] = {k: v * lambda_run / DTCP_DIVERSITY_WEIGHT for k, v in adam_share.items()}
        results.append(row)
        print(
            f"{row['checkpoint']:>22}  L_div {row['l_div']:+.3f}  future {row['l_future_div']:+.3f}  "
            f"|g_div| {enc['grad_div']:.3e}  |g_rest| {enc['grad_rest']:.3e}  cos {enc['cosine']:+.3f}  "
            f"share λ=5e-5 {enc['share_paper']:.2e}  λ={scaled:.2e} {row['share_scaled']:.2e}  "
            + (f"λ={lambda_run:.2e} (the run's) {enc['share_run']:.2e}  " if "share_run" in enc else "")
            + f"λ for 10 % {enc['lambda_for_10pct']:.2e}; attention: share λ=5e-5 {att['share_paper']:.2e}"
            + (
                ""
                if adam_share is None
                else f"; of Adam's step: encoder {adam_share['encoder']:.2e}, attention "
                f"{adam_share['attention']:.2e}"
            )
            + (
                f" (at the run's λ: {row['adam_share_run']['encoder']:.2e}, "
                f"{row['adam_share_run']['attention']:.2e})"
                if "adam_share_run" in row
                else ""
            ),
            flush=True,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "run", type=Path, help="A DTCP or TCP training run folder (train_config.json, checkpoints/)."
    )
    parser.add_argument("--batches", type=int, default=4, help="Fixed training batches per checkpoint.")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="Seed of the batch draw.")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="Write every figure as JSON here.")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    result = measure(args.run, args.batches, args.batch_size, args.seed)
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
