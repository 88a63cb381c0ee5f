"""How an episode's grasps went (tasks.grasps, ppsmm.diagnostics.grasps): each stage of a Phone grasp labelled
from scripted episodes, the detail carried through the evaluation's episode log, and failures counted by stage."""
import json

import numpy as np
import pytest

import tasks
from ppsmm.diagnostics.grasps import NO_DETAIL, failure_stages, identical_to
from ppsmm.episode_log import EpisodeLog
from ppsmm.grasp_stages import outcome_order, stage_of
from tasks.objects import PickExpert, GRASP_DZ

OPEN, CLOSED = -1.0, 1.0


def _run(env, act, seed=3):
    """Step `act(env, t)` until the episode ends; returns (outcome, detail)."""
    env.reset(seed=seed)
    for t in range(env.max_steps):
        _, _, terminated, truncated, info = env.step(np.asarray(act(env, t), np.float32))
        if terminated or truncated:
            return info["outcome"], info["detail"]
    raise AssertionError("the episode did not end within max_steps")


def _expert(env, target):
    return PickExpert(np.random.default_rng(0), 0.0, target, lambda t: None, GRASP_DZ["phone"])


@pytest.fixture
def phone():
    env = tasks.make("phone", max_steps=60)
    yield env
    env.close()


def test_the_expert_lifts_the_ringing_phone_with_one_close_at_it(phone):
    expert = _expert(phone, lambda t: t.ringing_phone())
    outcome, detail = _run(phone, lambda env, t: expert.act(env))
    assert outcome == "success" and detail["grasp"] == "lifted the ringing phone" and detail["closes"] == 1
    first = detail["first_close"]
    assert first["nearest"] == "the ringing phone" and first["at"] and first["xy_cm"] < 1.0
    json.dumps(detail)  # JSON-ready, as the episode log stores it


def test_a_silent_phone_lifted_is_named_by_its_role(phone):
    phone.reset(seed=3)
    silent = next(o for o in phone.objects.values() if o is not phone.ringing_phone())
    expert = _expert(phone, lambda t: silent)
    outcome, detail = _run(phone, lambda env, t: expert.act(env))
    assert (outcome, detail["grasp"]) == ("lifted a silent phone", "lifted a silent phone")


def test_a_gripper_that_never_closes_and_one_that_closes_in_the_air(phone):
    outcome, detail = _run(phone, lambda env, t: [0, 0, 0, OPEN])
    assert (outcome, detail["grasp"], detail["closes"], detail["first_close"]) == (
        "no phone lifted", "never closed the gripper", 0, None)
    outcome, detail = _run(phone, lambda env, t: [0, 0, 0, CLOSED if t % 10 >= 5 else OPEN])  # 6 closes at home
    assert detail["grasp"] == "closed away from every object" and detail["closes"] == 6
    assert not detail["first_close"]["at"] and detail["first_close"]["dz_cm"] > 3


def test_held_without_lifting_and_closed_at_the_phone_but_missed(phone):
    expert = _expert(phone, lambda t: t.ringing_phone())

    def hold_still(env, t):  # the expert until both fingers are on the phone, then stay put, closed
        return [0, 0, 0, CLOSED] if env.is_held(env.ringing_phone()) else expert.act(env)
    outcome, detail = _run(phone, hold_still)
    assert (outcome, detail["grasp"]) == ("no phone lifted", "held the ringing phone, never lifted it")

    expert = _expert(phone, lambda t: t.ringing_phone())

    def close_too_high(env, t):  # where the expert closes, rise 2 cm with the fingers open, then close
        action = expert.act(env)
        if close_too_high.after is None and action[3] > 0:
            close_too_high.after = 0
        if close_too_high.after is None:
            return action
        close_too_high.after += 1
        return [0, 0, 0.02, OPEN] if close_too_high.after == 1 else [0, 0, 0, CLOSED]
    close_too_high.after = None
    outcome, detail = _run(phone, close_too_high)
    assert (outcome, detail["grasp"]) == ("no phone lifted", "closed at the ringing phone, missed it")
    assert detail["first_close"]["at"] and 1 < detail["first_close"]["dz_cm"] < 3  # within reach, above it


def test_the_episode_log_keeps_a_detail_and_rejects_an_edited_one(tmp_path):
    log = EpisodeLog(tmp_path / "e.jsonl", {"task": "phone"})
    row = {"seed": 5, "success": False, "steps": 9, "outcome": "no phone lifted",
           "detail": {"grasp": "never closed the gripper", "closes": 0, "first_close": None}}
    log.append(row)
    log.append({"seed": 6, "success": True, "steps": 4, "outcome": "success"})  # a task without detail
    log.close()
    assert EpisodeLog(tmp_path / "e.jsonl", {"task": "phone"}).read() == {
        5: row, 6: {"seed": 6, "success": True, "steps": 4, "outcome": "success"}}
    header, first, second = (tmp_path / "e.jsonl").read_text().splitlines()
    edited = json.loads(first)
    edited["detail"]["closes"] = 3
    (tmp_path / "e.jsonl").write_text("\n".join([header, json.dumps(edited), second]) + "\n")
    again = EpisodeLog(tmp_path / "e.jsonl", {"task": "phone"})
    assert list(again.read()) == [6] and again.ignored == 1


def test_failures_are_counted_by_grasp_stage_and_replays_compared():
    rows = [{"seed": 1, "success": True, "steps": 5, "outcome": "success", "detail": {"grasp": "lifted x"}},
            {"seed": 2, "success": False, "steps": 9, "outcome": "f", "detail": {"grasp": "b"}},
            {"seed": 3, "success": False, "steps": 9, "outcome": "f", "detail": {"grasp": "a"}},
            {"seed": 4, "success": False, "steps": 9, "outcome": "f", "detail": {"grasp": "b"}},
            {"seed": 5, "success": False, "steps": 9, "outcome": "f"}]
    assert list(failure_stages(rows).items()) == [("b", 2), ("a", 1), (NO_DETAIL, 1)]  # most frequent first
    recorded = [dict(r) for r in rows]
    recorded[1]["steps"] = 8
    assert identical_to(rows, recorded) == 4 and identical_to(rows, []) == 0


def test_the_grasp_study_command_writes_failures_by_stage_matching_the_evaluation(tiny_base, tmp_path):
    from ppsmm.cli import main as ppsmm_main
    from ppsmm.diagnostics.grasps import main

    evaluation = tmp_path / "base.json"
    assert ppsmm_main(["eval", "--task", "phone", "--method", "base", "--base", str(tiny_base), "--episodes", "2",
                       "--num-envs", "1", "--set", "max_steps=12", "--out", str(evaluation)]) == 0
    out = tmp_path / "grasps.json"
    main(["--task", "phone", "--method", "base", "--base", str(tiny_base), "--episodes", "2", "--num-envs", "1",
          "--set", "max_steps=12", "--against", str(evaluation), "--out", str(out)])
    result = json.loads(out.read_text())
    recorded = json.loads(evaluation.read_text())["per_episode"]
    assert result["identical"] == 2 and result["successes"] + sum(result["failures"].values()) == 2
    assert [r["detail"] for r in result["per_episode"]] == [r["detail"] for r in recorded]  # eval rows carry it
    assert all(r["detail"]["grasp"] for r in recorded)


def test_outcome_columns_run_from_success_through_the_grasp_stages_furthest_first():
    labels = ["never closed the gripper", "closed at the ringing phone, missed it", "success", "no phone lifted",
              "lifted a silent phone", "closed away from every object", "held a silent phone, never lifted it"]
    assert [stage_of(label) for label in labels] == [0, 2, None, None, 4, 1, 3]
    assert sorted(labels, key=outcome_order) == [
        "success", "lifted a silent phone", "held a silent phone, never lifted it",
        "closed at the ringing phone, missed it", "closed away from every object", "never closed the gripper",
        "no phone lifted"]
    assert stage_of("lifted ") is None  # a template with no role filled in is not a stage
