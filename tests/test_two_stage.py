"""LifelongPR's two-stage training: what each phase trains, and the phases of each strategy."""

import pytest
import torch

from lifelongpr.config import TrainConfig
from lifelongpr.engine.trainer import set_phase_trainable
from lifelongpr.errors import ConfigError
from lifelongpr.models import create_model
from lifelongpr.models.prompted import PromptedModel
from lifelongpr.strategies import LifelongPR


def _model(name):
    torch.manual_seed(0)
    model = PromptedModel(create_model(name))
    model.add_prompt()
    # a non-zero prompt output so that gradients reach the prompt's inner layers too
    with torch.no_grad():
        for p in model.prompt.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model


@pytest.mark.parametrize("backbone", ["minkloc3d", "pointnetvlad"])
def test_phase_gradients_reach_only_the_trained_part(backbone):
    strategy = LifelongPR({"prompt_epochs": 1, "backbone_epochs": 1}, TrainConfig(epochs=1))
    prompt_phase, backbone_phase = strategy.phases(1)
    assert (prompt_phase.trainable, backbone_phase.trainable) == ("prompt", "backbone")
    clouds = torch.rand(4, 256, 3) * 2 - 1
    for phase, trained, frozen in ((prompt_phase, "prompt", "backbone"),
                                   (backbone_phase, "backbone", "prompt")):
        model = _model(backbone)
        set_phase_trainable(model, phase)
        assert not getattr(model, frozen).training  # frozen part in eval mode: no BatchNorm drift
        model(clouds, use_prompt=True).pow(2).sum().backward()
        assert all(p.grad is None for p in getattr(model, frozen).parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in getattr(model, trained).parameters())


def test_training_strategies_and_first_stage():
    cfg = TrainConfig(epochs=3, first_stage_epochs=5)
    two = LifelongPR({"prompt_epochs": 2, "backbone_epochs": 4}, cfg)
    assert [(p.trainable, p.epochs, p.lr) for p in two.phases(0)] == [("all", 5, cfg.lr)]
    assert [(p.trainable, p.epochs) for p in two.phases(1)] == [("prompt", 2), ("backbone", 4)]
    assert [p.lr for p in two.phases(2)] == [1e-3, 2e-4]
    one = LifelongPR({"training_strategy": "one-stage"}, cfg)
    assert [(p.trainable, p.use_prompt) for p in one.phases(1)] == [("all", True)]
    only = LifelongPR({"training_strategy": "prompt-only"}, cfg)
    assert [p.trainable for p in only.phases(1)] == ["prompt"]
    plain = LifelongPR({"prompt": False}, cfg)
    assert [(p.trainable, p.use_prompt) for p in plain.phases(1)] == [("backbone", False)]
    with pytest.raises(ConfigError, match="training_strategy"):
        LifelongPR({"prompt": False, "training_strategy": "prompt-only"}, cfg)
    with pytest.raises(ConfigError, match="method.prompt_lr"):
        LifelongPR({"prompt_lr": "fast"}, cfg)
