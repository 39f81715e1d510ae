"""TCP/DTCP network, encoder layout and losses: shapes, hand-computed losses, overfitting, determinism."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from dtcp_bench.data.dataset import FrameItem
from dtcp_bench.errors import UnknownNameError
from dtcp_bench.models import (
    DTCP_DIVERSITY_WEIGHT,
    TCP,
    LossWeights,
    ResNetEncoder,
    TCPConfig,
    compute_losses,
    feature_diversity_loss,
    feature_diversity_loss_torch,
    feature_map_size,
)
from dtcp_bench.models.tcp import RowStableLinear

TINY = TCPConfig(
    image_size=(64, 64),
    base_width=8,
    image_embedding_dim=32,
    measurement_dim=32,
    joint_hidden_dim=64,
    feature_dim=32,
    attention_hidden_dim=32,
    head_hidden_dim=32,
    dropout=0.0,
)


def _bn(prefix: str, channels: int) -> list[tuple[str, tuple[int, ...]]]:
    return [
        (f"{prefix}.weight", (channels,)),
        (f"{prefix}.bias", (channels,)),
        (f"{prefix}.running_mean", (channels,)),
        (f"{prefix}.running_var", (channels,)),
        (f"{prefix}.num_batches_tracked", ()),
    ]


def _torchvision_resnet18_state_dict() -> dict[str, tuple[int, ...]]:
    """torchvision.models.resnet18().state_dict() key → shape, written out from its architecture."""
    keys: list[tuple[str, tuple[int, ...]]] = [("conv1.weight", (64, 3, 7, 7)), *_bn("bn1", 64)]
    # (layer, block, in_channels, out_channels, has_downsample)
    blocks = [
        ("layer1", "0", 64, 64, False),
        ("layer1", "1", 64, 64, False),
        ("layer2", "0", 64, 128, True),
        ("layer2", "1", 128, 128, False),
        ("layer3", "0", 128, 256, True),
        ("layer3", "1", 256, 256, False),
        ("layer4", "0", 256, 512, True),
        ("layer4", "1", 512, 512, False),
    ]
    for layer, block, c_in, c_out, downsample in blocks:
        p = f"{layer}.{block}"
        keys += [(f"{p}.conv1.weight", (c_out, c_in, 3, 3)), *_bn(f"{p}.bn1", c_out)]
        keys += [(f"{p}.conv2.weight", (c_out, c_out, 3, 3)), *_bn(f"{p}.bn2", c_out)]
        if downsample:
            keys += [(f"{p}.downsample.0.weight", (c_out, c_in, 1, 1)), *_bn(f"{p}.downsample.1", c_out)]
    keys += [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]
    return dict(keys)


def _inputs(batch: int, config: TCPConfig, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    image = torch.randn(batch, 3, *config.image_size, generator=gen)
    speed = torch.rand(batch, generator=gen) * 10.0
    target = torch.randn(batch, 2, generator=gen) * 20.0
    command = torch.eye(6)[torch.randint(0, 6, (batch,), generator=gen)]
    return image, speed, target, command


def _batch(batch: int, config: TCPConfig, seed: int = 0) -> FrameItem:
    image, speed, target, command = _inputs(batch, config, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    steps, feat = config.pred_len, config.feature_dim
    return FrameItem(
        image=image,
        speed=speed,
        command=command,
        target_point=target,
        action=torch.rand(batch, 3, generator=gen),
        future_waypoints=torch.randn(batch, steps, 2, generator=gen).cumsum(dim=1),  # [m]
        future_action=torch.rand(batch, steps, 3, generator=gen),
        alpha=torch.rand(batch, 2, generator=gen) * 5 + 0.5,
        beta=torch.rand(batch, 2, generator=gen) * 5 + 0.5,
        value=torch.randn(batch, generator=gen),
        latent=torch.rand(batch, feat, generator=gen),
        future_alpha=torch.rand(batch, steps, 2, generator=gen) * 5 + 0.5,
        future_beta=torch.rand(batch, steps, 2, generator=gen) * 5 + 0.5,
        future_latent=torch.rand(batch, steps, feat, generator=gen),
    )


def _run(model: TCP, batch: FrameItem):
    return model(batch.image, batch.speed, batch.target_point, batch.command)


def test_resnet18_state_dict_matches_torchvision_layout() -> None:
    expected = _torchvision_resnet18_state_dict()
    assert len(expected) == 122
    for stride in (2, 1):  # layer4_stride changes no parameter shape
        encoder = ResNetEncoder(depth=18, base_width=64, layer4_stride=stride, embedding_dim=1000)
        got = {k: tuple(v.shape) for k, v in encoder.state_dict().items()}
        assert got == expected
    assert sum(p.numel() for p in encoder.parameters()) == 11_689_512  # torchvision resnet18
    assert sum(p.numel() for p in ResNetEncoder(depth=34, base_width=64).parameters()) == 21_797_672


def test_feature_map_size_matches_encoder() -> None:
    assert feature_map_size((256, 900), 2) == (8, 29)  # TCP's CARLA camera
    assert feature_map_size((128, 128), 2) == (4, 4)
    assert feature_map_size((128, 128), 1) == (8, 8)
    for size, stride in [((128, 128), 1), ((96, 200), 2), ((64, 64), 1)]:
        encoder = ResNetEncoder(base_width=8, layer4_stride=stride, embedding_dim=10).eval()
        embedding, fmap = encoder(torch.randn(1, 3, *size))
        assert tuple(fmap.shape[2:]) == feature_map_size(size, stride)
        assert embedding.shape == (1, 10) and fmap.shape[1] == 64 and bool((fmap >= 0).all())


def test_tcp_output_shapes_default_config() -> None:
    config = TCPConfig()
    model = TCP(config)
    out = model(*_inputs(2, config))
    c, t = 8 * config.base_width, config.pred_len
    assert model.map_size == (8, 8)
    expected = {
        "waypoints": (2, t, 2),
        "alpha": (2, 2),
        "beta": (2, 2),
        "future_alpha": (2, t, 2),
        "future_beta": (2, t, 2),
        "value_traj": (2,),
        "value_ctrl": (2,),
        "feature_traj": (2, 256),
        "feature_ctrl": (2, 256),
        "future_feature": (2, t, 256),
        "speed": (2,),
        "feature_map": (2, c, 8, 8),
        "attention": (2, 8, 8),
        "future_attention": (2, t, 8, 8),
        "weighted_map": (2, c, 8, 8),
        "future_weighted_maps": (2, t, c, 8, 8),
    }
    assert out.semantic is None  # no auxiliary head unless semantic_classes is set
    assert {k: tuple(v.shape) for k, v in out._asdict().items() if v is not None} == expected
    assert bool((out.alpha > 0).all()) and bool((out.future_beta > 0).all())
    torch.testing.assert_close(out.attention.sum(dim=(1, 2)), torch.ones(2))
    torch.testing.assert_close(out.weighted_map, out.feature_map * out.attention[:, None])


def test_semantic_head_refines_at_its_refine_size_and_keeps_the_first_head_by_default() -> None:
    """refine_size None is the first head, op for op (a checkpoint trained with it loads to the same
    function); (8, 8) runs the refine conv on the layer-4 map's own grid, then one resizing to the output."""
    from torch.nn import functional

    from dtcp_bench.errors import ConfigError
    from dtcp_bench.models.tcp import SemanticHead

    torch.manual_seed(0)
    first = SemanticHead(32, 14, (16, 16))
    cheap = SemanticHead(32, 14, (16, 16), refine_size=(8, 8))
    cheap.load_state_dict(first.state_dict())  # the same modules and keys: only where the resizing sits
    fmap = torch.randn(2, 32, 8, 8)
    seen: list[tuple[int, ...]] = []
    cheap.refine.register_forward_hook(lambda _m, args, _out: seen.append(tuple(args[0].shape)))
    up = functional.interpolate(first.reduce(fmap), size=(16, 16), mode="bilinear", align_corners=False)
    torch.testing.assert_close(first(fmap), first.classify(first.refine(up)), rtol=0, atol=0)
    out = cheap(fmap)
    assert seen == [(2, 16, 8, 8)] and out.shape == (2, 14, 16, 16)
    refined = cheap.refine(cheap.reduce(fmap))
    logits = functional.interpolate(
        cheap.classify(refined), size=(16, 16), mode="bilinear", align_corners=False
    )
    torch.testing.assert_close(out, logits, rtol=0, atol=0)  # the 1x1 conv before the last resizing...
    up = functional.interpolate(refined, size=(16, 16), mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, cheap.classify(up), rtol=1e-5, atol=1e-6)  # ...gives the logits of after
    model = TCP(TCPConfig(semantic_classes=14, semantic_refine_size=(8, 8)))
    assert model.semantic_head is not None and model.semantic_head.refine_size == (8, 8)
    with pytest.raises(ConfigError, match="semantic_refine_size"):
        TCPConfig(semantic_classes=14, semantic_refine_size=(64, 8))


def test_forward_without_future_steps_keeps_step_zero() -> None:
    """The agent's forward skips the future control steps; what it acts on is unchanged, bit for bit."""
    torch.manual_seed(0)
    model = TCP(TCPConfig(base_width=8)).eval()
    args = (torch.randn(3, 3, 128, 128), torch.rand(3) * 8, torch.randn(3, 2) * 10, torch.eye(6)[:3])
    with torch.no_grad():
        full, short = model(*args), model(*args, future=False)
    for name in ("waypoints", "alpha", "beta", "feature_map", "attention", "weighted_map", "speed"):
        assert torch.equal(getattr(full, name), getattr(short, name)), name
    assert short.future_alpha.shape == (3, 0, 2) and short.future_weighted_maps.shape == (3, 0, 64, 8, 8)


def test_a_row_gives_the_same_outputs_in_any_slot_of_the_batch() -> None:
    """Lockstep evaluation puts a route in whichever slot is free: its outputs must not depend on the slot.
    On an AVX2 CPU the 9-wide measurement input broke this (1e-7) until RowStableLinear padded it."""
    torch.manual_seed(0)
    model = TCP(TCPConfig(image_size=(64, 64), base_width=8)).eval()
    model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # as the agent runs it
    args = (torch.randn(3, 3, 64, 64), torch.rand(3) * 8, torch.randn(3, 2) * 10, torch.eye(6)[[1, 3, 4]])
    perm = [1, 2, 0]  # row 0 goes to slot 2
    with torch.no_grad():
        a = model(*(x.contiguous(memory_format=torch.channels_last) if x.dim() == 4 else x for x in args))
        b = model(
            *(
                x[perm].contiguous(memory_format=torch.channels_last) if x.dim() == 4 else x[perm]
                for x in args
            )
        )
    compared = [name for name in a._fields if getattr(a, name) is not None]
    assert {"waypoints", "alpha", "beta", "future_alpha", "feature_traj"} <= set(compared)
    for name in compared:
        assert torch.equal(getattr(a, name)[0], getattr(b, name)[2]), name


def test_row_stable_linear_is_a_linear_with_the_same_weights() -> None:
    torch.manual_seed(0)
    plain = torch.nn.Linear(9, 16)
    stable = RowStableLinear(9, 16)
    stable.load_state_dict(plain.state_dict())  # the same keys and shapes: checkpoints load either way
    x = torch.randn(5, 9)
    torch.testing.assert_close(stable(x), plain(x), rtol=1e-6, atol=1e-6)
    wide = RowStableLinear(16, 4)  # a multiple of 8 is nn.Linear itself
    assert torch.equal(wide(torch.ones(2, 16)), torch.nn.Linear.forward(wide, torch.ones(2, 16)))


def test_tcp_rejects_wrong_image_size() -> None:
    with pytest.raises(ValueError, match="image_size"):
        TCP(TINY)(*_inputs(1, TCPConfig(image_size=(128, 128))))


def test_diversity_loss_hand_computed() -> None:
    ln3 = math.log(3.0)
    # channel 0: softmax [3/4, 1/4], mean ln3/2 → scale 1/2; channel 1: softmax [1/10, 9/10], scale 1
    maps = torch.tensor([[[[ln3, 0.0]], [[0.0, 2 * ln3]]]])
    expected = -(max(0.5 * 3 / 4, 1 / 10) + max(0.5 * 1 / 4, 9 / 10))  # −(3/8 + 9/10)
    torch.testing.assert_close(feature_diversity_loss(maps), torch.tensor(expected))


def test_diversity_loss_bounds() -> None:
    gen = torch.Generator().manual_seed(0)
    same = torch.rand(3, 1, 8, 8, generator=gen).expand(3, 16, 8, 8)
    torch.testing.assert_close(feature_diversity_loss(same), torch.tensor(-1.0))
    # each of the 64 positions owned by its own channel, peaked enough that its softmax is one-hot
    disjoint = torch.eye(64).view(64, 8, 8).unsqueeze(0) * 50.0
    torch.testing.assert_close(feature_diversity_loss(disjoint), torch.tensor(-64.0))
    # more channels than positions: the bound is −min(C, H·W)
    many = torch.cat([disjoint, disjoint], dim=1)
    torch.testing.assert_close(feature_diversity_loss(many), torch.tensor(-64.0))
    random_maps = torch.rand(4, 32, 4, 4, generator=gen)
    assert -16.0 <= float(feature_diversity_loss(random_maps)) <= -1.0
    with pytest.raises(ValueError, match="B, C, H, W"):
        feature_diversity_loss(torch.rand(2, 3, 4))


@pytest.mark.parametrize(
    "case", ["random", "channels_last", "ties", "zeros", "float64_future_steps", "strided_slice"]
)
def test_compiled_diversity_loss_matches_torch(case: str) -> None:
    """The CPU path (compiled max and backward) gives torch's value and gradient: on layer-4-like maps, in
    channels-last memory, where every channel ties (torch's max sends the gradient to the first), on all-zero
    maps (the eps denominators), and on a non-contiguous step of a future stack."""
    gen = torch.Generator().manual_seed(0)
    maps = {
        "random": lambda: torch.relu(torch.randn(16, 128, 8, 8, generator=gen)),
        "channels_last": lambda: torch.relu(torch.randn(16, 128, 8, 8, generator=gen)).to(
            memory_format=torch.channels_last
        ),
        "ties": lambda: torch.rand(3, 1, 8, 8, generator=gen).expand(3, 16, 8, 8),
        "zeros": lambda: torch.zeros(2, 4, 3, 3),
        "float64_future_steps": lambda: (
            torch.relu(torch.randn(4, 4, 32, 8, 8, generator=gen)).double().flatten(0, 1)
        ),
        "strided_slice": lambda: torch.relu(torch.randn(4, 4, 32, 8, 8, generator=gen))[:, 1],
    }[case]()
    fast, reference = maps.clone().requires_grad_(), maps.clone().requires_grad_()
    value, expected = feature_diversity_loss(fast), feature_diversity_loss_torch(reference)
    value.backward()
    expected.backward()
    assert value.dtype == maps.dtype
    torch.testing.assert_close(value, expected)
    assert fast.grad is not None and reference.grad is not None
    torch.testing.assert_close(fast.grad, reference.grad, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_compiled_diversity_loss_is_nan_where_torchs_is(bad: float) -> None:
    maps = torch.rand(3, 4, 3, 3, generator=torch.Generator().manual_seed(2))
    maps[1, 2, 0, 0] = bad  # one value of one channel of one row
    assert torch.isnan(feature_diversity_loss_torch(maps)) and torch.isnan(feature_diversity_loss(maps))


def test_compiled_diversity_loss_gradient_is_the_derivative() -> None:
    gen = torch.Generator().manual_seed(1)
    maps = torch.relu(torch.randn(2, 5, 3, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(feature_diversity_loss, (maps,))


def test_kl_zero_when_prediction_equals_target() -> None:
    torch.manual_seed(0)
    model = TCP(TINY).eval()
    batch = _batch(2, TINY)
    with torch.no_grad():
        out = _run(model, batch)
    batch = batch._replace(
        alpha=out.alpha.detach(),
        beta=out.beta.detach(),
        future_alpha=out.future_alpha.detach(),
        future_beta=out.future_beta.detach(),
    )
    terms = compute_losses(out, batch)
    assert abs(terms["action"].item()) < 1e-5 and abs(terms["future_action"].item()) < 1e-5


def test_term_switched_off_when_target_missing() -> None:
    torch.manual_seed(0)
    model = TCP(TINY).eval()
    batch = _batch(2, TINY)._replace(latent=None, value=None)
    with pytest.warns(UserWarning) as record:
        terms = compute_losses(_run(model, batch), batch)
    messages = sorted(str(w.message) for w in record)
    assert messages == [
        "loss term 'feature' switched off: the batch has no latent",
        "loss term 'value' switched off: the batch has no value",
    ]
    assert "feature" not in terms and "value" not in terms
    assert {"waypoints", "speed", "action", "future_action", "future_feature", "total"} <= set(terms)
    parts = sum(v for k, v in terms.items() if k != "total")
    torch.testing.assert_close(terms["total"], parts)


def test_tcp_and_dtcp_differ_only_by_diversity_terms() -> None:
    torch.manual_seed(0)
    model = TCP(TINY).eval()
    batch = _batch(2, TINY)
    out = _run(model, batch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a full batch switches nothing off
        tcp = compute_losses(out, batch, LossWeights.for_model("tcp"))
        dtcp = compute_losses(out, batch, LossWeights.for_model("dtcp"))
    assert set(dtcp) - set(tcp) == {"diversity", "future_diversity"}
    assert LossWeights.for_model("dtcp").diversity == DTCP_DIVERSITY_WEIGHT == 5e-5
    future = torch.stack([feature_diversity_loss(out.future_weighted_maps[:, t]) for t in range(4)]).mean()
    torch.testing.assert_close(dtcp["future_diversity"], 5e-5 * future)
    torch.testing.assert_close(dtcp["total"] - tcp["total"], dtcp["diversity"] + dtcp["future_diversity"])
    dtcp["total"].backward()  # the diversity term reaches the attention heads
    assert model.wp_att[0].weight.grad is not None
    with pytest.raises(UnknownNameError, match="dtcp"):
        LossWeights.for_model("dtpc")


def test_tiny_model_overfits_eight_frames() -> None:
    torch.manual_seed(0)
    model = TCP(TINY)
    batch = _batch(8, TINY)
    weights = LossWeights.for_model("dtcp")
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = last = None
    for _ in range(100):
        total = compute_losses(_run(model, batch), batch, weights)["total"]
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        first = float(total.detach()) if first is None else first
        last = float(total.detach())
    assert first is not None and last is not None
    assert last < first / 3, (first, last)  # 2.56 → 0.56 at seed 0


def test_forward_is_deterministic_with_a_seed() -> None:
    outputs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = TCP(TINY).eval()
        with torch.no_grad():
            outputs.append(model(*_inputs(2, TINY, seed=5)))
    for a, b in zip(outputs[0], outputs[1], strict=True):
        assert (a is None and b is None) or torch.equal(a, b)
