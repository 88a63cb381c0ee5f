"""The stage-2 diagnostic's audio sensitivity: zero for a policy blind to audio, positive for one that hears it."""
from __future__ import annotations

import torch

from ppsmm.diagnostics.stage2 import audio_sensitivity
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import FlowPolicy, PolicyConfig
from ppsmm.specs import ActionSpec


def _policy(keys: tuple[str, ...]) -> FlowPolicy:
    import tasks

    cls = tasks.TASKS.get("phone")
    torch.manual_seed(0)
    return FlowPolicy(cls.specs_for(cls.Config()), ActionSpec(),
                      PolicyConfig(keys=keys, token_dim=32, expert=ExpertConfig(width=32, depth=1, heads=2))).eval()


def test_sensitivity_is_zero_without_audio_and_positive_with_it():
    # Which phone rings changes the audio only (the RGB of the layouts is identical), so a policy that does not read
    # the audio gives the same chunks whichever phone rings.
    assert audio_sensitivity(_policy(("rgb/front", "state/ee")), seeds=[0], noises=2) < 1e-9
    assert audio_sensitivity(_policy(("audio/mics", "state/ee")), seeds=[0], noises=2) > 1e-6


def test_stage2_runs_on_tiny_settings_and_refuses_another_setup_in_the_same_folder(tmp_path, phone_demos, tiny_base,
                                                                                     monkeypatch):
    import json

    import pytest

    from ppsmm.diagnostics import stage2

    monkeypatch.setattr(stage2, "SENSITIVITY_SEEDS", range(2000, 2001))
    monkeypatch.setattr(stage2.audio_sensitivity, "__defaults__", (range(2000, 2001), 2, 3))
    args = ["--data", str(phone_demos), "--out", str(tmp_path / "s2"), "--steps", "2", "--variants", "lr3-aug",
            "--episodes", "2", "--base", str(tiny_base), "--set", "proxy.encoder_kwargs.rgb.freeze_backbone=true"]
    stage2.main(args)
    results = json.loads((tmp_path / "s2" / "results.json").read_text())
    assert results["lr3-aug"]["alone"]["episodes"] == 2 and results["lr3-aug"]["sensitivity"] >= 0
    assert any((phone_demos / "cache").glob("rgb-features-rgb-front-*.safetensors"))  # frozen: features cached
    with pytest.raises(ValueError, match="another setup"):
        stage2.main(args[:-1] + ["proxy.encoder_kwargs.rgb.freeze_backbone=false"])
