"""Observation validation, encoder selection (key beats modality, plugins) and the fused token sequence."""
from __future__ import annotations

import inspect
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import encoders  # noqa: F401  (registers the built-in encoders)
from encoders.pointcloud import PointCloudEncoder
from encoders.rgb import RGBEncoder
from ppsmm import ENCODERS, SensorEncoder
from ppsmm.fusion import DEFAULT_ENCODERS, ObservationEncoder, to_tensors, validate_observation
from ppsmm.specs import SensorSpec, SpecError

torch.set_num_threads(1)

# Small versions of the team's conventions (docs/design.md section 3), so every test stays fast.
SPECS = {
    "rgb/front": SensorSpec("rgb", (64, 64, 3), "uint8", 15.0),
    "rgb/wrist": SensorSpec("rgb", (64, 64, 3), "uint8", 15.0),
    "pointcloud/front": SensorSpec("pointcloud", (128, 3), "float32", 15.0),
    "audio/mics": SensorSpec("audio", (2, 1600), "float32", 16000.0),
    "state/ee": SensorSpec("state", (4,), "float32", 15.0),
}


def fake_obs(batch: int | None = 2, seed: int = 0, specs: dict[str, SensorSpec] = SPECS) -> dict[str, np.ndarray]:
    """Valid numpy observations; `batch=None` gives one unbatched frame."""
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    out = {}
    for key, spec in specs.items():
        shape = lead + spec.shape
        out[key] = (rng.integers(0, 256, shape) if spec.dtype == "uint8" else 0.1 * rng.standard_normal(shape))
        out[key] = out[key].astype(spec.dtype)
    return out


class MySensorEncoder(SensorEncoder):
    """The docs/design.md section 3 plugin example, registered temporarily by the tests that need it."""

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128):
        super().__init__(input_shape, out_dim)
        self.net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(math.prod(input_shape), out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, *input_shape) -> (B, out_dim)
        return self.net(x)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_valid_observation_passes_and_extra_keys_are_ignored(as_tensor):
    obs = fake_obs()
    obs["depth/front"] = np.zeros((2, 3), np.float32)  # not in the specs: ignored
    validate_observation(to_tensors(obs) if as_tensor else obs, SPECS, batched=True)
    validate_observation(fake_obs(batch=None), SPECS, batched=False)


def test_missing_key_names_key_and_expectation():
    obs = fake_obs()
    del obs["pointcloud/front"]
    with pytest.raises(SpecError, match=re.escape("'pointcloud/front': expected pointcloud (B, 128, 3) float32")):
        validate_observation(obs, SPECS, batched=True)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_wrong_shape_names_key_expected_and_actual(as_tensor):
    obs = fake_obs()
    obs["rgb/wrist"] = np.zeros((2, 64, 64, 4), np.uint8)
    obs = to_tensors(obs) if as_tensor else obs
    with pytest.raises(SpecError, match=re.escape("obs['rgb/wrist']: expected shape (B, 64, 64, 3), got (2, 64, 64, 4)")):
        validate_observation(obs, SPECS, batched=True)
    with pytest.raises(SpecError, match=re.escape("obs['state/ee']: expected shape (4,), got (2, 4)")):
        validate_observation(fake_obs(), {"state/ee": SPECS["state/ee"]}, batched=False)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_wrong_dtype_names_key_expected_and_actual(as_tensor):
    obs = fake_obs()
    obs["rgb/front"] = obs["rgb/front"].astype(np.float32)
    obs = to_tensors(obs) if as_tensor else obs
    with pytest.raises(SpecError, match=re.escape("obs['rgb/front']: expected dtype uint8, got float32")):
        validate_observation(obs, SPECS, batched=True)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("as_tensor", [False, True])
def test_non_finite_names_key(bad, as_tensor):
    obs = fake_obs()
    obs["audio/mics"][1, 0, 17] = bad
    obs = to_tensors(obs) if as_tensor else obs
    with pytest.raises(SpecError, match=re.escape("obs['audio/mics']: expected finite values, got 1 NaN/Inf of 6400")):
        validate_observation(obs, SPECS, batched=True)


def test_inconsistent_batch_and_non_array_raise():
    obs = fake_obs()
    obs["state/ee"] = obs["state/ee"][:1]
    with pytest.raises(SpecError, match="state/ee.*expected batch size 2"):
        validate_observation(obs, SPECS, batched=True)
    with pytest.raises(SpecError, match="state/ee.*numpy array or torch tensor, got list"):
        validate_observation({"state/ee": [0.0] * 4}, {"state/ee": SPECS["state/ee"]}, batched=False)


def test_to_tensors_keeps_dtype_and_values():
    obs = fake_obs()
    tensors = to_tensors(obs, "cpu", keys=["rgb/front", "state/ee"])
    assert set(tensors) == {"rgb/front", "state/ee"} and tensors["rgb/front"].dtype == torch.uint8
    np.testing.assert_array_equal(tensors["state/ee"].numpy(), obs["state/ee"])
    with pytest.raises(SpecError, match="missing 'rgb/side'"):
        to_tensors(obs, keys=["rgb/side"])


def test_default_encoder_fuses_every_mapped_sensor():
    torch.manual_seed(0)
    fusion = ObservationEncoder(SPECS, token_dim=32, encoder_kwargs={"rgb": {"tokens": True}})
    assert fusion.keys == sorted(SPECS) and fusion.encoder_names == {k: k.split("/")[0] for k in SPECS}
    assert fusion.token_count == 16 + 16 + 1 + 1 + 1 and fusion.output_shape == (35, 32)
    assert fusion.token_layout["rgb/front"] == (2, 16)  # audio/mics, pointcloud/front come first (sorted keys)
    tokens = fusion(to_tensors(fake_obs(batch=3)))
    assert tokens.shape == (3, 35, 32) and torch.isfinite(tokens).all()
    tokens.square().mean().backward()
    assert all(p.grad is not None for p in fusion.parameters())


def test_key_embedding_tells_identical_sensors_apart():
    torch.manual_seed(0)
    fusion = ObservationEncoder(SPECS, keys=["rgb/front", "rgb/wrist"], token_dim=16)
    fusion.encoders["rgb/wrist"].load_state_dict(fusion.encoders["rgb/front"].state_dict())
    obs = to_tensors(fake_obs())
    obs["rgb/wrist"] = obs["rgb/front"]
    tokens = fusion(obs)
    assert not torch.allclose(tokens[:, 0], tokens[:, 1])
    torch.testing.assert_close(tokens[:, 0] - tokens[:, 1], (fusion.key_embedding[0] - fusion.key_embedding[1])
                               .expand(2, -1))


def test_key_specific_entries_win_over_modality_defaults():
    specs = {**SPECS, "pointcloud/side": SensorSpec("pointcloud", (64, 6), "float32", 15.0)}
    with ENCODERS.temporary("flat_test", MySensorEncoder):
        fusion = ObservationEncoder(
            specs, encoders={**DEFAULT_ENCODERS, "pointcloud/side": "flat_test"}, token_dim=8,
            encoder_kwargs={"rgb": {"tokens": True}, "rgb/wrist": {"tokens": False}})
        tokens = fusion(to_tensors(fake_obs(specs=specs)))
    assert type(fusion.encoders["pointcloud/side"]) is MySensorEncoder
    assert type(fusion.encoders["pointcloud/front"]) is PointCloudEncoder
    assert fusion.encoders["rgb/front"].tokens and not fusion.encoders["rgb/wrist"].tokens
    assert tokens.shape == (2, 1 + 1 + 1 + 16 + 1 + 1, 8)
    assert "flat_test" not in ENCODERS  # the temporary registration is gone


def test_plugin_encoder_selected_by_modality():
    with ENCODERS.temporary("my_sensor", MySensorEncoder):
        fusion = ObservationEncoder(SPECS, encoders={"rgb": "rgb", "pointcloud": "my_sensor"}, token_dim=24)
        tokens = fusion(to_tensors(fake_obs()))
    assert fusion.keys == ["pointcloud/front", "rgb/front", "rgb/wrist"]
    assert isinstance(fusion.encoders["pointcloud/front"], MySensorEncoder) and tokens.shape == (2, 3, 24)


def test_projection_when_encoder_width_differs():
    fusion = ObservationEncoder(SPECS, keys=["state/ee"], token_dim=16, encoder_kwargs={"state": {"out_dim": 40}})
    assert isinstance(fusion.projections["state/ee"], torch.nn.Linear)
    assert fusion(to_tensors(fake_obs())).shape == (2, 1, 16)


def test_forward_validates_and_names_the_key():
    fusion = ObservationEncoder(SPECS, keys=["rgb/front", "state/ee"], token_dim=16)
    obs = to_tensors(fake_obs())
    obs["state/ee"] = obs["state/ee"].double()
    with pytest.raises(SpecError, match=re.escape("obs['state/ee']: expected dtype float32, got float64")):
        fusion(obs)
    del obs["state/ee"]
    with pytest.raises(SpecError, match="missing 'state/ee'"):
        fusion(obs)


def test_bad_configuration_raises():
    with pytest.raises(SpecError, match=re.escape("'depth/front' is not a sensor of the task")):
        ObservationEncoder(SPECS, keys=["depth/front"])
    with pytest.raises(SpecError, match="no encoder for 'audio/mics'"):
        ObservationEncoder(SPECS, encoders={"rgb": "rgb"}, keys=["audio/mics"])
    with pytest.raises(SpecError, match="no sensor in specs"):
        ObservationEncoder(SPECS, encoders={"depth": "rgb"})
    with pytest.raises(KeyError, match="did you mean 'pointcloud'"):
        ObservationEncoder(SPECS, encoders={"pointcloud": "pointclod"})


# The same class as a user's module: registered on import, the way docs/design.md section 3 writes it.
PLUGIN_MODULE = """
import inspect
import math

import torch

from ppsmm import ENCODERS, SensorEncoder


@ENCODERS.register("my_sensor")
""" + inspect.getsource(MySensorEncoder)

PLUGIN_SCRIPT = '''
import torch
from ppsmm.fusion import DEFAULT_ENCODERS, ObservationEncoder
from ppsmm.plugins import load_plugins
from ppsmm.specs import SensorSpec
load_plugins(["my_ppsmm_plugin"])
import encoders  # the built-ins, as load_builtins() would (without importing the tasks package)
specs = {"pointcloud/front": SensorSpec("pointcloud", (128, 3), "float32", 15.0),
         "rgb/front": SensorSpec("rgb", (64, 64, 3), "uint8", 15.0)}
fusion = ObservationEncoder(specs, encoders={**DEFAULT_ENCODERS, "pointcloud": "my_sensor"}, token_dim=32)
obs = {"pointcloud/front": torch.rand(4, 128, 3), "rgb/front": torch.zeros(4, 64, 64, 3, dtype=torch.uint8)}
print(type(fusion.encoders["pointcloud/front"]).__name__, tuple(fusion(obs).shape))
'''


@pytest.mark.slow  # a fresh interpreter (to leave this process's registry untouched): ~2.5 s, mostly torch import
def test_design_md_plugin_through_load_plugins(tmp_path: Path):
    """The docs/design.md section 3 example as a user module, loaded the way `--plugin` loads it."""
    (tmp_path / "my_ppsmm_plugin.py").write_text(PLUGIN_MODULE)
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(root)]), "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", PLUGIN_SCRIPT], env=env, cwd=root, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["MySensorEncoder", "(4,", "2,", "32)"]
