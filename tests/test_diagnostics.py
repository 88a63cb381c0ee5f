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
