"""The validation protocol (`ppsmm.bench.validation`): one rule for every method, chosen on validation layouts."""
import pytest

from ppsmm.bench.config import BenchConfig
from ppsmm.bench.stage_graph import dependencies
from ppsmm.bench.validation import candidates, choose, label, validated_methods
from ppsmm.specs import SpecError
from ppsmm.training import TrainConfig


def test_the_most_validation_successes_win_and_ties_go_to_fewer_steps_then_the_smaller_gamma():
    def r(successes):
        return {"successes": successes}

    order = [(1000, 0.4), (1000, 1.0), (5000, 0.4), (5000, 1.0), (20000, 0.4)]
    assert choose({c: r(s) for c, s in zip(order, [3, 7, 7, 9, 9])}) == (5000, 1.0)
    assert choose({c: r(s) for c, s in zip(order, [5, 5, 5, 5, 5])}) == (1000, 0.4)
    assert choose({c: r(s) for c, s in zip(order, [2, 8, 8, 1, 0])}) == (1000, 1.0)


def test_candidates_are_every_snapshot_and_for_a_steering_method_every_positive_gamma():
    cfg = BenchConfig(train=TrainConfig(steps=20000), gammas=(0.0, 0.4, 1.0), budget_steps=(1000, 5000, 20000))
    assert candidates(cfg, "pps") == [(s, g) for s in (1000, 5000, 20000) for g in (0.4, 1.0)]  # gamma 0: the base
    assert candidates(cfg, "specialist") == [(1000, None), (5000, None), (20000, None)]
    assert candidates(cfg, "dsrl") == [(20000, None)]  # keeps no snapshots: its final weights alone
    assert label("pps", (1000, 0.4)) == "pps-g0.4@1000" and label("specialist", (5000, None)) == "specialist@5000"
    assert "base" not in validated_methods(cfg) and "pps" in validated_methods(cfg)
    assert validated_methods(BenchConfig(validation_episodes=0)) == []


def test_every_validated_method_keeps_the_snapshots_it_is_validated_at():
    cfg = BenchConfig(methods=("base", "pps", "dsrl", "pps-no-vel"), robustness=(), budget_methods=())
    assert cfg.run_train("pps-no-vel").snapshot_steps == (1000, 5000)  # not on the budget axis, validated
    assert cfg.run_train("dsrl").snapshot_steps == ()  # loads no snapshots
    off = BenchConfig(methods=("base", "pps", "pps-no-vel"), robustness=(), budget_methods=(), validation_episodes=0)
    assert off.run_train("pps-no-vel").snapshot_steps == ()


@pytest.mark.parametrize("start, clash", [(0, "the demos"), (1050, "the evaluation seeds"),
                                          (199_990, "the held-out alignment episodes")])
def test_validation_layouts_that_overlap_other_seeds_are_refused_by_name(start, clash):
    with pytest.raises(SpecError, match=f"expected a range apart from {clash}"):
        BenchConfig(validation_seed_start=start)
    with pytest.raises(SpecError, match="expected integers >= 0"):
        BenchConfig(validation_episodes=-1)


def test_a_validated_evaluation_waits_for_its_own_candidates_and_its_run():
    names = ["data/phone", "train/phone/pps", "train/phone/specialist", "validate/phone/pps-g0.4@1000",
             "validate/phone/pps-g1@20000", "validate/phone/specialist@1000", "eval/phone/pps-validated"]
    needs = dependencies(names)
    assert sorted(needs["eval/phone/pps-validated"]) == ["data/phone", "train/phone/pps",
                                                         "validate/phone/pps-g0.4@1000", "validate/phone/pps-g1@20000"]
    assert needs["validate/phone/specialist@1000"] == ["data/phone", "train/phone/specialist"]


def test_each_methods_validation_follows_its_own_training_before_the_next_method_trains(tmp_path):
    """A bench cut short has the validated row of every method it trained: a method's candidates and its validated
    evaluation come after its run's training and before the next method of the table trains."""
    from ppsmm.bench.config import run_owner
    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.runner import Bench

    cfg = BenchConfig(tasks=("phone",))
    names = [n for n, _ in bench_plan(Bench(cfg, tmp_path, None))]
    methods = validated_methods(cfg)
    for j, m in enumerate(methods):
        ours = [names.index(f"validate/phone/{label(m, c)}") for c in candidates(cfg, m)]
        choice = names.index(f"eval/phone/{m}-validated")
        assert names.index(f"train/phone/{run_owner(m)}") < min(ours) and max(ours) < choice
        later = [names.index(f"train/phone/{n}") for n in methods[j + 1:] if run_owner(n) == n]
        assert all(choice < i for i in later), (m, names[min(later)])
