"""`LerobotBase`: a flow-matching VLA saved by lerobot (SmolVLA; pi0 / pi0.5 code path) as a query-only base.

Spec: `lerobot:PATH[?vlm=DIR&tokenizer=DIR&device=cpu&hz=15]`, PATH a folder lerobot wrote with `save_pretrained`
(config.json, model.safetensors) plus its processors (policy_preprocessor.json, policy_postprocessor.json and the
normaliser state files they name). Nothing is downloaded: `vlm` is a local copy of SmolVLA's VLM repository
(config and processor files; SmolVLA builds its backbone from them, its weights come from model.safetensors), and
`tokenizer` a local tokenizer folder (pi0 / pi0.5: PaliGemma's; SmolVLA: defaults to `vlm`).

Flow convention, read off lerobot 0.4.4 (`VLAFlowMatching.forward/sample_actions` in smolvla/modeling_smolvla.py,
`PI0Pytorch.forward/sample_actions` in pi0/modeling_pi0.py, the same in pi05): training noises
`x_t = t * noise + (1 - t) * actions` and regresses `u_t = noise - actions`; sampling starts at t = 1 (noise) and
takes `num_steps` (SmolVLA) / `num_inference_steps` (pi0) Euler steps `x <- x + dt * v` with dt = -1/K down to t = 0.
ppsmm's path is `x_k = k * eps + (1 - k) * a` with target `eps - a`, sampled with K Euler steps from k = 1 to 0
(ppsmm/flow.py). Both are the same ODE: k = t, v_ppsmm = v_lerobot, no sign flip and no time rescaling; K is the
policy's own step count. `tests/test_lerobot_base.py` checks it by reproducing lerobot's own sampler.

Padded action dimensions: lerobot pads actions to `max_action_dim` and its own sampler also integrates the padding.
ppsmm's flow runs on the task's A dimensions only and a velocity query is stateless, so every query feeds the
padded dimensions as 0 (the clean value lerobot trains them towards) and returns the first A dimensions.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import parse_qsl

import numpy as np
import torch
import torch.nn.functional as F

from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.bases.lerobot_adapters import ADAPTERS
from ppsmm.bases.local import weights_sha256
from ppsmm.dataset_layout import IMAGES, feature_name, sensor_key
from ppsmm.registry import BASES
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec, SpecError

SCHEME = "lerobot"
OPTIONS = ("vlm", "tokenizer", "device", "hz")
MODEL_FILES = ("config.json", "model.safetensors")
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
SMOLVLM = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
VLM_FILES = "config.json, processor_config.json, preprocessor_config.json, tokenizer.json, tokenizer_config.json"
TOKENIZER_FILES = "tokenizer_config.json, special_tokens_map.json and tokenizer.json (or tokenizer.model)"
AFFINE_MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10")
"""lerobot's action (un)normalisations; each is `x * scale + offset` per dimension (its normalize_processor.py)."""


def parse_spec(spec: str, options_known: Sequence[str] = OPTIONS, what: str = "base") -> tuple[Path, dict[str, str]]:
    """`"lerobot:PATH?vlm=DIR" -> (PATH, {"vlm": DIR})`; unknown options raise naming the known ones. `what` names
    the spec in messages (`base`, or `policy` for `ppsmm eval --policy`)."""
    if not spec.startswith(SCHEME + ":"):
        raise ValueError(f"{what} {spec!r}: expected {SCHEME}:PATH")
    path, _, query = spec[len(SCHEME) + 1:].partition("?")
    options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    unknown = sorted(set(options) - set(options_known))
    if unknown:
        raise ValueError(f"{what} {spec!r}: unknown option(s) {unknown}; expected some of {list(options_known)}")
    if not path:
        raise ValueError(f"{what} {spec!r}: expected {SCHEME}:PATH, a folder saved by lerobot, got no PATH")
    return Path(path), options


def saved_files(path: Path) -> list[str]:
    """The files of a folder lerobot saved that its loaders read: config, weights, processors and the state files
    the processors name (those that exist, in that order)."""
    needed = list(MODEL_FILES + PROCESSOR_FILES)
    for name in PROCESSOR_FILES:
        if (path / name).is_file():
            needed += [s["state_file"] for s in json.loads((path / name).read_text())["steps"] if "state_file" in s]
    return needed


def check_folder(spec: str, path: Path, what: str = "base") -> None:
    """A one-line FileNotFoundError naming every file lerobot's loaders will need that PATH lacks."""
    if not path.is_dir():
        raise FileNotFoundError(f"{what} {spec!r}: expected a folder saved by lerobot, got no such folder "
                                f"{str(path)!r}")
    missing = [name for name in saved_files(path) if not (path / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{what} {spec!r}: {str(path)!r} lacks {', '.join(missing)} (lerobot writes them "
                                "with the policy's and its processors' save_pretrained)")


# ----- per-policy prefix (encode once) and action-expert step (every velocity query)

# ----- offline assets

def _check_pi_transformers(spec: str, kind: str) -> None:
    """lerobot's pi0 / pi0.5 refuse stock transformers; say so in one line before lerobot's longer error."""
    import transformers

    try:
        from transformers.models.siglip import check  # noqa: F401  (only the patched transformers has it)
    except ImportError:
        raise ImportError(f"base {spec!r}: lerobot's {kind} needs the patched transformers its pi0 install "
                          f"instructions name (it provides transformers.models.siglip.check); the installed "
                          f"transformers {transformers.__version__} lacks it") from None


def local_folder(name: str) -> str | None:
    """`name` as a local folder: itself if it is one, else its snapshot in the Hugging Face cache; None if neither.

    lerobot's loaders get the folder, never the hub name, so they cannot reach for the network.
    """
    if Path(name).is_dir():
        return name
    from huggingface_hub import snapshot_download

    try:
        return snapshot_download(name, local_files_only=True)
    except (OSError, ValueError):  # not cached (LocalEntryNotFoundError) or not a hub name (HFValidationError)
        return None


def _vlm_folder(spec: str, config, options: dict[str, str]) -> str:
    """SmolVLA constructs its backbone from `vlm_model_name` (config + processor): a local folder, never a download."""
    try:
        import num2words  # noqa: F401  (transformers' SmolVLMProcessor refuses to start without it)
    except ImportError:
        raise ImportError(f"base {spec!r}: SmolVLA's processor (transformers SmolVLMProcessor) needs the num2words "
                          "package (part of lerobot[smolvla]); install num2words") from None
    name = options.get("vlm", config.vlm_model_name)
    folder = local_folder(name)
    if folder is None:
        raise FileNotFoundError(f"base {spec!r}: SmolVLA builds its VLM from {name!r}, not available offline; give "
                                f"a local copy of {SMOLVLM} as ?vlm=DIR, DIR holding {VLM_FILES} (no weights needed)")
    return folder


def _tokenizer(spec: str, path: Path, kind: str, options: dict[str, str]):
    """The tokenizer the saved preprocessor names, loaded from `?tokenizer=DIR` (or `?vlm=DIR`) or the local cache."""
    from transformers import AutoTokenizer

    steps = json.loads((path / PROCESSOR_FILES[0]).read_text())["steps"]
    saved = [s["config"].get("tokenizer_name") for s in steps if s["registry_name"] == "tokenizer_processor"]
    if not saved:
        raise SpecError(f"base {spec!r}: {PROCESSOR_FILES[0]} has no tokenizer_processor step; {kind} reads the "
                        "instruction as tokens, so the preprocessor lerobot saved with it is needed")
    name = options.get("tokenizer", options.get("vlm", saved[0]))
    folder = local_folder(name)
    if folder is None:
        raise FileNotFoundError(f"base {spec!r}: {kind} tokenizes the instruction with {name!r}, not available "
                                f"offline; give a local copy as ?tokenizer=DIR, DIR holding {TOKENIZER_FILES}")
    return AutoTokenizer.from_pretrained(folder, local_files_only=True)


# ----- normalisation

def affine_action_map(postprocessor, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """`(mean, std)` `(A,)` with `physical = x * std + mean`, read off lerobot's own postprocessor by probing it.

    Raises SpecError when a step or mode of the postprocessor is not an affine map of the action.
    """
    from lerobot.processor import DeviceProcessorStep, UnnormalizerProcessorStep
    from lerobot.configs.types import FeatureType

    for step in postprocessor.steps:
        if not isinstance(step, (UnnormalizerProcessorStep, DeviceProcessorStep)):
            raise SpecError(f"lerobot postprocessor step {type(step).__name__}: ppsmm expresses the action "
                            "normalisation as an affine map; expected only unnormalizer and device steps")
        mode = step.norm_map.get(FeatureType.ACTION) if isinstance(step, UnnormalizerProcessorStep) else None
        if mode is not None and mode.value not in AFFINE_MODES:
            raise SpecError(f"lerobot action normalisation {mode.value!r} is not affine; expected one of "
                            f"{list(AFFINE_MODES)}")
    probe = torch.cat([torch.zeros(1, dim), torch.ones(1, dim), torch.randn(1, dim)])
    out = postprocessor(probe.clone()).float()
    mean, std = out[0], out[1] - out[0]
    if not torch.allclose(out[2], probe[2] * std + mean, rtol=1e-5, atol=1e-5):
        raise SpecError("lerobot postprocessor: the action map is not affine (probe mismatch)")
    return mean.numpy(), std.numpy()


# ----- the base

@BASES.register("lerobot")
class LerobotBase(BasePolicy):
    """A lerobot flow-matching VLA (its config `type` picks the adapter) queried for velocities.

    Observations use ppsmm's keys (`rgb/<camera>`, `state/ee`, ...), mapped to lerobot features by
    `ppsmm.dataset_layout`; cameras are uint8 `(B, H, W, 3)`. Precision is the checkpoint's own (lerobot's config
    `dtype`), recorded as `bf16`; `make_base` refuses a `--precision` other than that one or auto.
    """

    schemes = (SCHEME,)
    # Its precision is the checkpoint's, whatever --precision says: recorded as such, another one refused.
    serves_own_precision = True
    precision_owner = "the checkpoint (lerobot's config `dtype`; float32 where it has none, as SmolVLA)"
    precision_remedy = ""

    def __init__(self, spec: str):
        self.source = spec
        # `folder`, not `path`: lora-mm takes a base with `path` for a ppsmm checkpoint whose weights it can adapt.
        self.folder, options = parse_spec(spec)
        check_folder(spec, self.folder)
        self.device = torch.device(options.get("device", "cpu"))
        self.policy, self.preprocessor, postprocessor = _load(spec, self.folder, options, self.device)
        config = self.policy.config
        self.kind = config.type
        self.bf16 = computes_in_bf16(config)
        self.adapter = ADAPTERS[self.kind]
        self.max_action_dim = int(config.max_action_dim)
        dim = int(config.output_features["action"].shape[0])
        hz = float(options.get("hz", 15.0))
        self.action_spec = ActionSpec(dim=dim, horizon=int(config.chunk_size),
                                      execute_steps=int(config.n_action_steps), control_hz=hz)
        self.schedule = FlowSchedule("linear", int(getattr(config, self.adapter.steps_field)))
        self.sensor_specs = sensor_specs(config.input_features, hz)
        self.action_mean, self.action_std = affine_action_map(postprocessor, dim)
        self._fingerprint = weights_sha256(self.folder / "model.safetensors")

    @classmethod
    def from_spec(cls, spec: str, bf16: bool = False) -> "LerobotBase":
        return cls(spec)

    def fingerprint(self) -> str:
        """Hex sha256 of `model.safetensors` as loaded."""
        return self._fingerprint

    @torch.no_grad()
    def encode(self, obs: Mapping[str, np.ndarray | torch.Tensor], instruction: Sequence[str]) -> Context:
        """Normalise and tokenize with lerobot's saved preprocessor, then run the VLM prefix once (its KV cache)."""
        batch = self.preprocessor(lerobot_batch(obs, instruction, self.sensor_specs))
        return {**self.adapter.prefix(self.policy, batch), "batch_size": len(instruction)}

    @torch.no_grad()
    def velocity_from(self, x: torch.Tensor, k: torch.Tensor, context: Context) -> torch.Tensor:
        """`v (B, H, A)` from the policy's own denoising step at lerobot time t = k (same convention, see top)."""
        expected = (context["batch_size"], self.action_spec.horizon, self.action_spec.dim)
        if tuple(x.shape) != expected:
            raise SpecError(f"lerobot base: x must be (B={expected[0]}, {expected[1]}, {expected[2]}), "
                            f"got {tuple(x.shape)}")
        padded = F.pad(x.to(self.device, torch.float32), (0, self.max_action_dim - self.action_spec.dim))
        t = k.to(self.device, torch.float32).reshape(-1).expand(x.shape[0])
        v = self.adapter.step(self.policy, context, padded, t)
        return v[..., :self.action_spec.dim].float().to(x.device)


def computes_in_bf16(config) -> bool:
    """Whether a lerobot policy config computes in bf16: its `dtype` (pi0 / pi0.5 cast their weights to it); a
    config without one (SmolVLA, ACT, Diffusion) computes in float32."""
    return getattr(config, "dtype", "float32") == "bfloat16"


def sensor_specs(input_features: Mapping[str, Any], hz: float) -> dict[str, SensorSpec]:
    """ppsmm sensor specs of a lerobot config's inputs; the empty cameras lerobot adds itself are left out."""
    specs = {}
    for feature, spec in input_features.items():
        if feature.startswith(f"{IMAGES}.empty_camera_"):
            continue
        if spec.type.value == "VISUAL":
            channels, height, width = spec.shape
            specs[sensor_key(feature)] = SensorSpec("rgb", (height, width, channels), "uint8", hz)
        else:
            key = sensor_key(feature)
            specs[key] = SensorSpec(key.split("/", 1)[0], tuple(spec.shape), "float32", hz)
    return specs


def lerobot_batch(obs: Mapping[str, Any], instruction: Sequence[str], specs: Mapping[str, SensorSpec]) -> dict:
    """ppsmm's `{key: (B, ...)}` as a lerobot batch: cameras `(B, 3, H, W)` float in [0, 1], like its datasets."""
    missing = [key for key in specs if key not in obs]
    if missing:
        raise SpecError(f"lerobot base: observation lacks {missing}; it has {sorted(obs)}")
    batch: dict[str, Any] = {"task": list(instruction)}
    for key, spec in specs.items():
        value = obs[key] if isinstance(obs[key], torch.Tensor) else torch.from_numpy(np.asarray(obs[key]))
        if len(value) != len(instruction):
            raise SpecError(f"lerobot base: {len(instruction)} instructions for {len(value)} observations of {key!r}")
        if spec.modality == "rgb" and value.dtype == torch.uint8:
            # (B, 3, H, W) in [0, 1], contiguous, as lerobot's datasets and lerobot-eval's preprocess_observation
            # give cameras (a strided view takes other convolution kernels: last-bit differences)
            value = value.permute(0, 3, 1, 2).contiguous() / 255.0
        batch[feature_name(key)] = value.float()
    return batch


def _load(spec: str, path: Path, options: dict[str, str], device: torch.device):
    """lerobot's policy and processors from PATH, offline; the assets it would download come from `options`."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(path)
    if config.type not in ADAPTERS:
        raise SpecError(f"base {spec!r}: lerobot policy type {config.type!r} is not a supported flow-matching VLA; "
                        f"expected one of {sorted(ADAPTERS)}")
    if config.type == "smolvla":
        config.vlm_model_name = _vlm_folder(spec, config, options)
        config.load_vlm_weights = False  # model.safetensors holds the whole network, VLM included
        for name, bad in (("adapt_to_pi_aloha", config.adapt_to_pi_aloha), ("use_cache", not config.use_cache),
                          ("n_obs_steps", config.n_obs_steps != 1)):
            if bad:
                raise SpecError(f"base {spec!r}: SmolVLA with {name}={getattr(config, name)!r} is not supported "
                                "(a non-affine action map, no prefix cache, or observation history)")
    else:
        _check_pi_transformers(spec, config.type)
    config.device = str(device)
    tokenizer = _tokenizer(spec, path, config.type, options)
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    check_loaded(spec, path, policy)
    policy.to(device).eval()
    for p in policy.parameters():
        p.requires_grad_(False)
    pre, post = make_pre_post_processors(config, pretrained_path=str(path),
                                         preprocessor_overrides={"tokenizer_processor": {"tokenizer": tokenizer},
                                                                 "device_processor": {"device": str(device)}},
                                         postprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


def check_loaded(spec: str, path: Path, policy) -> None:
    """lerobot's pi0 loader returns a randomly initialised model when reading the weights fails; compare some
    stored tensors with the model's so that never passes silently (keys lerobot renames on load are skipped)."""
    from safetensors import safe_open

    state = policy.state_dict()
    with safe_open(str(path / "model.safetensors"), framework="pt") as f:
        names = [n for n in sorted(f.keys()) if n in state or "model." + n in state]
        if not names:
            raise SpecError(f"base {spec!r}: no weight of model.safetensors names a parameter of lerobot's "
                            f"{policy.config.type} policy")
        for name in {names[0], names[len(names) // 2], names[-1]}:
            ours = state[name] if name in state else state["model." + name]
            if not torch.equal(ours.cpu(), f.get_tensor(name).to(ours.dtype)):
                raise SpecError(f"base {spec!r}: weight {name!r} of model.safetensors was not loaded into lerobot's "
                                f"{policy.config.type} policy")
