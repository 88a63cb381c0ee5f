"""Run directories carry the key of what trained them: reruns with another key are refused, the same seed gives the
same weights, and a run is loaded only against its own base and with its plugins."""
import json
import shutil

import pytest
import torch

from ppsmm.checkpoint import load_tensors, read_json, save_tensors
from ppsmm.cli import main

TINY = ["--set", "train.batch_size=4", "--set", "train.warmup=1", "--set", "train.bf16=false"]


def _train(tiny_base, phone_demos, out, *extra):
    return main(["train", "--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--out", str(out),
                 "--base", str(tiny_base), "--steps", "2", *TINY, *extra])


def _weights(run):
    return load_tensors(run / "specialist" / "model" / "model.safetensors")


@pytest.fixture(scope="module")
def trained(tiny_base, phone_demos, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "seed3"
    assert _train(tiny_base, phone_demos, run, "--seed", "3") == 0
    return run


def test_same_seed_gives_the_same_weights(trained, tiny_base, phone_demos, tmp_path):
    assert _train(tiny_base, phone_demos, tmp_path / "again", "--seed", "3") == 0
    assert _train(tiny_base, phone_demos, tmp_path / "other", "--seed", "4") == 0
    first, again, other = _weights(trained), _weights(tmp_path / "again"), _weights(tmp_path / "other")
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert any(not torch.equal(first[k], other[k]) for k in first)
    assert read_json(trained / "run.json")["fingerprint"] == read_json(tmp_path / "again" / "run.json")["fingerprint"]


def test_rerun_with_another_key_is_refused_and_restart_retrains(trained, tiny_base, phone_demos, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = (run / "run.json").read_text()
    assert _train(tiny_base, phone_demos, run, "--seed", "3", "--set", "train.lr=0.001") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "train.lr: 0.0003 -> 0.001" in err and "--restart" in err and "new --out" in err
    assert (run / "run.json").read_text() == before  # nothing was written
    assert _train(tiny_base, phone_demos, run, "--seed", "3", "--set", "train.lr=0.001", "--restart") == 0
    assert read_json(run / "run.json")["key"]["train"]["lr"] == 0.001


def test_rerun_with_other_data_is_refused(trained, tiny_base, phone_demos, tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["collect", "--task", "phone", "--episodes", "1", "--out", str(data)]) == 0
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    capsys.readouterr()
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(data), "--out", str(run),
                 "--base", str(tiny_base), "--steps", "2", "--seed", "3", *TINY]) == 2
    assert "data: " in capsys.readouterr().err


def test_rerun_on_a_rewritten_backbone_file_is_refused(tiny_base, phone_demos, tmp_path, capsys):
    """A backbone named by a file is keyed by its bytes: the same path with other weights is another run."""
    from safetensors.torch import save_file

    from ppsmm.backbones import load_backbone

    state = load_backbone("suite/front")
    path = tmp_path / "front.safetensors"
    save_file(state, str(path))
    run, option = tmp_path / "run", ["--set", f"proxy.encoder_kwargs.rgb/front.backbone={path}"]
    assert _train(tiny_base, phone_demos, run, "--seed", "3", *option) == 0
    assert str(path) in read_json(run / "run.json")["key"]["backbone_files"]
    save_file({k: v * 0.5 if v.is_floating_point() else v for k, v in state.items()}, str(path))
    capsys.readouterr()
    assert _train(tiny_base, phone_demos, run, "--seed", "3", *option) == 2
    err = capsys.readouterr().err
    assert "backbone_files" in err and "--restart" in err and "Traceback" not in err


@pytest.mark.parametrize("bad, message", [
    (["--steps", "0"], "--steps: expected an integer >= 1, got 0"),
    (["--steps", "-5"], "--steps: expected an integer >= 1, got -5"),
    (["--seed", "-1"], "--seed: expected an integer from 0"),
    (["--set", "train.batch_size=0"], "--set train.batch_size: expected an integer >= 1, got 0"),
    (["--set", "train.batch_size=-4"], "--set train.batch_size: expected an integer >= 1, got -4"),
])
def test_bad_train_arguments_are_one_line_errors_before_any_file(bad, message, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(tmp_path / "no-data"),
                 "--out", str(out), *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_out_that_is_not_a_run_directory_is_refused(tiny_base, phone_demos, tmp_path, capsys):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    assert _train(tiny_base, phone_demos, notes) == 2
    assert "without run.json" in capsys.readouterr().err
    assert sorted(p.name for p in notes.iterdir()) == ["todo.txt"]


def _other_base(tiny_base, tmp_path):
    other = tmp_path / "other_base"
    shutil.copytree(tiny_base, other)
    tensors = load_tensors(other / "model.safetensors")
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] + 1.0
    save_tensors(other / "model.safetensors", tensors)
    return other


def test_run_is_refused_against_another_base_unless_allowed(trained, tiny_base, tmp_path, capsys):
    from ppsmm.bases import LocalBase
    from ppsmm.methods import load_run
    from ppsmm.specs import SpecError

    other = LocalBase(_other_base(tiny_base, tmp_path))
    recorded = read_json(trained / "run.json")["key"]["base"]
    with pytest.raises(SpecError, match=f"trained against base {recorded[:16]}, got base "
                                        f"{other.fingerprint()[:16]}.*--allow-other-base"):
        load_run(trained, other, 0.4)
    load_run(trained, other, 0.4, allow_other_base=True)
    load_run(trained, LocalBase(tiny_base), 0.4)
    out = tmp_path / "e.json"
    assert main(["eval", "--task", "phone", "--run", str(trained), "--base", str(other.path), "--episodes", "1",
                 "--out", str(out)]) == 2
    assert "--allow-other-base" in capsys.readouterr().err and not out.exists()


def test_run_records_its_plugins_and_loading_needs_them(trained, tiny_base, tmp_path, monkeypatch):
    from ppsmm.bases import LocalBase
    from ppsmm.methods import load_run
    from ppsmm import plugins
    from ppsmm.plugins import PluginError

    plugin = tmp_path / "ppsmm_test_recorded_plugin.py"
    plugin.write_text("LOADED = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "_loaded", [])  # later tests' runs (and env workers) must not inherit it
    run = tmp_path / "run"
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(read_json(
        trained / "run.json")["data"]), "--out", str(run), "--base", str(tiny_base), "--steps", "1", *TINY,
        "--plugin", "ppsmm_test_recorded_plugin"]) == 0
    assert read_json(run / "run.json")["plugins"] == ["ppsmm_test_recorded_plugin"]
    info = json.loads((run / "run.json").read_text())
    info["plugins"] = ["ppsmm_test_missing_plugin"]  # as on a machine where the plugin is not installed
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(PluginError, match=f"plugin 'ppsmm_test_missing_plugin' \\(needed by run {run}\\)"):
        load_run(run, LocalBase(tiny_base), 0.4)


def test_changed_model_files_of_a_run_are_detected(trained, tiny_base, tmp_path):
    from ppsmm.bases import LocalBase
    from ppsmm.checkpoint import CheckpointError
    from ppsmm.methods import load_run

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    weights = run / "specialist" / "model" / "model.safetensors"
    tensors = load_tensors(weights)
    save_tensors(weights, {k: v * 2 for k, v in tensors.items()})
    with pytest.raises(CheckpointError, match="model files changed after training"):
        load_run(run, LocalBase(tiny_base), 0.4)


def test_config_that_fails_when_the_model_is_built_leaves_no_run(tiny_base, phone_demos, tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(tiny_base, phone_demos, out, "--set", "proxy.encoders.rgb=no_such_encoder") == 2
    err = capsys.readouterr().err.strip()
    assert "no_such_encoder" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
