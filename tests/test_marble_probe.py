"""The Marble localisation probe: order-invariant scoring by hand, the cloud's geometric readout, the study end to
end on a tiny PPS run, and the one-line refusals of what is not a Marble network."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

TRAIN, TEST = ["--train-seeds", "0:3"], ["--test-seeds", "3000:3002"]


def test_the_best_matching_scores_each_marble_by_the_assignment_of_least_total_distance():
    from ppsmm.diagnostics.marble_probe import canonical_order, localisation, matched_errors

    # Swapped names cost nothing; marble 0 is nearest prediction B (0.1) but the best matching gives it A (1.0) and
    # B to marble 1 (1.4): total 2.4 against 2.6 for the greedy choice.
    pred = np.array([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [1.1, 0.0]]])
    marbles = np.array([[[1.0, 0.1], [0.0, 0.0]], [[1.0, 0.0], [2.5, 0.0]]])
    assert np.allclose(matched_errors(pred, marbles), [[0.1, 0.0], [1.0, 1.4]])
    three = np.array([[[0.0, 0.0], [0.0, 1.0], [5.0, 5.0]]])
    assert np.allclose(matched_errors(three[:, ::-1] + [0.0, 0.5], three), [[0.5, 0.5, 0.5]])
    assert canonical_order(np.array([[[0.2, 0.0], [-0.1, 0.3]]])).tolist() == [[[-0.1, 0.3], [0.2, 0.0]]]
    r = localisation(np.array([[0.01, 0.02], [0.029, 0.04]]), radius=0.015)
    assert r["marbles"] == 4 and r["within_radius"] == 0.25 and r["within_2radius"] == 0.75
    assert np.isclose(r["mean_cm"], 2.475) and np.isclose(r["median_cm"], 2.45)


def test_the_geometric_readout_finds_drawn_marbles_beside_a_cup_and_real_ones_within_a_radius():
    from ppsmm.diagnostics.marble_probe import matched_errors
    from ppsmm.registry import TASKS

    marble = TASKS.get("marble")
    rng = np.random.default_rng(0)
    blob = lambda xy, n, z: np.c_[xy + rng.normal(0, 0.004, (n, 2)), np.full(n, z)]  # noqa: E731
    cloud = np.concatenate([blob([0.1, 0.0], 20, 0.02), blob([-0.1, 0.1], 12, 0.01),  # two marbles
                            blob([0.0, -0.1], 60, 0.04), blob([0.0, -0.1], 40, 0.01),  # the cup's walls
                            blob([0.0, 0.0], 80, 0.2)])  # the gripper
    assert np.allclose(marble.locate_marbles(cloud, 2), [[0.1, 0.0], [-0.1, 0.1]], atol=0.004)
    layouts = marble.first_layouts([3000, 3001])
    found = np.stack([marble.locate_marbles(obs["pointcloud/front"], 2) for obs, _ in layouts])
    assert matched_errors(found, np.stack([m for _, m in layouts])).max() < marble.marble_radius


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A PPS run on one Marble demo, 2 steps per stage, against the shipped base, with the DP3-style PointNet (the
    encoder whose max-pooled channels `pooled_by_marbles` looks into; the default's object tokens have none)."""
    from ppsmm.cli import main as cli

    out = tmp_path_factory.mktemp("marble_run")
    assert cli(["collect", "--task", "marble", "--episodes", "1", "--out", str(out / "data")]) == 0
    assert cli(["train", "--task", "marble", "--method", "pps", "--data", str(out / "data"), "--steps", "2",
                "--set", "proxy.encoders.pointcloud=pointcloud", "--set", "proxy.encoder_kwargs.pointcloud/front={}",
                "--out", str(out / "pps")]) == 0
    return out / "pps"


def test_the_study_probes_a_runs_proxies_a_fresh_encoder_and_a_model_folder(tiny_run, tmp_path, capsys):
    from ppsmm.cli import main as cli

    out = tmp_path / "probe.json"
    assert cli(["study", "marble-probe", "--run", str(tiny_run), "--out", str(out), *TRAIN, *TEST]) == 0
    result = json.loads(out.read_text())
    assert result["network"] == "task_proxy" and result["model"] == str(tiny_run / "task" / "model")
    assert set(result["groups"]) == {"all", "pointcloud", "no-pointcloud"} and result["test_seeds"] == [3000, 3001]
    assert all(g["marbles"] == 4 for g in [*result["groups"].values(), result["prior"], result["cloud_geometry"]])
    assert result["cloud_geometry"]["within_radius"] == 1.0 and result["radius_cm"] == 1.5 and result["commit"]
    pooled = result["pooled_by_marbles"]
    assert 0 < pooled["points_near"] < 0.5 and 0 <= pooled["channels_won"] <= 1 and 0 < pooled["channels_alive"] <= 1
    assert "pointcloud: mean" in capsys.readouterr().out
    cli(["study", "marble-probe", "--run", str(tiny_run), "--proxy", "reference", "--fresh", "--readout", "rbf",
         "--out", str(out), *TRAIN, *TEST])
    fresh = json.loads(out.read_text())
    assert (fresh["network"], fresh["of"], fresh["readout"]) == ("fresh", "reference", "rbf")
    assert len(fresh["groups"]["pointcloud"]["strength"]) == 2
    assert fresh["groups"]["pointcloud"] != result["groups"]["pointcloud"]
    cli(["study", "marble-probe", "--run", str(tiny_run / "task" / "model"), "--out", str(out), *TRAIN, *TEST])
    direct = json.loads(out.read_text())
    assert direct["network"] == "model" and direct["groups"] == result["groups"]


def _phone_model(folder):
    import tasks
    from ppsmm.models.action_expert import ExpertConfig
    from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
    from ppsmm.policy_io import save_policy
    from ppsmm.specs import ActionSpec

    cls = tasks.TASKS.get("phone")
    policy = FlowPolicy(cls.specs_for(cls.Config()), ActionSpec(),
                        PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1, heads=2)))
    save_policy(folder, policy, ActionNormalizer(torch.zeros(4), torch.ones(4)))
    return folder


def test_what_is_not_a_marble_network_is_refused_in_one_line(tiny_run, tmp_path, capsys):
    from ppsmm.diagnostics import marble_probe

    notes, phone = tmp_path / "notes", _phone_model(tmp_path / "phone")
    notes.mkdir()
    (notes / "a.txt").write_text("not a run")
    phone_run = tmp_path / "phone-run"
    (phone_run / "task").mkdir(parents=True)
    info = json.loads((tiny_run / "run.json").read_text())
    (phone_run / "run.json").write_text(json.dumps({**info, "task": "phone"}))
    bad = {str(notes): "--run: expected a run folder (run.json), a stage folder (model/) or a model folder "
                       f"(config.json + model.safetensors), got {notes} (holding ['a.txt'])",
           str(phone_run): f"--run: expected a 'marble' run, got task 'phone' ({phone_run / 'run.json'})",
           str(phone): "--run: expected a Marble policy (sensors among ['pointcloud/front'",
           str(tiny_run / "task" / "model") + " --proxy reference": "--proxy reference: expected a run folder",
           str(tiny_run) + " --test-seeds 1:3": "--train-seeds and --test-seeds overlap (0:3 vs 1:3)"}
    for run, message in bad.items():
        with pytest.raises(SystemExit) as exc:
            marble_probe.main(["--run", *run.split(), "--out", str(tmp_path / "x.json"), *TRAIN])
        last = capsys.readouterr().err.strip().splitlines()[-1]  # after the usage, the error on one line
        assert exc.value.code == 2 and "error: " + message in last
    assert not (tmp_path / "x.json").exists()
