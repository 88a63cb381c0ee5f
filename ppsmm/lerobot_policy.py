"""`lerobot:PATH` as a `ChunkPolicy`: a policy folder written by `lerobot-train` (ACT, Diffusion, SmolVLA, the pi0
family: whatever `lerobot.policies.factory.get_policy_class` builds from its config's `type`), evaluated by
`ppsmm eval --policy lerobot:PATH` on the seeds every method uses (docs/lerobot.md, "Evaluating a lerobot policy
in our tasks"). Observations go through the policy's own saved preprocessor, actions through its postprocessor.

Chunks and lerobot's action queue. A lerobot policy acts through `select_action(batch)`, one action per control
step: ACT, SmolVLA, pi0 and Diffusion keep a queue of `n_action_steps` actions that one `predict_action_chunk`
refills when it runs empty. Under lerobot-eval an episode therefore plans at steps 0, E, 2E, ... (E =
`n_action_steps`) from the observation of that step, and runs the E queued actions in between. ppsmm's evaluation
queries a ChunkPolicy at exactly those steps when `execute_steps` = E, so the wrapper has horizon = execute_steps =
n_action_steps and fills each chunk with lerobot's own loop: `reset()`, then `select_action` E times on the chunk's
first observation (the first call plans and queues, the other E - 1 pop the queue), each action through the
postprocessor as lerobot-eval sends it. An episode is then the one lerobot-eval rolls out, and the policy's own
queue logic (its slicing to `n_action_steps`, Diffusion's observation stacking) is used, not re-implemented.
Two things cannot be mapped this way and are refused by name: ACT's temporal ensembling (`temporal_ensemble_coeff`:
it plans at every step and averages overlapping chunks, state that spans chunks) and an observation history
(`n_obs_steps > 1`, Diffusion's default 2: its queue holds the observations of the steps in between, which a
chunk policy never sees).

Randomness. Each episode of the batch is queried alone, under torch's RNG seeded from its row of the evaluation's
chunk noise (`ppsmm.evaluation.chunk_noise`: a function of the episode's seed and the chunk's index), so what a
policy draws itself (its initial noise, a DDPM scheduler's step noise) depends on the episode's seed and chunk only,
never on which episodes share the batch or on `--num-envs`. That costs B forward passes per chunk instead of one.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ppsmm.bases.lerobot_vla import (PROCESSOR_FILES, SCHEME, _check_pi_transformers, _tokenizer, _vlm_folder,
                                     check_folder, check_loaded, computes_in_bf16, lerobot_batch, parse_spec,
                                     saved_files)
from ppsmm.dataset_layout import IMAGES, feature_name, sensor_key
from ppsmm.envs import make_task
from ppsmm.policies import ChunkPolicy, Obs
from ppsmm.provenance import files_fingerprint
from ppsmm.specs import ActionSpec, SensorSpec, SpecError

POLICY_OPTIONS = ("vlm", "tokenizer")
"""`lerobot:PATH?vlm=DIR&tokenizer=DIR`: the offline assets of a VLA, as for `--base lerobot:PATH`."""
PI_TYPES = ("pi0", "pi05", "pi0_fast")
TRAIN_CONFIG = "train_config.json"
"""lerobot-train's `TrainPipelineConfig`, saved beside the policy in `pretrained_model/` (lerobot 0.4.4)."""
TRAINING_STEP = Path("training_state") / "training_step.json"
"""`{"step": N}`, beside `pretrained_model/` in the checkpoint's step folder (lerobot 0.4.4's `save_training_state`)."""


def is_lerobot_spec(text: str) -> bool:
    return text.startswith(SCHEME + ":")


def checkpoint_fingerprint(path: Path) -> str:
    """sha256 over the files lerobot's loaders read (config, weights, processors and their state): a retrained,
    reconfigured or renormalised checkpoint is another policy, one moved elsewhere is the same."""
    return files_fingerprint(path, [path / name for name in saved_files(path)])


def lerobot_shape(spec: SensorSpec) -> tuple[int, ...]:
    """A ppsmm sensor's shape as lerobot's feature declares it: cameras `(3, H, W)`, anything else as it is."""
    if spec.modality == "rgb":
        height, width, channels = spec.shape
        return (channels, height, width)
    return tuple(spec.shape)


def policy_inputs(input_features: Mapping[str, Any], task: str, task_specs: Mapping[str, SensorSpec],
                  spec: str) -> dict[str, SensorSpec]:
    """The task's sensors that feed the policy's input features, keyed by ppsmm key (`ppsmm.dataset_layout`).

    Raises:
        SpecError: one line naming a feature the task does not provide, or provides with another shape.
    """
    gives = sorted(feature_name(key) for key in task_specs)
    inputs = {}
    for feature, declared in input_features.items():
        if feature.startswith(f"{IMAGES}.empty_camera_"):
            continue  # SmolVLA's padding cameras, which it fills itself
        try:
            key = sensor_key(feature)
        except SpecError:
            raise SpecError(f"policy {spec!r}: input feature {feature!r} is not an observation of task {task!r}; it "
                            f"gives {gives}") from None
        if key not in task_specs:
            raise SpecError(f"policy {spec!r}: input feature {feature!r} is not an observation of task {task!r}; it "
                            f"gives {gives}")
        expected, actual = tuple(declared.shape), lerobot_shape(task_specs[key])
        if expected != actual:
            raise SpecError(f"policy {spec!r}: input feature {feature!r} expected shape {expected}, task {task!r} "
                            f"gives {actual} (check its --set options, e.g. image_size)")
        inputs[key] = task_specs[key]
    return inputs


def check_chunking(config: Any, spec: str) -> int:
    """`n_action_steps`, once the policy's action selection maps onto chunks (module docstring); else SpecError."""
    if getattr(config, "temporal_ensemble_coeff", None) is not None:
        raise SpecError(f"policy {spec!r}: temporal_ensemble_coeff={config.temporal_ensemble_coeff} plans at every "
                        "step and averages over chunks, which a chunk policy cannot reproduce; expected null (train "
                        "or load it with --policy.temporal_ensemble_coeff=null)")
    history = int(getattr(config, "n_obs_steps", 1))
    if history != 1:
        raise SpecError(f"policy {spec!r}: n_obs_steps={history} reads the observations of the steps between "
                        "plans, which a chunk policy never sees; expected 1 (train with --policy.n_obs_steps=1)")
    steps = int(getattr(config, "n_action_steps", 0) or 0)
    if steps < 1:
        raise SpecError(f"policy {spec!r}: expected n_action_steps >= 1 in its config.json, got {steps}")
    return steps


def row_seed(noise: torch.Tensor) -> int:
    """A 63-bit seed from one episode's chunk noise `(H, A)`: the same for the same seed and chunk."""
    data = noise.detach().cpu().to(torch.float32).contiguous().numpy().tobytes()
    return int.from_bytes(hashlib.sha256(data).digest()[:8], "little") & (2**63 - 1)


class LerobotPolicy(ChunkPolicy):
    """A lerobot policy checkpoint on a task: `act(obs {key: (B, ...)}, noise (B, E, A)) -> (B, E, A)` physical
    actions, E = the policy's `n_action_steps` (module docstring).

    Attributes:
        kind: lerobot's policy type (`act`, `diffusion`, `smolvla`, ...); `method` is `lerobot:<kind>`.
        folder, spec, fingerprint: the checkpoint, as given and as hashed (`checkpoint_fingerprint`).
        inputs: the task's sensors the policy reads, by ppsmm key.
    """

    def __init__(self, spec: str, folder: Path, policy: Any, preprocessor: Any, postprocessor: Any,
                 inputs: dict[str, SensorSpec], action_spec: ActionSpec, instruction: str, device: torch.device):
        self.spec, self.folder, self.policy = spec, folder, policy
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.inputs, self.action_spec, self.instruction = inputs, action_spec, instruction
        self.device = device
        self.kind = str(policy.config.type)
        self.bf16 = computes_in_bf16(policy.config)  # recorded as the evaluation's precision
        self.method = f"{SCHEME}:{self.kind}"
        self.fingerprint = checkpoint_fingerprint(folder)

    def record(self) -> dict[str, Any]:
        """What the evaluation JSON says about the checkpoint (its fingerprint is also the key's `run`)."""
        return {"policy": {"spec": self.spec, "path": str(self.folder), "type": self.kind,
                           "fingerprint": self.fingerprint, "n_action_steps": self.action_spec.execute_steps,
                           "inputs": [feature_name(key) for key in self.inputs]}}

    def trainable_parameters(self) -> int:
        """Parameters the policy's training updates (those its config leaves unfrozen: SmolVLA's VLM is not)."""
        return sum(p.numel() for p in self.policy.parameters() if p.requires_grad)

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        return np.stack([self._chunk({k: obs[k][b:b + 1] for k in self.inputs}, noise[b]) for b in range(len(noise))])

    def _chunk(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        """One episode's chunk `(E, A)`: lerobot's `select_action` loop on its first observation (module docstring)."""
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(row_seed(noise))
            self.policy.reset()
            batch = self.preprocessor(lerobot_batch(obs, [self.instruction], self.inputs))
            actions = [self.postprocessor(self.policy.select_action(dict(batch)))
                       for _ in range(self.action_spec.execute_steps)]
        chunk = torch.stack([a.reshape(-1) for a in actions]).to("cpu", torch.float32)
        if chunk.shape[-1] != self.action_spec.dim:
            raise SpecError(f"policy {self.spec!r}: an action of dimension {chunk.shape[-1]} came out of its "
                            f"postprocessor; expected {self.action_spec.dim}")
        return chunk.numpy()


def load_lerobot_policy(spec: str, task: str, task_specs: Mapping[str, SensorSpec], task_action: ActionSpec,
                        instruction: str, device: torch.device | str = "cpu") -> LerobotPolicy:
    """The lerobot checkpoint `spec` (`lerobot:PATH[?vlm=DIR&tokenizer=DIR]`) on `task` (its sensor specs, action
    spec and instruction), on `device`, offline. Everything that can be refused from `config.json` alone (its
    chunking, its inputs against the task's observations, its action dimension) is refused before the weights load.
    """
    from draccus.utils import DraccusException
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path, options = parse_spec(spec, POLICY_OPTIONS, what="policy")
    check_folder(spec, path, what="policy")
    device = torch.device(device)
    try:
        config = PreTrainedConfig.from_pretrained(path)
    except (DraccusException, NotImplementedError, ValueError, TypeError) as err:  # its config classes' checks
        raise SpecError(f"policy {spec!r}: lerobot refuses its config.json: {err.__cause__ or err}") from None
    steps = check_chunking(config, spec)
    inputs = policy_inputs(config.input_features, task, task_specs, spec)
    dim = int(config.output_features["action"].shape[0])
    if dim != task_action.dim:
        raise SpecError(f"policy {spec!r}: its action has dimension {dim}, task {task!r} takes {task_action.dim}")
    config.device = str(device)
    pre_overrides = _offline_assets(spec, path, config, options)
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    check_loaded(spec, path, policy)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(path),
        preprocessor_overrides={**pre_overrides, **_device_override(path, PROCESSOR_FILES[0], str(device))},
        postprocessor_overrides=_device_override(path, PROCESSOR_FILES[1], "cpu"))
    action_spec = ActionSpec(dim=dim, horizon=steps, execute_steps=steps, control_hz=task_action.control_hz)
    return LerobotPolicy(spec, path, policy, pre, post, inputs, action_spec, instruction, device)


def load_for_task(spec: str, task: str, overrides: Mapping[str, Any],
                  device: torch.device | str = "cpu") -> LerobotPolicy:
    """`load_lerobot_policy` on registered `task` built with `overrides` (its sensors, action and instruction)."""
    env = make_task(task, **overrides)
    try:
        return load_lerobot_policy(spec, task, env.sensor_specs, env.action_spec, env.instruction, device)
    finally:
        env.close()


def policy_type(path: Path) -> str:
    """lerobot's policy type (`act`, `diffusion`, `smolvla`, ...) as the checkpoint's `config.json` names it."""
    return str(_json_file(path / "config.json").get("type"))


def training_record(path: Path) -> dict[str, Any]:
    """What lerobot-train left about the training of the checkpoint `path` (a `pretrained_model` folder): `step`,
    the step it was saved at (`../training_state/training_step.json`), and the configured `steps`, `batch_size`
    and `dataset` (`train_config.json`); None where the file is absent (a policy saved with `save_pretrained`
    alone). `seconds` is always None: lerobot 0.4.4 records no training wall time in a checkpoint (its train
    config holds the configuration, `training_state/` the optimizer, scheduler, RNG state and step), and a time is
    not guessed from file dates."""
    config = _json_file(path / TRAIN_CONFIG) if (path / TRAIN_CONFIG).is_file() else {}
    step_file = path.parent / TRAINING_STEP
    step = _json_file(step_file).get("step") if step_file.is_file() else None
    dataset = config.get("dataset") or {}
    record = {"step": _count(step, step_file, "step"),
              "steps": _count(config.get("steps"), path / TRAIN_CONFIG, "steps"),
              "batch_size": _count(config.get("batch_size"), path / TRAIN_CONFIG, "batch_size"),
              "dataset": dataset.get("repo_id") if isinstance(dataset, dict) else None, "seconds": None}
    if record["dataset"] is not None and not isinstance(record["dataset"], str):
        raise SpecError(f"{path / TRAIN_CONFIG}: expected dataset.repo_id a string, got {record['dataset']!r}")
    return record


def _count(value: Any, where: Path, key: str) -> int | None:
    if value is not None and (type(value) is not int or value < 0):
        raise SpecError(f"{where}: expected {key} an integer >= 0, got {value!r}")
    return value


def _json_file(path: Path) -> dict[str, Any]:
    """A JSON object file of a checkpoint, or a one-line SpecError naming it."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise SpecError(f"{path}: expected a JSON file lerobot wrote, got {type(err).__name__}: {err}") from None
    if not isinstance(value, dict):
        raise SpecError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def _offline_assets(spec: str, path: Path, config: Any, options: dict[str, str]) -> dict[str, Any]:
    """What a VLA would download, from local folders (as `--base lerobot:PATH` finds them): SmolVLA's VLM config,
    the tokenizer its preprocessor names; pi0's patched transformers are checked. Returns preprocessor overrides."""
    if config.type == "smolvla":
        config.vlm_model_name = _vlm_folder(spec, config, options)
        config.load_vlm_weights = False  # model.safetensors holds the whole network, VLM included
    if config.type in PI_TYPES:
        _check_pi_transformers(spec, config.type)
    steps = json.loads((path / PROCESSOR_FILES[0]).read_text())["steps"]
    if any(s.get("registry_name") == "tokenizer_processor" for s in steps):
        return {"tokenizer_processor": {"tokenizer": _tokenizer(spec, path, config.type, options)}}
    return {}


def _device_override(path: Path, name: str, device: str) -> dict[str, Any]:
    """`{"device_processor": {"device": device}}` where the saved pipeline has that step (lerobot refuses an override
    of a step it does not hold)."""
    steps = json.loads((path / name).read_text())["steps"]
    has = any(s.get("registry_name") == "device_processor" for s in steps)
    return {"device_processor": {"device": device}} if has else {}
