"""The whole pipeline on tiny settings, through the CLI: collect -> pretrain-base -> collect -> train -> eval.

This is the fast tier's end-to-end smoke: it checks that every stage runs and that its outputs have the documented
form, not that anything is learned (a few gradient steps).
"""
import json

from ppsmm.cli import main


def test_collect_train_eval_end_to_end(tiny_base, tmp_path, capsys):
    data, run, result = tmp_path / "phone", tmp_path / "run", tmp_path / "eval.json"
    assert main(["collect", "--task", "phone", "--episodes", "2", "--out", str(data)]) == 0
    assert main(["train", "--task", "phone", "--method", "pps", "--data", str(data), "--out", str(run),
                 "--base", str(tiny_base), "--steps", "3", "--set", "train.batch_size=8"]) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "done" and info["method"] == "pps"
    assert (run / "reference" / "model" / "model.safetensors").exists()
    assert (run / "task" / "model" / "model.safetensors").exists()
    assert main(["eval", "--task", "phone", "--run", str(run), "--base", str(tiny_base), "--episodes", "2",
                 "--seed-start", "1000", "--out", str(result), "--num-envs", "2", "--set", "max_steps=16",
                 "--videos", "1"]) == 0
    out = json.loads(result.read_text())
    assert out["task"] == "phone" and out["method"] == "pps" and out["episodes"] == 2
    assert out["seeds"] == [1000, 1001] and len(out["per_episode"]) == 2
    assert 0.0 <= out["ci95"][0] <= out["success_rate"] <= out["ci95"][1] <= 1.0
    assert all(row["steps"] <= 16 for row in out["per_episode"])
    video = tmp_path / "eval-seed1000.mp4"  # every sensor stream of the first episode
    assert video.stat().st_size > 1000 and not (tmp_path / "eval-seed1001.mp4").exists()
