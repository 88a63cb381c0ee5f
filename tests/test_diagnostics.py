"""The stage-2 diagnostic's audio sensitivity: zero for a policy blind to audio, positive for one that hears it."""
from __future__ import annotations

import numpy as np
import pytest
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


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, phone_demos, tiny_base):
    """A PPS and a Specialist run on the Phone demos: 2 steps per stage, a snapshot after step 1."""
    from ppsmm.cli import main as cli

    out = tmp_path_factory.mktemp("tiny_runs")
    for method in ("pps", "specialist"):
        assert cli(["train", "--task", "phone", "--method", method, "--data", str(phone_demos), "--steps", "2",
                    "--set", "train.snapshot_steps=[1]", "--out", str(out / method), "--base", str(tiny_base)]) == 0
    return out


def test_sensitivity_is_zero_without_audio_and_positive_with_it():
    # Which phone rings changes the audio only (the RGB of the layouts is identical), so a policy that does not read
    # the audio gives the same chunks whichever phone rings.
    assert audio_sensitivity(_policy(("rgb/front", "state/ee")), seeds=[0], noises=2) < 1e-9
    assert audio_sensitivity(_policy(("audio/mics", "state/ee")), seeds=[0], noises=2) > 1e-6


@pytest.mark.slow  # a research study end to end (~8 s; its parts are tested in the default tier): -m slow
def test_stage2_runs_on_tiny_settings_and_refuses_another_setup_in_the_same_folder(tmp_path, phone_demos, tiny_base,
                                                                                     monkeypatch):
    import json

    import pytest

    from ppsmm.diagnostics import stage2

    monkeypatch.setattr(stage2, "SENSITIVITY_SEEDS", range(2000, 2001))
    monkeypatch.setattr(stage2.audio_sensitivity, "__defaults__", (range(2000, 2001), 2, 3))
    args = ["--data", str(phone_demos), "--out", str(tmp_path / "s2"), "--steps", "2", "--variants", "lr3-aug",
            "--episodes", "2", "--base", str(tiny_base), "--set", "proxy.encoder_kwargs.rgb.freeze_backbone=true"]
    stage2.main(args)
    results = json.loads((tmp_path / "s2" / "results.json").read_text())
    assert results["lr3-aug"]["alone"]["episodes"] == 2 and results["lr3-aug"]["sensitivity"] >= 0
    assert any((phone_demos / "cache").glob("rgb-features-rgb-front-*.safetensors"))  # frozen: features cached
    with pytest.raises(ValueError, match="another setup"):
        stage2.main(args[:-1] + ["proxy.encoder_kwargs.rgb.freeze_backbone=false"])


def test_alignment_on_held_out_frames_gives_every_pair_and_refuses_a_run_without_velocity_fields(
        tmp_path, phone_demos, tiny_base, tiny_runs):
    import json

    import pytest

    from ppsmm.diagnostics import alignment

    out = tmp_path / "alignment.json"
    assert alignment.main(["--run", str(tiny_runs / "pps"), "--held-out", str(phone_demos), "--frames", "3",
                           "--base", str(tiny_base), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert len(result["frames"]) == 3 and set(result["cosine"]) == {"ref-base", "task-ref", "task-base"}
    for value in result["cosine"].values():
        assert -1 <= value["mean"] <= 1 and len(value["per_step"]) == 10  # one cosine per denoising step
    with pytest.raises(ValueError, match="no velocity fields"):
        alignment.run_alignment(tiny_runs / "specialist", phone_demos, alignment.make_base(str(tiny_base)))


def test_sensitivity_command_refuses_bad_steps_by_name(capsys):
    from ppsmm.diagnostics import sensitivity

    with pytest.raises(SystemExit) as exc:
        sensitivity.main(["--run", "runs/phone/pps", "--steps", "1000,five"])
    assert exc.value.code == 2
    assert "--steps: expected a comma list of integers, got '1000,five'" in capsys.readouterr().err


def test_sensitivity_measures_pps_and_specialist_runs_at_their_snapshots(tiny_runs, tiny_base, monkeypatch):
    from ppsmm.bases import make_base
    from ppsmm.diagnostics import sensitivity, stage2

    monkeypatch.setattr(stage2.audio_sensitivity_parts, "__defaults__", (range(2000, 2001), 2, 3))
    base = make_base(str(tiny_base))
    pps = sensitivity.measure(tiny_runs / "pps", [1], base)
    specialist = sensitivity.measure(tiny_runs / "specialist", [1], base)
    assert set(pps) == {"run", "method", "reference", "task_proxy@1", "task_proxy"}
    assert set(specialist) == {"run", "method", "specialist@1", "specialist"}
    for parts in (pps["task_proxy"], specialist["specialist"], specialist["specialist@1"]):
        assert parts["ratio"] >= 0 and parts["between_noises"] > 0  # 2 noises give different chunks
    # the snapshot after 1 step is another network than the one after 2
    assert specialist["specialist@1"]["between_noises"] != specialist["specialist"]["between_noises"]


def test_sensitivity_refuses_a_run_of_another_method_by_name(tmp_path, capsys):
    from ppsmm.diagnostics import sensitivity

    (tmp_path / "run.json").write_text('{"method": "dsrl"}')
    with pytest.raises(SystemExit) as exc:
        sensitivity.main(["--run", str(tmp_path)])
    assert exc.value.code == 2
    assert "--run: method must be one of ['pps', 'specialist'], got 'dsrl'" in capsys.readouterr().err


def test_eval_runs_a_snapshot_and_a_diagnostic_and_records_which(tiny_runs, tiny_base, tmp_path, capsys):
    import json

    from ppsmm.cli import main as cli

    def evaluate(run: str, out: str, *extra: str) -> int:
        return cli(["eval", "--task", "phone", "--run", str(tiny_runs / run), "--base", str(tiny_base), "--episodes",
                    "1", "--num-envs", "1", "--out", str(tmp_path / out), *extra])

    assert evaluate("specialist", "s1.json", "--checkpoint", "1") == 0
    assert evaluate("pps", "tp1.json", "--diagnostic", "task-proxy", "--checkpoint", "1") == 0
    specialist, task_proxy = (json.loads((tmp_path / f).read_text()) for f in ("s1.json", "tp1.json"))
    assert specialist["method"] == "specialist@1" and task_proxy["method"] == "pps/task-proxy@1"
    assert specialist["gamma"] is None and task_proxy["gamma"] is None  # neither steers a base
    assert "phone pps/task-proxy@1: " in capsys.readouterr().out  # no gamma: the task proxy is not steered
    # the final weights into the same file: another key, refused before any episode
    assert evaluate("specialist", "s1.json") == 2
    assert evaluate("specialist", "s7.json", "--checkpoint", "7") == 2
    assert "snapshot of step 7: expected one of [1]" in capsys.readouterr().err
    assert evaluate("specialist", "sd.json", "--diagnostic", "task-proxy") == 2
    assert "diagnostic: expected one of [] for Specialist, got 'task-proxy'" in capsys.readouterr().err
    assert cli(["eval", "--task", "phone", "--method", "base", "--checkpoint", "1", "--episodes", "1",
                "--out", str(tmp_path / "b.json")]) == 2
    assert "--checkpoint: needs --run" in capsys.readouterr().err


def _probe_rows(rng, seeds: int, informative: bool):
    """`encode_variants`-shaped rows for 3 phones: tokens that hold the ringing phone's position (plus noise) or
    only noise."""
    phones = rng.uniform(-0.2, 0.2, (seeds, 3, 2))
    rows = {"phones": np.repeat(phones, 3, 0), "ringing": np.tile(np.arange(3), seeds),
            "seed": np.repeat(np.arange(seeds), 3)}
    rows["target"] = rows["phones"][np.arange(3 * seeds), rows["ringing"]]
    noise = rng.normal(0, 1, (3 * seeds, 4, 8))
    signal = np.zeros_like(noise)
    signal[:, 1, :2] = 100 * rows["target"]  # one token carries (x, y), ~10x the noise
    rows["tokens"] = {"net": noise + signal if informative else noise}
    return rows


@pytest.mark.parametrize("informative", [True, False])
def test_the_probe_reads_a_position_the_tokens_hold_and_not_one_they_lack(informative):
    from ppsmm.diagnostics.probe import probe

    rng = np.random.default_rng(0)
    train, test = _probe_rows(rng, 60, informative), _probe_rows(rng, 30, informative)
    held, lacking = probe(train, test, "net", [1]), probe(train, test, "net", [0, 2, 3])
    assert lacking["accuracy"] < 0.6  # noise tokens: about a third of the rows, as the prior
    if informative:
        assert held["accuracy"] >= 0.95 and held["rmse_cm"] < lacking["rmse_cm"] / 3
    else:
        assert held["accuracy"] < 0.6


def _folded_rows(rng, seeds: int):
    """Rows whose second token holds the ringing phone's position only through `cos` / `sin` of ~0.9 of a turn
    across the table: readable by a nonlinear map, folded for a linear one."""
    rows = _probe_rows(rng, seeds, informative=False)
    turn, (x, y) = 2 * np.pi / 0.4 * 0.9, rows["target"].T
    folded = np.stack([np.cos(turn * x), np.sin(turn * x), np.cos(turn * y), np.sin(turn * y)], 1)
    tokens = rng.normal(0, 0.05, (3 * seeds, 2, 8))
    tokens[:, 1] += np.concatenate([folded, folded], 1)
    rows["tokens"] = {"net": tokens}
    return rows


def test_the_kernel_readout_reads_a_position_a_linear_probe_cannot_unfold():
    from ppsmm.diagnostics.probe import probe

    rng = np.random.default_rng(0)
    train, test = _folded_rows(rng, 60), _folded_rows(rng, 30)
    linear, rbf = probe(train, test, "net", [1]), probe(train, test, "net", [1], "rbf")
    assert rbf["accuracy"] >= 0.95 and rbf["rmse_cm"] < linear["rmse_cm"] / 2  # measured: 98% / 2.9 cm vs 9.2
    assert linear["accuracy"] < 0.9 and len(rbf["strength"]) == 2
    assert probe(train, test, "net", [0], "rbf")["accuracy"] < 0.6  # noise stays noise under the kernel
    with pytest.raises(ValueError, match="readout expected one of \\['linear', 'rbf'\\], got 'mlp'"):
        probe(train, test, "net", [1], "mlp")


def test_a_curve_point_keeps_whole_seeds_and_fewer_layouts_read_less():
    from ppsmm.diagnostics.probe import first_seeds, one_ringing, probe

    rng = np.random.default_rng(0)
    train, test = _folded_rows(rng, 60), _folded_rows(rng, 30)
    few = first_seeds(train, 4)
    assert few["seed"].tolist() == np.repeat(np.arange(4), 3).tolist() and few["tokens"]["net"].shape == (12, 2, 8)
    assert probe(first_seeds(train, 60), test, "net", [1], "rbf") == probe(train, test, "net", [1], "rbf")
    assert probe(few, test, "net", [1], "rbf")["rmse_cm"] > probe(train, test, "net", [1], "rbf")["rmse_cm"]
    with pytest.raises(ValueError, match="a curve point expected 2 to 60 training seeds, got 61"):
        first_seeds(train, 61)
    single = one_ringing(few)
    assert single["seed"].tolist() == [0, 1, 2, 3] and single["tokens"]["net"].shape == (4, 2, 8)
    assert all(t in few["target"].tolist() for t in single["target"].tolist())
    assert single["ringing"].tolist() != one_ringing(few, seed=1)["ringing"].tolist()  # a draw, not the first phone


def test_the_probe_curve_figure_draws_each_arm_and_refuses_a_result_without_a_curve(tmp_path, capsys):
    import json

    from ppsmm.plots import probe as figure

    point = {"accuracy": 0.7, "right": 210, "rows": 300}
    nets = {"task_proxy": {"all": point, "audio": point}, "spectrogram": {"audio": point}}
    result = {"readout": "rbf", "test_seeds": list(range(100)), "prior": {"accuracy": 1 / 3},
              "curve": {"25": nets, "50": nets}, "curve_single": {"25": nets, "50": nets}}
    arm, plain = tmp_path / "arm.json", tmp_path / "plain.json"
    arm.write_text(json.dumps(result))
    plain.write_text(json.dumps({k: v for k, v in result.items() if not k.startswith("curve")}))
    figure.main([str(arm), str(arm), "--label", "a, 1,000", "--label", "b", "--out", str(tmp_path / "curve.png")])
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = {"--label: expected 2 labels (one per result), got 1": [str(arm), str(arm), "--label", "a"],
           "expected results run with --curve, got none in ['plain']": [str(arm), str(plain)]}
    for message, args in bad.items():
        with pytest.raises(SystemExit) as exc:
            figure.main([*args, "--out", str(tmp_path / "x.png")])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_ridge_recovers_a_linear_map_and_the_nearest_phone_is_counted_by_hand():
    from ppsmm.diagnostics.probe import nearest_right, ridge_fit

    rng = np.random.default_rng(1)
    x, w_true = rng.normal(size=(200, 5)), rng.normal(size=(5, 2))
    w, b = ridge_fit(x, x @ w_true + [0.5, -1.0], 1e-8)
    assert np.allclose(w, w_true, atol=0.05) and np.allclose(b, [0.5, -1.0], atol=0.05)
    phones = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]] * 2)
    assert nearest_right(np.array([[0.9, 0.1], [0.9, 0.1]]), phones, np.array([1, 2])).tolist() == [True, False]


def test_probe_command_fits_on_a_run_and_refuses_overlapping_seeds(tiny_runs, tiny_base, tmp_path, capsys):
    import json

    from ppsmm.diagnostics import probe

    out = tmp_path / "probe.json"
    args = ["--run", str(tiny_runs / "pps"), "--base", str(tiny_base), "--out", str(out)]
    probe.main(args + ["--train-seeds", "2000:2002", "--test-seeds", "1000:1001", "--readout", "rbf", "--curve", "2",
                        "--single"])
    result = json.loads(out.read_text())
    assert result["curve_single"]["2"]["task_proxy"]["all"]["rows"] == 3
    assert set(result["curve"]["2"]["task_proxy"]) == {"audio", "all"}
    assert result["curve"]["2"]["task_proxy"] == {g: result["networks"]["task_proxy"][g] for g in ("audio", "all")}
    assert result["readout"] == "rbf" and set(result["networks"]) == {"reference", "task_proxy", "spectrogram"} and result["test_seeds"] == [1000]
    for name, groups in result["networks"].items():
        assert set(groups) == ({"audio"} if name == "spectrogram" else {"all", "audio", "no-audio"})
        assert all(g["rows"] == 3 for g in groups.values())  # 1 test seed x 3 ringing phones
    assert result["prior"]["rows"] == 3 and result["commit"]
    with pytest.raises(SystemExit) as exc:
        probe.main(args + ["--train-seeds", "1000:1010", "--test-seeds", "1005:1100"])
    assert exc.value.code == 2 and "overlap" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        probe.main(args + ["--train-seeds", "2000:2002", "--curve", "2,3"])
    assert exc.value.code == 2 and "--curve: expected seed counts from 2 to 2 (the --train-seeds), got '2,3'" in \
        capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        probe.main(args + ["--single"])
    assert exc.value.code == 2 and "--single: needs --curve" in capsys.readouterr().err


def test_an_auxiliary_term_is_added_to_the_flow_matching_loss_of_the_same_batch(phone_demos, tiny_base):
    from ppsmm.bases import make_base
    from ppsmm.data import load_dataset
    from ppsmm.methods.shared import build_proxy, flow_matching_loss

    data, base = load_dataset(phone_demos), make_base(str(tiny_base))
    torch.manual_seed(0)
    proxy = build_proxy(dict(data.sensor_specs), base)
    seen = []

    def extra(idx, cond):
        seen.append((idx.copy(), tuple(cond.shape)))
        return torch.tensor(2.5)

    plain = flow_matching_loss(proxy, data, 4, base.normalizer)
    with_aux = flow_matching_loss(proxy, data, 4, base.normalizer, auxiliary=extra)
    loss, logs = plain(0, torch.Generator().manual_seed(3))
    loss_aux, logs_aux = with_aux(0, torch.Generator().manual_seed(3))
    assert logs == {} and logs_aux == {"aux": 2.5}
    assert float((loss_aux - loss).detach()) == pytest.approx(2.5, abs=1e-5)
    (idx, shape), = seen
    assert len(idx) == 4 and shape[0] == 4 and shape[2] == proxy.config.token_dim  # the batch's own frames


def test_the_position_target_is_each_demos_ringing_phone_and_a_demo_without_its_seed_is_refused(phone_demos):
    from ppsmm.data import load_dataset
    from ppsmm.diagnostics.auxiliary import episode_targets, frame_targets
    from ppsmm.envs import make_task

    data = load_dataset(phone_demos)
    targets = episode_targets(data)
    assert targets.shape == (data.num_episodes, 2)
    for number, episode in enumerate(data.meta["episodes"]):
        env = make_task("phone")
        env.reset(seed=episode["seed"])
        assert np.allclose(targets[number], env.ringing_phone().pos(env.data)[:2])
        env.close()
    start, stop = data.episode_bounds[1]
    relative = frame_targets(data)[start:stop]  # from the gripper, frame by frame
    assert np.allclose(relative, targets[1] - data.obs["state/ee"][start:stop, :2])
    bad = load_dataset(phone_demos)
    bad.meta = {**bad.meta, "episodes": [{**e, "seed": None} for e in bad.meta["episodes"]]}
    with pytest.raises(ValueError, match="episode 0: expected the seed"):
        episode_targets(bad)


@pytest.mark.slow  # retrains stage 2 of a tiny run (~14 s): a research study, run with -m slow
def test_auxiliary_command_retrains_stage_two_and_measures_it(tiny_runs, tiny_base, phone_demos, tmp_path, capsys):
    import json

    from ppsmm.diagnostics import auxiliary

    out = tmp_path / "aux"
    args = ["--run", str(tiny_runs / "pps"), "--data", str(phone_demos), "--steps", "2", "--episodes", "1",
            "--gammas", "0.4", "--probe-seeds", "2000:2002", "--base", str(tiny_base), "--out", str(out)]
    auxiliary.main(args)
    result = json.loads((out / "results.json").read_text())
    assert result["alone"]["episodes"] == 1 and result["pps@0.4"]["episodes"] == 1
    assert set(result["probe"]["networks"]) == {"task_proxy", "spectrogram"}
    losses = [json.loads(line) for line in (out / "task" / "losses.jsonl").read_text().splitlines()]
    assert all("aux" in row for row in losses if "loss" in row)  # the position loss was trained
    with pytest.raises(SystemExit) as exc:
        auxiliary.main(args[:-2] + ["--weight", "0", "--out", str(out)])
    assert exc.value.code == 2 and "holds another setup" in capsys.readouterr().err
