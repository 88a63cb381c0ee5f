"""lerobot's own policies in ppsmm: `ppsmm eval --policy lerobot:PATH` on a real ACT trained here with lerobot's
Python API (and, in the slow tier, by `lerobot-train`), `ppsmm convert --base-view rgb`, and the refusal of a base
that reads a sensor the proxies are meant to add (docs/lerobot.md). Real lerobot, real MuJoCo, offline."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch

pytest.importorskip("lerobot", reason="lerobot is not installed")

from ppsmm.cli import main  # noqa: E402
from ppsmm.dataset_files import hub_offline  # noqa: E402
from ppsmm.schemas import EVAL_RESULT, load_schema  # noqa: E402
from ppsmm.specs import SpecError  # noqa: E402

TINY = ["--set", "image_size=16"]
EVAL_TASK = {"image_size": 16, "max_steps": 8}
EVAL = ["--set", "image_size=16", "--set", "max_steps=8", "--num-envs", "1"]
CHUNK, EXECUTE = 6, 3  # ACT's chunk_size and n_action_steps


@pytest.fixture(scope="module")
def phone(tmp_path_factory) -> Path:
    """Two scripted Phone demos at 16 x 16 pixels, with audio, written by `ppsmm collect`."""
    out = tmp_path_factory.mktemp("phone") / "phone"
    assert main(["collect", "--task", "phone", "--episodes", "2", "--out", str(out), *TINY]) == 0
    return out


def train_act(data: Path, out: Path, steps: int = 2) -> Path:
    """lerobot's ACT (reduced widths, no downloaded backbone) trained `steps` steps on `data` the way lerobot-train
    does (features and stats from the dataset's metadata, its processors, `policy.forward`), then saved as
    lerobot-train saves `pretrained_model`."""
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    with hub_offline():
        meta = LeRobotDatasetMetadata("ppsmm/phone", root=data)
        dataset = LeRobotDataset("ppsmm/phone", root=data,
                                 delta_timestamps={"action": [i / meta.fps for i in range(CHUNK)]})
    features = dataset_to_policy_features(meta.features)
    actions = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    config = ACTConfig(input_features={k: f for k, f in features.items() if k not in actions},
                       output_features=actions, chunk_size=CHUNK, n_action_steps=EXECUTE, dim_model=32, n_heads=2,
                       dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
                       latent_dim=8, pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    torch.manual_seed(0)
    policy = ACTPolicy(config)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    policy.train()
    for _, batch in zip(range(steps), loader):
        loss, _ = policy.forward(pre(batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    for saved in (policy, pre, post):
        saved.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def act(phone, tmp_path_factory) -> Path:
    return train_act(phone, tmp_path_factory.mktemp("act") / "pretrained_model")


def read(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def schema_errors(result: dict) -> list[str]:
    """What the shipped eval-result schema (`ppsmm.schemas`) finds wrong in `result`."""
    validator = jsonschema.Draft202012Validator(load_schema(EVAL_RESULT))
    return [error.message for error in validator.iter_errors(result)]


# ----- 1. any lerobot policy in our evaluation

def test_eval_runs_a_lerobot_act_on_our_seeds(act, tmp_path, capsys):
    out = tmp_path / "act.json"
    assert main(["eval", "--task", "phone", "--policy", f"lerobot:{act}", "--episodes", "2", "--seed-start", "1000",
                 "--out", str(out), *EVAL]) == 0
    assert "phone lerobot:act: " in capsys.readouterr().out
    result = read(out)
    assert result["method"] == result["key"]["method"] == "lerobot:act"
    assert result["seeds"] == [1000, 1001] and [r["steps"] for r in result["per_episode"]] == [8, 8]
    assert result["policy"]["path"] == str(act) and result["policy"]["type"] == "act"
    assert result["policy"]["n_action_steps"] == EXECUTE
    assert result["key"]["run"] == result["policy"]["fingerprint"] and len(result["policy"]["fingerprint"]) == 64
    assert result["key"]["base"] is None and "sighted_base" not in result["key"]
    assert result["policy"]["inputs"] == ["observation.images.front", "observation.images.wrist",
                                          "observation.state", "observation.audio.mics"]
    assert schema_errors(result) == []  # its `policy` entry as the shipped schema describes it

    # The same checkpoint resumes (nothing reruns); a changed one is refused, naming the key's `run`.
    assert main(["eval", "--task", "phone", "--policy", f"lerobot:{act}", "--episodes", "2", "--out", str(out),
                 *EVAL]) == 0
    changed = Path(shutil.copytree(act, tmp_path / "changed"))
    config = read(changed / "config.json")
    (changed / "config.json").write_text(json.dumps({**config, "n_action_steps": 2}))
    capsys.readouterr()
    assert main(["eval", "--task", "phone", "--policy", f"lerobot:{changed}", "--episodes", "2", "--out", str(out),
                 *EVAL]) == 2
    error = capsys.readouterr().err.strip()
    assert "written by another configuration" in error and "run: " in error and "\n" not in error


def test_chunks_are_lerobots_own_select_action_loop(act):
    """An episode through ppsmm's evaluation takes, bit for bit, the actions lerobot-eval's loop gives on our
    gymnasium env: `preprocess_observation`, the preprocessor, `select_action` at every step, the postprocessor."""
    from lerobot.envs.utils import preprocess_observation

    from ppsmm.envs import make_task
    from ppsmm.evaluation import run_episodes
    from ppsmm.lerobot_policy import load_lerobot_policy
    from tasks.gym_envs import TaskEnv

    task = make_task("phone", **EVAL_TASK)
    ours = load_lerobot_policy(f"lerobot:{act}", "phone", task.sensor_specs, task.action_spec, task.instruction)
    task.close()
    taken: list[np.ndarray] = []

    class Recording:
        def __init__(self):
            self.task = make_task("phone", **EVAL_TASK)

        def reset(self, seed):
            return self.task.reset(seed=seed)

        def step(self, action):
            taken.append(np.asarray(action))
            return self.task.step(action)

        def close(self):
            self.task.close()

    row, = run_episodes(Recording, ours, [1000])
    assert row["steps"] == 8 and len(taken) == 8  # chunks of 3, 3 and 2 executed actions

    env = TaskEnv("phone", obs_type="pixels_agent_pos", **EVAL_TASK)
    obs, _ = env.reset(seed=1000)
    ours.policy.reset()
    theirs, done = [], False
    while not done:
        batch = {**preprocess_observation(obs), "task": [env.task_description]}
        action = ours.postprocessor(ours.policy.select_action(ours.preprocessor(batch)))[0].numpy()
        theirs.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    env.close()
    np.testing.assert_array_equal(np.stack(taken), np.stack(theirs))  # bit for bit


def test_an_input_the_task_lacks_is_named(act, capsys):
    """The ACT trained on Phone lists the audio among its inputs; Marble has a point cloud instead."""
    assert main(["eval", "--task", "marble", "--policy", f"lerobot:{act}", "--episodes", "1", "--out",
                 "unused.json", *EVAL]) == 2
    error = capsys.readouterr().err.strip()
    assert "input feature 'observation.audio.mics' is not an observation of task 'marble'" in error
    assert "observation.pointcloud.front" in error and "\n" not in error


def diffusion_config(inputs: dict) -> dict:
    """A lerobot Diffusion config.json (its default observation history, `n_obs_steps` 2) with ACT's features."""
    import tempfile

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    features = {k: PolicyFeature(FeatureType[f["type"]], tuple(f["shape"])) for k, f in inputs.items()}
    config = DiffusionConfig(input_features=features, crop_shape=None, push_to_hub=False, device="cpu",
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    with tempfile.TemporaryDirectory() as folder:
        config._save_pretrained(Path(folder))
        return read(Path(folder) / "config.json")


def test_what_cannot_be_mapped_onto_chunks_is_refused(act, tmp_path):
    """Refused from config.json alone, before any weight is read (the weights beside it are ACT's)."""
    from ppsmm.envs import make_task
    from ppsmm.lerobot_policy import load_lerobot_policy

    task = make_task("phone", **EVAL_TASK)
    args = (task.sensor_specs, task.action_spec, task.instruction)
    saved = read(act / "config.json")
    for name, config, message in (
            ("ensembling", {**saved, "temporal_ensemble_coeff": 0.01, "n_action_steps": 1},
             "temporal_ensemble_coeff=0.01 plans at every step"),
            ("history", diffusion_config(saved["input_features"]),
             "n_obs_steps=2 reads the observations of the steps between"),
            ("invalid", {**saved, "n_action_steps": CHUNK + 1},
             "lerobot refuses its config.json: The chunk size is the upper bound")):
        folder = Path(shutil.copytree(act, tmp_path / name))
        (folder / "config.json").write_text(json.dumps(config))
        with pytest.raises(SpecError, match=message):
            load_lerobot_policy(f"lerobot:{folder}", "phone", *args)
    with pytest.raises(SpecError, match=r"'observation.images.front' expected shape \(3, 16, 16\), task 'phone' "
                                        r"gives \(3, 32, 32\)"):
        load_lerobot_policy(f"lerobot:{act}", "phone", make_task("phone", image_size=32).sensor_specs,
                            *args[1:])
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['device'\]"):
        load_lerobot_policy(f"lerobot:{act}?device=cpu", "phone", *args)
    task.close()


# ----- 2. a base blind by construction

def test_convert_base_view_writes_cameras_and_state_only(phone, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ppsmm.data import load_dataset

    out = tmp_path / "phone-rgb"
    assert main(["convert", "--data", str(phone), "--base-view", "rgb"]) == 2
    assert "expected --out DIR" in capsys.readouterr().err
    assert main(["convert", "--data", str(phone), "--base-view", "rgb", "--out", str(out)]) == 0
    assert "left out observation.audio.mics" in capsys.readouterr().out
    with hub_offline():
        dataset = LeRobotDataset("ppsmm/phone", root=out)
    assert not any(".audio." in k or ".pointcloud." in k for k in dataset.meta.features)
    assert {"observation.images.front", "observation.images.wrist", "observation.state", "action"} <= set(
        dataset.meta.features)
    assert dataset.num_episodes == 2 and len(dataset[0]["observation.state"]) == 4
    view, full = load_dataset(out), load_dataset(phone)
    assert sorted(view.sensor_specs) == ["rgb/front", "rgb/wrist", "state/ee"]
    assert view.meta["base_view_dropped"] == ["audio/mics"]
    for key in view.sensor_specs:
        np.testing.assert_array_equal(view.obs[key], full.obs[key])
    np.testing.assert_array_equal(view.actions, full.actions)


def save_sighted_smolvla(out: Path, vlm: Path, phone: Path) -> Path:
    """lerobot's SmolVLA, reduced, with Phone's features as a dataset of it gives them: the audio among its inputs."""
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    with hub_offline():
        meta = LeRobotDatasetMetadata("ppsmm/phone", root=phone)
    features = dataset_to_policy_features(meta.features)
    actions = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    config = SmolVLAConfig(vlm_model_name=str(vlm), chunk_size=CHUNK, n_action_steps=EXECUTE, num_steps=4,
                           max_state_dim=8, max_action_dim=4, resize_imgs_with_padding=(32, 32), num_vlm_layers=2,
                           device="cpu", input_features={k: f for k, f in features.items() if k not in actions},
                           output_features=actions)
    torch.manual_seed(0)
    SmolVLAPolicy(config).save_pretrained(out)
    for processor in make_pre_post_processors(config, dataset_stats=meta.stats):
        processor.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def sighted(vlm_dir, phone, tmp_path_factory) -> str:
    return f"lerobot:{save_sighted_smolvla(tmp_path_factory.mktemp('smolvla'), vlm_dir, phone)}?vlm={vlm_dir}"


def test_a_sighted_lerobot_base_is_refused_unless_allowed(sighted, phone, tmp_path, capsys):
    from ppsmm.bases import make_base
    from ppsmm.data import load_dataset
    from ppsmm.methods import RunContext, run_record
    from ppsmm.methods.pps.method import PPS

    with pytest.raises(SpecError, match="the base reads 'observation.audio.mics', a sensor the proxies are meant"):
        make_base(sighted)
    out = tmp_path / "base.json"
    base_eval = ["eval", "--task", "phone", "--method", "base", "--base", sighted, "--episodes", "2", "--out",
                 str(out), *EVAL]
    assert main(base_eval) == 2
    error = capsys.readouterr().err.strip()
    assert "'observation.audio.mics'" in error and "--allow-sighted-base" in error and "\n" not in error
    assert main([*base_eval, "--allow-sighted-base"]) == 0
    assert read(out)["key"]["sighted_base"] == ["observation.audio.mics"]

    base = make_base(sighted, allow_sighted_base=True)
    ctx = RunContext(task="phone", data=load_dataset(phone), base=base, run_dir=tmp_path / "run")
    assert run_record.train_key("pps", ctx, PPS.Config())["sighted_base"] == ["observation.audio.mics"]


def test_a_lerobot_vla_runs_as_a_policy_through_its_tokenizer(sighted, tmp_path):
    """SmolVLA through `--policy`: its VLM folder and tokenizer from `?vlm=DIR`, `select_action`'s own queue."""
    out = tmp_path / "smolvla.json"
    assert main(["eval", "--task", "phone", "--policy", sighted, "--episodes", "1", "--out", str(out), *EVAL]) == 0
    result = read(out)
    assert result["method"] == "lerobot:smolvla" and result["per_episode"][0]["steps"] == 8


def test_a_policys_own_draws_depend_on_the_episode_alone(sighted):
    """SmolVLA draws its initial noise itself: seeded from each row's chunk noise, a row's chunk is the same alone
    or beside another episode, and again on a second call; another chunk's noise gives another chunk."""
    from ppsmm.envs import make_task
    from ppsmm.evaluation import chunk_noise
    from ppsmm.lerobot_policy import load_lerobot_policy

    task = make_task("phone", **EVAL_TASK)
    policy = load_lerobot_policy(sighted, "phone", task.sensor_specs, task.action_spec, task.instruction)
    first, second = task.reset(seed=1000)[0], task.reset(seed=1001)[0]
    task.close()
    obs = {k: np.stack([first[k], second[k]]) for k in first}
    noise = torch.stack([chunk_noise(1000, 0, EXECUTE, 4), chunk_noise(1001, 0, EXECUTE, 4)])
    both = policy.act(obs, noise)
    assert both.shape == (2, EXECUTE, 4) and both.dtype == np.float32
    alone = policy.act({k: v[:1] for k, v in obs.items()}, noise[:1])
    np.testing.assert_array_equal(alone[0], both[0])
    np.testing.assert_array_equal(policy.act(obs, noise), both)
    other = policy.act({k: v[:1] for k, v in obs.items()}, chunk_noise(1000, 1, EXECUTE, 4)[None])
    assert np.abs(other[0] - both[0]).max() > 1e-6


def test_policy_refuses_base_options(act, capsys):
    for extra in (["--base", "x"], ["--allow-sighted-base"], ["--precision", "bf16"]):
        assert main(["eval", "--task", "phone", "--policy", f"lerobot:{act}", "--episodes", "1", "--out", "x.json",
                     *extra]) == 2
        assert "--policy" in capsys.readouterr().err


# ----- the slow tier: lerobot-train itself

def lerobot_train_act(data: Path, output: Path) -> Path:
    """The README's lerobot-train command (`tests.test_collect.LEROBOT_TRAIN_ACT`: the full ACT) for 2 steps of
    batch 2 on `data`, into `output`; returns its last `pretrained_model` folder."""
    from tests.test_collect import LEROBOT_TRAIN_ACT

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TORCH_HOME": str(output.parent / "torch-home")}
    done = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", *LEROBOT_TRAIN_ACT,
                           f"--dataset.root={data}", f"--output_dir={output}", "--steps=2", "--batch_size=2"],
                          env=env, cwd=output.parent, capture_output=True, text=True, timeout=540)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    return output / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow  # lerobot-train's full-width ACT for 2 steps, then 2 episodes of 8 steps: ~30 s on 2 cores
def test_eval_runs_what_lerobot_train_saved(phone, tmp_path):
    model = lerobot_train_act(phone, tmp_path / "act")
    out = tmp_path / "act.json"
    assert main(["eval", "--task", "phone", "--policy", f"lerobot:{model}", "--episodes", "2", "--out", str(out),
                 *EVAL]) == 0
    result = read(out)
    assert result["method"] == "lerobot:act" and result["policy"]["n_action_steps"] == 8
    assert [r["steps"] for r in result["per_episode"]] == [8, 8]


@pytest.mark.slow  # the bench's data, lerobot-train on it, the tiny bench and two reruns: 216-390 s on 2 shared cores
def test_a_bench_compares_what_lerobot_train_saved_as_an_extra_policy(tiny_base, tmp_path):
    """`ppsmm bench --extra-policies`: an ACT that lerobot-train trained on the bench's own demos is a row of the
    summary and the report beside PPS, paired with it seed by seed, shown as not validated; a rerun reuses its
    evaluation and a changed checkpoint is evaluated again, the earlier evaluation set aside."""
    from safetensors.torch import load_file, save_file

    from tests.test_bench import bench_args

    out = tmp_path / "bench"
    tiny = [*bench_args(out, tiny_base), "--robustness", "", "--budget-steps", ""]
    assert main([*tiny, "--only", "data/"]) == 0  # demos collected on the task's defaults, as every method's
    model = lerobot_train_act(out / "data" / "phone", tmp_path / "act")
    extra = [*tiny, "--extra-policies", f"phone:act=lerobot:{model}"]
    assert main(extra) == 0
    summary = read(out / "summary.json")
    assert summary["pending"] == [] and summary["errors"] == {}
    phone = summary["tasks"]["phone"]
    act = phone["methods"]["act"]
    assert act["episodes"] == 2 and act["train_seconds"] is None and act["trainable_parameters"] > 0
    assert act["external"]["type"] == "act" and act["external"]["spec"] == f"lerobot:{model}"
    assert act["external"]["training"] == {"step": 2, "steps": 2, "batch_size": 2, "dataset": "ppsmm/phone",
                                           "seconds": None}
    assert phone["paired"]["act"]["episodes"] == 2 and "act" in phone["against_base"]  # PPS against it, seed by seed
    assert phone["validated"]["methods"]["act"]["external"] and "act" in phone["validated"]["paired"]
    report = (out / "REPORT.md").read_text()
    assert "| act (external: lerobot act) | " in report and "| unknown (step 2) | " in report
    assert "| phone | act (external: lerobot act) | " in report and "not validated (one checkpoint)" in report
    assert "saved at step 2 of 2, batch 2, dataset `ppsmm/phone`); training time unknown" in report
    evaluation = read(out / "evals" / "phone" / "extra-act.json")
    assert evaluation["method"] == "lerobot:act" and evaluation["seeds"] == [1000, 1001]
    assert schema_errors(evaluation) == []

    record = out / "stages" / "eval__phone__extra-act.json"
    first = read(record)
    assert main([*extra, "--only", "eval/phone/extra-act"]) == 0 and read(record) == first  # reused: same key
    weights = load_file(model / "model.safetensors")  # "retrained": other weights in the same folder
    name = sorted(weights)[0]
    save_file({**weights, name: weights[name] + 1e-3}, model / "model.safetensors", metadata={"format": "pt"})
    assert main([*extra, "--only", "eval/phone/extra-act"]) == 0
    again = read(record)
    assert again["key"] != first["key"] and again["result"]["external"]["fingerprint"] != act["external"]["fingerprint"]
    assert list((out / "evals" / "phone").glob("extra-act.json.superseded-*"))  # set aside, never deleted
