"""What a hostile or unlucky user meets: a rerun over corrupted weights, garbage in the data, a diverging loss, and
two commands writing one output. Each case once passed silently and is now a one-line error that loses nothing."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from ppsmm.checkpoint import read_json
from ppsmm.cli import main
from ppsmm.output_lock import OutputBusy, lock_path, output_lock

TINY = ["--set", "train.batch_size=4", "--set", "train.warmup=1"]


def _train(tiny_base, phone_demos, out, *extra):
    return main(["train", "--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--out", str(out),
                 "--base", str(tiny_base), "--steps", "2", *TINY, *extra])


@pytest.fixture
def finished(tiny_base, phone_demos, tmp_path_factory):
    """A finished tiny Specialist run, copied per test so each may damage it."""
    run = tmp_path_factory.mktemp("reliability") / "run"
    assert _train(tiny_base, phone_demos, run) == 0
    return run


def _flip_byte(path, offset=-9):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_rerun_over_corrupted_weights_is_refused_naming_the_file_and_keeps_the_record(
        finished, tiny_base, phone_demos, capsys):
    weights = finished / "specialist" / "model" / "model.safetensors"
    record = (finished / "run.json").read_text()
    _flip_byte(weights)
    assert _train(tiny_base, phone_demos, finished) == 2
    err = capsys.readouterr().err
    assert f"{weights} changed after training" in err and "--restart" in err
    assert (finished / "run.json").read_text() == record  # status, fingerprint and plugins as they were
    assert _train(tiny_base, phone_demos, finished, "--restart") == 0


def test_a_finished_stage_of_an_unfinished_run_is_verified_before_it_is_skipped(finished, tiny_base, phone_demos,
                                                                                 capsys):
    info = read_json(finished / "run.json")
    (finished / "run.json").write_text(json.dumps({**info, "status": "training"}))  # as if cut off after the stage
    weights = finished / "specialist" / "model" / "model.safetensors"
    _flip_byte(weights)
    assert _train(tiny_base, phone_demos, finished) == 2
    assert f"{weights} is not the file training saved" in capsys.readouterr().err


def test_an_unchanged_finished_run_is_not_rewritten_by_a_rerun(finished, tiny_base, phone_demos):
    record = (finished / "run.json").read_text()
    assert _train(tiny_base, phone_demos, finished) == 0
    assert (finished / "run.json").read_text() == record


@pytest.mark.parametrize("bad", [float("nan"), 1e30, float("-inf")])
def test_a_dataset_with_a_non_finite_or_huge_action_is_refused_naming_episode_and_frame(phone_demos, tmp_path,
                                                                                         bad):
    from ppsmm.data import load_dataset
    from ppsmm.specs import SpecError
    import pyarrow.parquet as pq

    copy = shutil.copytree(phone_demos, tmp_path / "demos")
    part = sorted((copy / "data").rglob("*.parquet"))[0]
    table = pq.read_table(part)
    actions = np.stack(table.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
    actions[3, 1] = bad
    table = table.set_column(table.schema.get_field_index("action"), "action",
                             [[list(map(float, row)) for row in actions]])
    pq.write_table(table, part)
    episode, frame = table.column("episode_index")[3].as_py(), table.column("frame_index")[3].as_py()
    with pytest.raises(SpecError, match=rf"episode {episode}, frame {frame}, action\[1\] = .*expected a finite"):
        load_dataset(copy)


def test_check_actions_refuses_another_action_dimension_than_the_sidecars():
    from ppsmm.data import check_actions
    from ppsmm.specs import SpecError

    index = np.zeros(2, dtype=np.int64)
    check_actions(np.zeros((2, 4), np.float32), 4, index, index)
    with pytest.raises(SpecError, match="the sidecar says action_dim 4, the data holds 3"):
        check_actions(np.zeros((2, 3), np.float32), 4, index, index)


def test_a_non_finite_loss_stops_the_stage_and_keeps_the_last_good_checkpoint(tmp_path):
    from ppsmm.training import NonFiniteLoss, TrainConfig, train

    model = torch.nn.Linear(2, 1)
    cfg = TrainConfig(steps=6, batch_size=1, warmup=1, checkpoint_every=2, log_every=1)

    def loss(step, generator):
        value = model(torch.ones(1, 2)).sum()
        return (value * float("nan") if step == 3 else value ** 2), {}

    with pytest.raises(NonFiniteLoss, match=r"stopped at step 4: loss nan.*checkpoint of step 2 is kept"):
        train(model, loss, cfg, tmp_path / "stage")
    assert all(torch.isfinite(p).all() for p in model.parameters())  # the bad step was never applied
    logged = [json.loads(line) for line in (tmp_path / "stage" / "losses.jsonl").read_text().splitlines()]
    assert [row["step"] for row in logged] == [1, 2, 3]  # strict JSON: no bare NaN was written


def test_a_second_writer_of_one_output_fails_at_once_naming_the_holder(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from ppsmm.output_lock import output_lock
        with output_lock({str(tmp_path / 'eval.json')!r}):
            print("held", flush=True)
            time.sleep(30)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusy, match=rf"pid {holder.pid} \(.*\) is writing it"):
            with output_lock(tmp_path / "eval.json"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with output_lock(tmp_path / "eval.json"):  # released when its holder died, however it died
        assert lock_path(tmp_path / "eval.json").parent == tmp_path


def test_eval_and_collect_into_a_busy_output_are_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "eval.json"
    with output_lock(out):
        assert main(["eval", "--task", "phone", "--method", "base", "--episodes", "1", "--out", str(out)]) == 2
        assert "is writing it" in capsys.readouterr().err
    data = tmp_path / "demos"
    with output_lock(data):
        assert main(["collect", "--task", "phone", "--episodes", "1", "--out", str(data)]) == 2
        assert "is writing it" in capsys.readouterr().err and not data.exists()


def test_an_out_under_an_existing_file_names_the_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["eval", "--task", "phone", "--method", "base", "--episodes", "1",
                 "--out", str(tmp_path / "file" / "eval.json")]) == 2
    assert f"{tmp_path / 'file'} is an existing file" in capsys.readouterr().err


def _cache_setup(tmp_path):
    from tests.test_feature_cache import _data, _policy

    data, policy = _data(), _policy()
    data.root = tmp_path
    return data, policy


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_a_damaged_feature_cache_is_rebuilt_with_a_warning_never_trained_on(tmp_path, damage):
    from ppsmm.feature_cache import CACHE_DIR, frozen_features

    data, policy = _cache_setup(tmp_path)
    clean = frozen_features(policy, data)["rgb/front"].clone()
    path = next((tmp_path / CACHE_DIR).glob("*.safetensors"))
    if damage == "flip":
        _flip_byte(path, offset=-7)
    else:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.warns(UserWarning, match=r"feature cache .* is (corrupted|unreadable)"):
        again = frozen_features(policy, data)["rgb/front"]
    assert torch.equal(again, clean)
    assert torch.equal(frozen_features(policy, data)["rgb/front"], clean)  # the rebuilt cache reads back clean


def test_the_cache_of_a_read_only_dataset_goes_to_the_users_cache_folder(tmp_path, monkeypatch):
    from ppsmm import feature_cache

    data, policy = _cache_setup(tmp_path / "data")
    (tmp_path / "data").mkdir()
    monkeypatch.setenv("PPSMM_CACHE_DIR", str(tmp_path / "user-cache"))
    monkeypatch.setattr(feature_cache, "_writable", lambda root: False)
    first = feature_cache.frozen_features(policy, data)["rgb/front"]
    assert not (tmp_path / "data" / feature_cache.CACHE_DIR).exists()
    written = list((tmp_path / "user-cache").rglob("*.safetensors"))
    assert len(written) == 1
    before = written[0].stat().st_mtime_ns
    assert torch.equal(feature_cache.frozen_features(policy, data)["rgb/front"], first)
    assert written[0].stat().st_mtime_ns == before  # read back from there, not rebuilt


@pytest.mark.parametrize("bad, message", [
    ("proxy.expert.depth=0", "expert.depth: expected an integer from 1 to 64, got 0"),
    ("proxy.expert.heads=7", "expert.heads must divide token_dim (128), got 7"),
    ("proxy.token_dim=1000000", "token_dim: expected an integer from 1 to 8192, got 1000000"),
    ("train.batch_size=100000000", "train.batch_size: 100000000 frames of"),
    ("proxy.encoder_kwargs.rgb.bogus_kw=1", "bogus_kw"),
], ids=["depth-0", "heads-7", "token-dim", "batch-size", "encoder-kwarg"])
def test_a_bad_config_is_one_line_and_leaves_no_run_that_refuses_the_corrected_command(
        tiny_base, phone_demos, tmp_path, capsys, bad, message):
    run = tmp_path / "run"
    assert _train(tiny_base, phone_demos, run, "--set", bad) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert not run.exists()
    assert _train(tiny_base, phone_demos, run) == 0  # the corrected command is not refused


def test_a_run_json_without_its_task_is_a_clear_error(finished, tiny_base, capsys):
    info = read_json(finished / "run.json")
    del info["task"]
    (finished / "run.json").write_text(json.dumps(info))
    assert main(["eval", "--task", "phone", "--run", str(finished), "--base", str(tiny_base), "--episodes", "1",
                 "--out", str(finished.parent / "e.json")]) == 2
    assert "lacks ['task']" in capsys.readouterr().err


def test_a_no_op_rerun_with_another_plugin_keeps_the_runs_plugin_list(finished, tiny_base, phone_demos, tmp_path,
                                                                       monkeypatch):
    (tmp_path / "harmless_plugin.py").write_text('"""A plugin that registers nothing."""\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    before = read_json(finished / "run.json")["plugins"]
    assert _train(tiny_base, phone_demos, finished, "--plugin", "harmless_plugin") == 0
    assert read_json(finished / "run.json")["plugins"] == before  # eval of the run needs no extra plugin


def test_collect_overwrite_through_a_symlink_replaces_its_target_not_the_link(tmp_path):
    real, link = tmp_path / "real", tmp_path / "link"
    args = ["collect", "--task", "marble", "--episodes", "1", "--set", "image_size=16"]
    assert main([*args, "--out", str(real)]) == 0
    link.symlink_to(real, target_is_directory=True)
    assert main([*args, "--out", str(link), "--overwrite", "--seed", "5"]) == 0
    assert link.is_symlink() and link.resolve() == real.resolve()
    assert read_json(real / "ppsmm.json")["attempted_seeds"][0] == 5  # the target holds the new dataset


def test_an_unwritable_eval_out_fails_before_any_episode(tmp_path, monkeypatch, capsys):
    from ppsmm import evaluation

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(evaluation.tempfile, "NamedTemporaryFile", refuse)
    ran = []
    monkeypatch.setattr(evaluation, "episodes_of", lambda *a, **k: ran.append(1) or [])
    assert main(["eval", "--task", "phone", "--method", "base", "--episodes", "1",
                 "--out", str(tmp_path / "e.json")]) == 2
    assert "cannot be written (Permission denied)" in capsys.readouterr().err and not ran


def test_eval_of_a_run_uses_the_base_it_recorded_and_a_lerobot_folder_is_named(finished, tiny_base, tmp_path,
                                                                                capsys):
    out = tmp_path / "e.json"
    assert main(["eval", "--task", "phone", "--run", str(finished), "--episodes", "1", "--num-envs", "1",
                 "--set", "max_steps=4", "--out", str(out)]) == 0  # no --base: the run's own tiny base
    assert json.loads(out.read_text())["key"]["base"] == read_json(finished / "run.json")["key"]["base"]
    lerobot = tmp_path / "act"
    lerobot.mkdir()
    (lerobot / "config.json").write_text(json.dumps({"type": "act"}))
    assert main(["eval", "--task", "phone", "--method", "base", "--base", str(lerobot), "--episodes", "1",
                 "--out", str(tmp_path / "b.json")]) == 2
    assert f"pass it as --base lerobot:{lerobot}" in capsys.readouterr().err


def test_a_torchrun_run_records_the_train_command(monkeypatch):
    from ppsmm.commands.train import command_line

    monkeypatch.setattr(sys, "argv", ["/x/ppsmm/commands/train.py", "--task", "phone"])
    assert command_line() == "ppsmm train --task phone"
    monkeypatch.setattr(sys, "argv", ["ppsmm", "train", "--task", "phone"])
    assert command_line() == "ppsmm train --task phone"


def test_a_bench_task_is_refused_to_a_second_whole_run_but_shared_by_only_runs(tmp_path, capsys):
    """A whole run holds its tasks (a holder that recorded no configuration is not joined; one of the same
    configuration is: tests/test_bench_sharing.py); `--only` runs take their stages' own locks, so `--only train/`
    beside `--only eval/` of one task share two cores (docs/benchmark.md)."""
    out = tmp_path / "bench"
    with output_lock(out / "task-phone"):
        assert main(["bench", "--tasks", "phone", "--out", str(out), "--demos", "1"]) == 2
        assert "bench task 'phone' in --out" in capsys.readouterr().err and not (out / "stages").exists()
        assert main(["bench", "--tasks", "phone", "--out", str(out), "--demos", "1", "--only", "data/phone"]) == 0
    assert (out / "stages" / "data__phone.json").is_file()
