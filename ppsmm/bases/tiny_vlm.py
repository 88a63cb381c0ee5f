"""A tiny SmolVLM repository folder, written locally, for offline SmolVLA runs (`ppsmm make-tiny-vlm DIR`).

SmolVLA builds its backbone from `vlm_model_name` (lerobot 0.4.4's `SmolVLMWithExpertModel`: `AutoConfig`,
`AutoProcessor`, and with `load_vlm_weights=True` `AutoModelForImageTextToText`) and tokenizes the instruction with
the same name (`TokenizerProcessorStep`). The real `HuggingFaceTB/SmolVLM2-500M-Video-Instruct` is a download; this
folder holds the same kinds of files for a 2-layer model with random weights: `config.json`, `model.safetensors`,
the processor's JSON files and a byte-level tokenizer (`tokenizer.json`), so every instruction encodes and nothing
is a pickle. It trains and runs a SmolVLA on CPU in seconds; it measures nothing about the real VLM.
"""
from __future__ import annotations

from pathlib import Path

IMAGE_SIZE, PATCH_SIZE = 32, 8
"""the vision tower's native input (SmolVLA resizes to `resize_imgs_with_padding`; train it at (32, 32))."""
IMAGE_SEQ_LEN = 4
"""tokens per image: (32 / 8)^2 patches, pixel-shuffled by `scale_factor` 2 -> 16 / 2^2."""
SPECIAL = ["<unk>", "<pad>", "<fake_token_around_image>", "<global-img>", "<image>", "<end_of_utterance>", "<video>"]
"""the special tokens SmolVLM's processor and SmolVLA's prefix look up by name (modeling_smolvla.py:585)."""
SEED = 0
"""the weights' seed: the same folder on every run."""


def tokenizer():
    """A byte-level tokenizer (every byte is a token, no merges): any instruction encodes, none is unknown."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {token: i for i, token in enumerate(SPECIAL + sorted(pre_tokenizers.ByteLevel.alphabet()))}
    byte_level = Tokenizer(models.BPE(vocab, merges=[], unk_token="<unk>"))
    byte_level.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    byte_level.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(
        tokenizer_object=byte_level, unk_token="<unk>", pad_token="<pad>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                              "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"})


def config(vocab_size: int, image_token_id: int, pad_token_id: int):
    """SmolVLM's config at toy widths: a 1-layer vision tower of width 32, a 2-layer Llama of width 64."""
    from transformers import SmolVLMConfig

    return SmolVLMConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=IMAGE_SIZE, patch_size=PATCH_SIZE),
        text_config=dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, vocab_size=vocab_size,
                         max_position_embeddings=256),
        scale_factor=2, image_token_id=image_token_id, pad_token_id=pad_token_id)


def _check_empty(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: expected a folder to write the VLM into, got a file")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if entries and not force:
        shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
        raise FileExistsError(f"{out}: expected an empty or new folder, got one holding {len(entries)} entries "
                              f"({shown}); pass --force to write the VLM's files over it")


def write_tiny_vlm(out: Path, force: bool = False) -> list[str]:
    """Write the tiny SmolVLM folder into `out` (new or empty; `force` writes over what is there) and return the
    names of the files written. Raises FileExistsError on a non-empty `out` without `force`."""
    import torch
    from transformers import SmolVLMForConditionalGeneration, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    out = Path(out)
    _check_empty(out, force)
    out.mkdir(parents=True, exist_ok=True)
    tok = tokenizer()
    SmolVLMProcessor(SmolVLMImageProcessor(), tok, SmolVLMVideoProcessor(),
                     image_seq_len=IMAGE_SEQ_LEN).save_pretrained(out)
    vlm_config = config(len(tok), tok.convert_tokens_to_ids("<image>"), tok.pad_token_id)
    with torch.random.fork_rng(devices=[]):  # seeded weights without moving the caller's RNG
        torch.manual_seed(SEED)
        model = SmolVLMForConditionalGeneration(vlm_config)
    model.save_pretrained(out, safe_serialization=True)  # writes config.json too
    return sorted(p.name for p in out.iterdir())
