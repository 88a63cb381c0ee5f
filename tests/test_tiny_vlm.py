"""`ppsmm make-tiny-vlm DIR`: a SmolVLM folder that transformers loads offline, refused over a folder in use; in the
slow tier, docs/lerobot.md's offline recipe end to end (lerobot-train's SmolVLA on it, then PPS steering it)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ppsmm.cli import main

pytest.importorskip("num2words", reason="SmolVLM's processor needs num2words (lerobot[smolvla])")


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("vlm") / "tiny-vlm"
    assert main(["make-tiny-vlm", str(out)]) == 0
    return out


def test_it_writes_a_smolvlm_that_transformers_loads_offline(tiny_vlm):
    from safetensors import safe_open
    from transformers import AutoConfig, AutoProcessor, AutoTokenizer

    config = json.loads((tiny_vlm / "config.json").read_text())
    assert config["model_type"] == "smolvlm" and config["text_config"]["num_hidden_layers"] == 2
    assert AutoConfig.from_pretrained(tiny_vlm, local_files_only=True).vision_config.image_size == 32
    tokenizer = AutoTokenizer.from_pretrained(tiny_vlm, local_files_only=True)
    ids = tokenizer("pick up the ringing phone\n").input_ids  # byte-level: every character is known
    assert tokenizer.unk_token_id not in ids and tokenizer.decode(ids) == "pick up the ringing phone\n"
    # the tokens SmolVLA's prefix looks up by name (lerobot's modeling_smolvla.py)
    assert {tokenizer.fake_image_token_id, tokenizer.global_image_token_id} <= set(range(len(tokenizer)))
    assert AutoProcessor.from_pretrained(tiny_vlm, local_files_only=True).image_seq_len == 4
    with safe_open(str(tiny_vlm / "model.safetensors"), "pt") as weights:
        assert any("text_model.layers.1." in name for name in weights.keys())
    assert not [p.name for p in tiny_vlm.iterdir() if p.suffix in (".bin", ".pt", ".pth", ".pkl", ".ckpt")]


def test_a_folder_in_use_is_refused_unless_forced_and_the_weights_are_the_same_each_time(tiny_vlm, tmp_path,
                                                                                        capsys):
    out = tmp_path / "vlm"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["make-tiny-vlm", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"ppsmm make-tiny-vlm: error: {out}: expected an empty or new folder, got one holding 1 entries "
                   "(notes.txt); pass --force to write the VLM's files over it")
    assert [p.name for p in out.iterdir()] == ["notes.txt"]  # nothing written
    assert main(["make-tiny-vlm", str(out), "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine"  # --force writes its files, and leaves the others
    assert (out / "model.safetensors").read_bytes() == (tiny_vlm / "model.safetensors").read_bytes()
    assert main(["make-tiny-vlm", str(out / "notes.txt")]) == 2
    assert "expected a folder to write the VLM into, got a file" in capsys.readouterr().err


@pytest.mark.slow  # docs/lerobot.md's recipe on 2 demos: lerobot-train 2 steps, PPS 2 steps, 1 short episode (~20-40 s)
def test_the_offline_recipe_runs_end_to_end(tmp_path):
    pytest.importorskip("lerobot", reason="lerobot is not installed")
    vlm, data, view = tmp_path / "tiny-vlm", tmp_path / "phone", tmp_path / "phone-rgb"
    assert main(["make-tiny-vlm", str(vlm)]) == 0
    assert main(["collect", "--task", "phone", "--episodes", "2", "--set", "image_size=32", "--out", str(data)]) == 0
    assert main(["convert", "--data", str(data), "--base-view", "rgb", "--out", str(view)]) == 0
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    done = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=smolvla",
                           f"--policy.vlm_model_name={vlm}", "--policy.resize_imgs_with_padding=[32, 32]",
                           "--policy.chunk_size=15", "--policy.n_action_steps=8", "--policy.device=cpu",
                           "--policy.push_to_hub=false", "--dataset.repo_id=ppsmm/phone-rgb", f"--dataset.root={view}",
                           "--num_workers=0", "--eval_freq=0", f"--output_dir={tmp_path / 'smolvla'}", "--steps=2",
                           "--batch_size=2", "--save_freq=2"],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=540)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    base = f"lerobot:{tmp_path / 'smolvla' / 'checkpoints' / 'last' / 'pretrained_model'}"
    run, out = tmp_path / "pps", tmp_path / "pps.json"
    assert main(["train", "--task", "phone", "--method", "pps", "--data", str(data), "--out", str(run), "--base", base,
                 "--steps", "2", "--set", "train.batch_size=4"]) == 0
    assert main(["eval", "--task", "phone", "--run", str(run), "--episodes", "1", "--set", "image_size=32",
                 "--set", "max_steps=8", "--num-envs", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["method"] == "pps" and result["per_episode"][0]["steps"] == 8 and result["gamma"] == 0.4
