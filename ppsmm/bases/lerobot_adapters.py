"""How each lerobot flow-matching policy type (SmolVLA, pi0, pi0.5) runs its vision-language prefix once per chunk
and its action expert's denoising step per velocity query, following lerobot 0.4.4's own `sample_actions`
(`ppsmm.bases.lerobot_vla` wraps them as a base). lerobot is imported inside the functions only."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Callable

import torch


@dataclass(frozen=True)
class Adapter:
    """How one lerobot policy type runs its prefix once and its denoising step per query.

    prefix(policy, batch) -> context dict; step(policy, context, x (B, H, max_action_dim), t (B,)) -> v, same shape.
    """

    steps_field: str
    prefix: Callable[[Any, dict], dict]
    step: Callable[[Any, dict, torch.Tensor, torch.Tensor], torch.Tensor]


def _lang(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    return batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]


def _smolvla_prefix(policy, batch: dict) -> dict:
    """As `VLAFlowMatching.sample_actions` up to the denoising loop: the state is part of SmolVLA's prefix."""
    from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks

    model = policy.model
    images, img_masks = policy.prepare_images(batch)
    embs, pad, att = model.embed_prefix(images, img_masks, *_lang(batch), state=policy.prepare_state(batch))
    _, cache = model.vlm_with_expert.forward(attention_mask=make_att_2d_masks(pad, att),
                                             position_ids=torch.cumsum(pad, dim=1) - 1, past_key_values=None,
                                             inputs_embeds=[embs, None], use_cache=True, fill_kv_cache=True)
    return {"prefix_pad_masks": pad, "past_key_values": cache}


def _smolvla_step(policy, ctx: dict, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    # SmolVLA 0.4.4 keeps its cache in a plain dict that a non-filling forward only reads, so it is reused as is.
    return policy.model.denoise_step(ctx["prefix_pad_masks"], ctx["past_key_values"], x, t)


def _paligemma_prefix(policy, images, img_masks, tokens, masks) -> dict:
    """As `PI0Pytorch.sample_actions` (and pi0.5's) up to the denoising loop."""
    from lerobot.policies.pi0.modeling_pi0 import make_att_2d_masks

    model = policy.model
    embs, pad, att = model.embed_prefix(images, img_masks, tokens, masks)
    mask = model._prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    model.paligemma_with_expert.paligemma.language_model.config._attn_implementation = "eager"  # as lerobot does
    _, cache = model.paligemma_with_expert.forward(attention_mask=mask, position_ids=torch.cumsum(pad, dim=1) - 1,
                                                   past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    return {"prefix_pad_masks": pad, "past_key_values": cache}


def _pi0_prefix(policy, batch: dict) -> dict:
    images, img_masks = policy._preprocess_images(batch)
    return {**_paligemma_prefix(policy, images, img_masks, *_lang(batch)), "state": policy.prepare_state(batch)}


def _pi05_prefix(policy, batch: dict) -> dict:
    images, img_masks = policy._preprocess_images(batch)  # pi0.5 reads the state from its tokenized prompt
    return _paligemma_prefix(policy, images, img_masks, *_lang(batch))


def _pristine(cache):
    # A transformers DynamicCache may grow in place on a suffix forward (a known pi0 issue with some transformers
    # versions); every query starts from a copy of the prefix cache so queries stay independent and repeatable.
    return copy.deepcopy(cache)


def _pi0_step(policy, ctx: dict, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return policy.model.denoise_step(ctx["state"], ctx["prefix_pad_masks"], _pristine(ctx["past_key_values"]), x, t)


def _pi05_step(policy, ctx: dict, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return policy.model.denoise_step(ctx["prefix_pad_masks"], _pristine(ctx["past_key_values"]), x, t)


ADAPTERS = {
    "smolvla": Adapter("num_steps", _smolvla_prefix, _smolvla_step),
    "pi0": Adapter("num_inference_steps", _pi0_prefix, _pi0_step),
    "pi05": Adapter("num_inference_steps", _pi05_prefix, _pi05_step),
}
