"""Training config, recipes, lr schedule and EMA: the authors' numbers and the pure functions behind them."""

from __future__ import annotations

import math

import pytest
import torch

from polarbevdet.engine.config import (apply_train_overrides, default_recipe, get_recipe, learning_rate,
                                       split_overrides, train_config_from_dict, train_config_to_dict)
from polarbevdet.engine.ema import ModelEMA
from polarbevdet.engine.config import OptimConfig
from polarbevdet.engine.optim import build_optimizer, lr_at
from polarbevdet.errors import UserError


def test_paper_recipes_are_the_authors():
    r24, r60 = get_recipe("paper-24e"), get_recipe("paper-60e")
    assert (r24.epochs, r24.optim.weight_decay, r24.optim.grad_clip, r24.optim.schedule) == (24, 1e-7, 5.0, "constant")
    assert (r60.epochs, r60.optim.weight_decay) == (60, 1e-2)
    assert r24.ema.momentum == 0.001 and r24.ema.warmup_steps == 2000
    assert r24.single_frame_epochs == 4 and r24.single_frame_velocity_weight == 0.2
    # lr 1e-4 at a total batch of 32, scaled linearly with the real total batch
    assert learning_rate(r24, world_size=4) == pytest.approx(1e-4)  # 4 GPUs x 8
    assert learning_rate(r24, world_size=1) == pytest.approx(1e-4 / 4)
    acc = apply_train_overrides(r24, ["accumulate=4"])
    assert learning_rate(acc, world_size=1) == pytest.approx(1e-4)
    assert default_recipe("paper-r50-polar") == "paper-24e" and default_recipe("tiny-polar") == "tiny-cpu"


def test_overrides_route_and_round_trip():
    model, train = split_overrides(["grid.n_azimuth=128", "train.optim.lr=3e-3", "train.epochs=2"])
    assert model == ["grid.n_azimuth=128"] and train == ["optim.lr=3e-3", "epochs=2"]
    cfg = apply_train_overrides(get_recipe("tiny-cpu"), train)
    assert cfg.optim.lr == 3e-3 and cfg.epochs == 2
    assert train_config_from_dict(train_config_to_dict(cfg)) == cfg


@pytest.mark.parametrize("item, word", [("optim.nope=1", "nope"), ("epochs=0", "epochs"), ("batch_size=x", "batch_size"),
                                        ("ema.momentum=2", "momentum"), ("amp=fp8", "amp"),
                                        ("stream_groups=0", "stream_groups")])
def test_bad_train_overrides_are_one_line_errors(item, word):
    with pytest.raises(UserError) as exc:
        apply_train_overrides(get_recipe("paper-24e"), item.split(";"))
    assert word in str(exc.value) and "\n" not in str(exc.value)


def test_unknown_recipe():
    with pytest.raises(UserError, match="unknown training recipe 'nope'"):
        get_recipe("nope")


def test_lr_schedules():
    cfg = get_recipe("tiny-cpu").optim  # warm-up 100, linear tail over the last 20 %
    peak = 2e-3
    lrs = [lr_at(s, total_steps=1000, peak=peak, cfg=cfg) for s in range(1000)]
    assert lrs[0] == pytest.approx(peak / 100) and lrs[99] == pytest.approx(peak)
    assert all(v == pytest.approx(peak) for v in lrs[100:800])
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12) and all(a >= b for a, b in zip(lrs[800:], lrs[801:]))
    const = get_recipe("paper-24e").optim
    assert {lr_at(s, total_steps=50, peak=1e-4, cfg=const) for s in range(50)} == {1e-4}
    cos = apply_train_overrides(get_recipe("paper-24e"), ["optim.schedule=cosine", "optim.min_lr_ratio=0.1"]).optim
    vals = [lr_at(s, total_steps=11, peak=1.0, cfg=cos) for s in range(11)]
    assert vals[0] == pytest.approx(1.0) and vals[-1] == pytest.approx(0.1) and vals[5] == pytest.approx(0.55)


def test_ema_follows_the_authors_momentum_and_averages_buffers():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = ModelEMA(model, momentum=0.001, warmup_steps=2000)
    assert ema.weight(0) == pytest.approx(0.999 * math.exp(-1 / 2000) + 0.001)
    assert ema.weight(10**7) == pytest.approx(0.001)
    before = {k: v.clone() for k, v in ema.state_dict().items()}
    with torch.no_grad():
        model[0].weight.add_(1.0)
        model[1].running_mean.add_(2.0)
    model[1].num_batches_tracked += 5
    ema.update(model, step=3)
    m = ema.weight(3)
    torch.testing.assert_close(ema.state_dict()["0.weight"], (1 - m) * before["0.weight"] + m * model[0].weight)
    torch.testing.assert_close(ema.state_dict()["1.running_mean"], (1 - m) * before["1.running_mean"] + m * model[1].running_mean)
    assert int(ema.state_dict()["1.num_batches_tracked"]) == 5


def test_stream_groups_with_accumulation_is_refused_for_temporal_models_only():
    from polarbevdet.engine.setup import TrainData

    cfg = apply_train_overrides(get_recipe("tiny-cpu"), ["accumulate=2"])  # tiny-cpu: 4 stream groups
    assert TrainData(dataset=None, train_cfg=cfg, ctx=None, temporal=False).stream_groups == 1
    with pytest.raises(UserError, match="accumulate=1") as exc:
        TrainData(dataset=None, train_cfg=cfg, ctx=None, temporal=True)
    assert "\n" not in str(exc.value)


def test_the_fused_adamw_is_the_loop_adamw_up_to_rounding_and_a_resume_keeps_its_kind():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.ReLU(), torch.nn.Linear(5, 3))
    twin = torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.ReLU(), torch.nn.Linear(5, 3))
    twin.load_state_dict(net.state_dict())
    start = {k: v.clone() for k, v in net.state_dict().items()}
    cfg = OptimConfig(weight_decay=1e-2)
    fused = build_optimizer(net, cfg, lr=1e-2)
    loop = torch.optim.AdamW(twin.parameters(), lr=1e-2, betas=cfg.betas, eps=cfg.eps, weight_decay=1e-2)
    assert fused.param_groups[0]["fused"] is True and not loop.param_groups[0]["fused"]
    x = torch.randn(16, 7)
    for _ in range(20):
        for model, opt in ((net, fused), (twin, loop)):
            opt.zero_grad()
            model(x).square().mean().backward()
            opt.step()
    moved = max(float((a - b).abs().max()) for a, b in zip(net.state_dict().values(), twin.state_dict().values()))
    assert moved < 1e-5  # 20 steps of lr 1e-2 moved every weight by ~0.1: the two updates are the same
    assert all(float((a - b).abs().max()) > 1e-3 for a, b in zip(net.state_dict().values(), start.values()))
    # a checkpoint of a run saved before the fused kernel resumes with the loop (the state carries the kind)
    again = build_optimizer(twin, cfg, lr=1e-2)
    again.load_state_dict(loop.state_dict())
    assert not again.param_groups[0]["fused"]
