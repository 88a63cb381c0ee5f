"""`make_base` (every spec kind, bad specs) and base fingerprints, on the tiny checkpoint and a base served on
127.0.0.1."""
import hashlib
import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from ppsmm.bases import LocalBase, RemoteBase, make_base
from ppsmm.bases.latency import fake_obs
from ppsmm.bases.server import ServerThread
from ppsmm.registry import BASES

INSTRUCTION = "pick up the blue phone"


def copy_base(src, dst, change_weights: bool = False):
    shutil.copytree(src, dst)
    if change_weights:
        tensors = load_file(dst / "model.safetensors")
        name = sorted(tensors)[0]
        tensors[name] = tensors[name] + 1.0
        save_file(tensors, dst / "model.safetensors")
    return dst


def test_folder_spec_is_a_local_base(tiny_base):
    base = make_base(str(tiny_base), "fp32")
    assert isinstance(base, LocalBase) and base.source == str(tiny_base) and not base.bf16
    assert not make_base(tiny_base).bf16  # a Path works too; fp32 is the default


def test_no_spec_is_the_default_base(tiny_base, monkeypatch):
    monkeypatch.setenv("PPSMM_BASE", str(tiny_base))
    assert make_base(None).path == tiny_base and make_base("").path == tiny_base


def test_ws_spec_is_a_client_of_the_served_base(server, local):
    remote = make_base(server.url)
    try:
        assert isinstance(remote, RemoteBase) and remote.source == server.url
        obs, instruction = fake_obs(local.sensor_specs, 3, seed=4), [INSTRUCTION] * 3
        x, k = torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(4)), torch.full((3,), 0.3)
        assert torch.equal(remote.velocity(x, k, obs, instruction), local.velocity(x, k, obs, instruction))
    finally:
        remote.close()


def test_both_kinds_are_registered_with_their_schemes():
    assert BASES.get("local") is LocalBase and BASES.get("remote") is RemoteBase
    assert RemoteBase.schemes == ("ws",) and LocalBase.schemes == ()


BAD_SPECS = {  # spec -> (error type, words the message must hold)
    "no/such/folder": (FileNotFoundError, "no such folder"),
    "hf:some/vla": (ValueError, "unknown scheme 'hf:'; expected a checkpoint folder or one of lerobot:... "
                                "(lerobot), ws:... (remote)"),
    "lerobot:no/such/vla": (FileNotFoundError, "expected a folder saved by lerobot, got no such folder"),
    "ws://127.0.0.1": (ValueError, "expected ws://HOST:PORT (a server started by `ppsmm serve-base`), got no port"),
    "ws://127.0.0.1:99999": (ValueError, "got a port outside 1..65535"),
    "ws://127.0.0.1:8765/base": (ValueError, "got path '/base'"),
    "ws://:8765": (ValueError, "got no host"),
}


@pytest.mark.parametrize("spec", list(BAD_SPECS))
def test_bad_spec_is_a_one_line_error_naming_it(spec):
    kind, words = BAD_SPECS[spec]
    with pytest.raises(kind) as err:
        make_base(spec)
    assert repr(spec) in str(err.value) and words in str(err.value) and "\n" not in str(err.value)


def test_folder_without_weights_names_the_missing_file(tiny_base, tmp_path):
    (tmp_path / "config.json").write_text((tiny_base / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="model.safetensors missing"):
        make_base(tmp_path)


def test_fingerprint_is_the_sha256_of_the_weights(local, tiny_base):
    assert local.fingerprint() == hashlib.sha256((tiny_base / "model.safetensors").read_bytes()).hexdigest()


def test_fingerprint_follows_the_weights_not_the_folder(local, tiny_base, tmp_path):
    same = LocalBase(copy_base(tiny_base, tmp_path / "same"))
    changed = LocalBase(copy_base(tiny_base, tmp_path / "changed", change_weights=True))
    assert same.fingerprint() == local.fingerprint()
    assert changed.fingerprint() != local.fingerprint()


def test_served_base_reports_its_base_fingerprint(server, local, tiny_base, tmp_path):
    with RemoteBase(server.url) as remote:
        assert remote.fingerprint() == local.fingerprint()
    changed = ServerThread(LocalBase(copy_base(tiny_base, tmp_path / "changed", change_weights=True)))
    try:
        with RemoteBase(changed.url) as remote:
            assert remote.fingerprint() != local.fingerprint()
    finally:
        changed.stop()


def _tensors(run_dir):
    return {str(p.relative_to(run_dir)): load_file(p) for p in sorted(run_dir.rglob("*.safetensors"))}


@pytest.mark.slow  # two tiny PPS trainings and evaluations: ~1 min on 2 cores
def test_train_and_eval_against_a_served_base_match_the_local_base(tiny_base, phone_demos, tmp_path):
    """`--base ws://...` through the CLI: the same run (base trajectories and proxy weights) and the same episodes."""
    from ppsmm.cli import main

    served = ServerThread(LocalBase(tiny_base))  # fp32, as `make_base(folder)` builds it for the CLI
    specs = {"local": str(tiny_base), "served": served.url}
    try:
        for name, spec in specs.items():
            assert main(["train", "--task", "phone", "--method", "pps", "--data", str(phone_demos), "--steps", "2",
                         "--out", str(tmp_path / name), "--base", spec]) == 0
            assert main(["eval", "--task", "phone", "--run", str(tmp_path / "local"), "--base", spec,
                         "--episodes", "1", "--num-envs", "1", "--out", str(tmp_path / f"{name}.json")]) == 0
    finally:
        served.stop()
    local, remote = _tensors(tmp_path / "local"), _tensors(tmp_path / "served")
    assert "base_trajectories.safetensors" in local and sorted(local) == sorted(remote)
    for name, tensors in local.items():
        assert all(torch.equal(t, remote[name][key]) for key, t in tensors.items()), name
    episodes = [json.loads((tmp_path / f"{name}.json").read_text())["per_episode"] for name in specs]
    assert episodes[0] == episodes[1]
