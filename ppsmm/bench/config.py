"""The benchmark's configuration: one frozen dataclass, stored as JSON beside the results."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

from ppsmm.augment import DEFAULT_AUGMENTATION, AugmentConfig
from ppsmm.bases.lerobot_vla import parse_spec
from ppsmm.lerobot_policy import POLICY_OPTIONS, is_lerobot_spec
from ppsmm.methods.context import DEFAULT_PROXY
from ppsmm.provenance import config_key
from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.registry import METHODS, RegistryError
from ppsmm.methods import comparison
from ppsmm.specs import SpecError
from ppsmm.steering import DEFAULT_STEERING_STRENGTH
from ppsmm.precision import DEFAULT_PRECISION
from ppsmm.training import TrainConfig

# The default comparison, the paper's (a preset: `--methods` takes any registered method, a plugin's included);
# the robustness rows are evaluated again under the task's perturbation, the budget rows at earlier steps.
ALL_METHODS, ROBUSTNESS_METHODS, BUDGET_METHODS = comparison.METHODS, comparison.ROBUSTNESS, comparison.BUDGET
# The paper's sweep (0 to 1) and gamma 2: on the validation layouts PPS at gamma 2 was the best of its rows on Phone
# (74%, low-rank delta) and on Marble (32%, object tokens), and 0.4 cannot override this base on Marble even with a
# privileged task proxy (results/recipe-validation, results/cloud-backbone). The validation protocol chooses among
# these, so the grid is what it can choose.
PAPER_GAMMAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
"""the sweep of the recorded bench (results/bench)."""
GAMMAS = (*PAPER_GAMMAS, 2.0)
BUDGET_STEPS = (1000, 5000, 20000)
# First seed of the held-out expert episodes of the alignment study: apart from the demos (0..), the evaluation
# seeds (1000..) and the base's closed-loop stage-1 episodes (500,000..), so no method has trained on its frames.
HELD_OUT_SEED = 200_000
# First seed of the validation layouts (`ppsmm.bench.validation`): after the evaluation seeds 1000.., before the
# held-out alignment episodes; the recipe studies used the same (results/recipe-validation).
VALIDATION_SEED = 3000
# A rebuilt run whose weights cannot be shown to be the recorded ones is evaluated again under this suffix on the
# recorded evaluation's seeds (`Bench._replay`): the spread of one retraining under the same key.
REBUILT_SUFFIX = "-rebuilt"
# An external policy's row label (`extra_policies`): a file and stage name part, so no '/', ':', '=' or ','.
EXTRA_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def diagnostic_owner(label: str) -> str | None:
    """The registered method offering the diagnostic `label` (`Method.diagnostics`), or None if none does."""
    owners = [m for m in METHODS.names() if label in METHODS.get(m).diagnostics]
    return owners[0] if owners else None


def run_owner(label: str) -> str:
    """The registered method whose run a bench label (a method or a method's diagnostic) trains and loads."""
    owner = diagnostic_owner(label) if label not in METHODS else label
    if owner is None:
        METHODS.get(label)  # raises, naming the close matches
    return METHODS.get(owner).shares_run_with or owner


def velocity_field_owner(field_name: str) -> str:
    """The registered method offering the velocity field `field_name` (`Method.velocity_fields`)."""
    owners = [m for m in METHODS.names() if field_name in METHODS.get(m).velocity_fields]
    if not owners:
        raise RegistryError(f"velocity field: expected a registered method offering {field_name!r}, got none")
    return owners[0]


def flop_methods(cfg: "BenchConfig") -> list[str]:
    """The trained methods whose training step the cost study counts in FLOPs (`Method.reports_flops`)."""
    return [m for m in cfg.methods_to_train() if METHODS.get(m).reports_flops]


def budget_label(label: str, step: int) -> str:
    """The row label of `label` evaluated at training step `step` (its stage `eval/<task>/<label>@<step>`)."""
    return f"{label}@{step}"


def needs_training(label: str) -> bool:
    return METHODS.get(run_owner(label)).needs_training


@dataclass(frozen=True)
class BenchConfig:
    """Attributes:
        tasks: cross-modality tasks to compare on.
        methods: methods of the main table (`base` needs no training; a method with `shares_run_with`, e.g.
            `pps-no-ref`, loads another method's run, since only its inference differs).
        demos: demonstrations per task (collected with seeds 0..demos-1, the same for every method).
        episodes: evaluation episodes per method; episode i uses seed `seed_start + i` for every method.
        train: the budget of every trained stage (the same for every method; DSRL caps its own, see its module).
            The paper's protocol: 20,000 steps of batch 64 per stage; `train.stage_lr` sets a stage's own lr.
        budget_steps: the budget axis: steps of each stage at which `budget_methods` are evaluated again (their
            runs keep snapshots there, `TrainConfig.snapshot_steps`); clipped to `train.steps`; () for none.
        budget_methods: methods (or diagnostics) of the budget axis; only those whose run the bench trains anyway
            are evaluated, and each must load snapshots (`Method.loads_snapshots`).
        proxy: the proxy architecture (PPS, ablations, Specialist, Residual; the LoRA-MM budget).
        augment: student augmentation of every proxy-architecture method alike (`--set augment.<key>=...`).
        gamma: steering strength of the main table; gammas: the PPS sweep.
        robustness: methods evaluated again with the task's perturbation applied mid-rollout.
        perturb_fraction: the perturbation step as a fraction of the mean demo length.
        alignment_frames: frames whose steered denoising paths the velocity-alignment study follows, drawn from
            `held_out_demos` expert episodes of seeds `HELD_OUT_SEED...` that no method trains on.
        held_out_demos: expert episodes collected for the alignment study only.
        steering_frames: observations shown in the steering figure.
        latency_chunks: timed chunks per policy and batch size (after 3 untimed ones).
        latency_batches: batch sizes of the latency measurement.
        num_envs: environments stepped in lockstep during evaluation.
        precision: `--precision` of the base and every method's networks at inference (`ppsmm.precision`; the
            training precision is `train.bf16`, which `--precision` sets too).
        steering_schedule: gamma over denoising time for the steering methods' rows (`ppsmm.steering`;
            constant is the paper's rule; the upper bound's privileged rows always steer every step).
        method_configs: method -> its own config (`Method.Config`) where it is not the default (`--set
            <method>.<field>=...`); a method's run and its stages' keys carry it only then, so the keys of default
            configurations are those of benches from before methods had configs.
        validation_episodes: validation layouts of the validation protocol (`ppsmm.bench.validation`: every trained
            method's snapshots and gammas evaluated there, the best chosen, that choice evaluated on the
            evaluation seeds); 0 turns it off.
        validation_seed_start: their first seed; the range must miss the demos, the evaluation seeds and the
            held-out alignment episodes.
        task_overrides: options of the evaluation tasks (e.g. {"max_steps": 10} in tests); demos are always
            collected on the task's defaults.
        allow_sighted_base: `--allow-sighted-base`: a base reading a sensor beyond cameras and robot state is used
            rather than refused (`ppsmm.bases.make_base`); its runs' and evaluations' keys name what it reads.
        extra_policies: `{task: {NAME: "lerobot:PATH"}}`: checkpoints of lerobot's own policies (trained with
            `lerobot-train` on ppsmm data) evaluated as rows NAME of that task's comparison
            (`ppsmm.bench.extra_policies`); a NAME is no registered method's or diagnostic's.
    """

    tasks: tuple[str, ...] = ("marble", "phone")
    methods: tuple[str, ...] = ALL_METHODS
    demos: int = 50
    episodes: int = 100
    seed_start: int = 1000
    train: TrainConfig = TrainConfig(steps=20000)
    proxy: PolicyConfig = DEFAULT_PROXY
    augment: AugmentConfig = DEFAULT_AUGMENTATION
    gamma: float = DEFAULT_STEERING_STRENGTH
    gammas: tuple[float, ...] = GAMMAS
    robustness: tuple[str, ...] = ROBUSTNESS_METHODS
    perturb_fraction: float = 0.4
    alignment_frames: int = 32
    held_out_demos: int = 4
    steering_frames: int = 3
    latency_chunks: int = 10
    latency_batches: tuple[int, ...] = (1, 100)
    num_envs: int = 4
    task_overrides: Mapping[str, Any] = field(default_factory=dict)
    budget_steps: tuple[int, ...] = BUDGET_STEPS
    budget_methods: tuple[str, ...] = BUDGET_METHODS
    precision: str = DEFAULT_PRECISION
    steering_schedule: str = "constant"
    method_configs: Mapping[str, Any] = field(default_factory=dict)
    validation_episodes: int = 100
    validation_seed_start: int = VALIDATION_SEED
    allow_sighted_base: bool = False
    extra_policies: Mapping[str, Mapping[str, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.check_validation_seeds()
        check_extra_policies(self.extra_policies, self.tasks)

    def check_validation_seeds(self) -> None:
        """The validation layouts are none of the demos', the evaluation's or the alignment study's."""
        n, start = self.validation_episodes, self.validation_seed_start
        if type(n) is not int or n < 0 or type(start) is not int or start < 0:
            raise SpecError(f"validation_episodes / validation_seed_start: expected integers >= 0, got {n!r} and "
                            f"{start!r}")
        taken = {"the demos": (0, self.demos), "the evaluation seeds": (self.seed_start, self.episodes),
                 "the held-out alignment episodes": (HELD_OUT_SEED, self.held_out_demos)}
        for name, (first, count) in taken.items():
            if n and start < first + count and first < start + n:
                raise SpecError(f"validation seeds {start}..{start + n - 1}: expected a range apart from {name} "
                                f"({first}..{first + count - 1})")

    def primary_method(self) -> str | None:
        """The method the comparison is about: the first trained method of the main table (PPS in the default
        comparison); the summary pairs it seed by seed with every other row."""
        return next((m for m in self.methods if needs_training(m)), None)

    def method_config(self, method: str) -> Any:
        """The config of `method`'s run: what `method_configs` sets for its owner, else its `Config()` default."""
        owner = run_owner(method)
        return self.method_configs.get(owner) or METHODS.get(owner).Config()

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def methods_to_train(self) -> list[str]:
        """Methods with a training stage of their own, in the order the bench runs them: the owners of shared
        runs first, then the default comparison's order, then any other method named."""
        labels = list(dict.fromkeys(m for m in (*ALL_METHODS, *self.methods, *self.robustness)
                                    if m in (*self.methods, *self.robustness)))
        shared = [run_owner(m) for m in labels if run_owner(m) != m]
        order = list(dict.fromkeys([*shared, *(run_owner(m) for m in labels)]))
        return [m for m in order if METHODS.get(m).needs_training]

    def budget_points(self) -> tuple[int, ...]:
        """The budget axis's steps, each clipped to the stage's `train.steps`, sorted, without repeats."""
        for s in self.budget_steps:
            if type(s) is not int or s < 1:
                raise SpecError(f"budget_steps: expected integers >= 1, got {self.budget_steps!r}")
        return tuple(sorted({min(s, self.train.steps) for s in self.budget_steps}))

    def budget_labels(self) -> list[str]:
        """The budget axis's rows: `budget_methods` whose run is trained anyway (a method of the main table or of
        the robustness study), in that order; an owner that cannot load snapshots is a clear error."""
        if not self.budget_points():
            return []
        trained = set(self.methods_to_train())
        labels = [m for m in self.budget_methods if run_owner(m) in trained]
        for label in labels:
            if not METHODS.get(run_owner(label)).loads_snapshots:
                raise SpecError(f"budget_methods: expected methods that load training snapshots "
                                f"(Method.loads_snapshots), got {label!r} (its run is {run_owner(label)!r}'s)")
        return labels

    def run_train(self, method: str) -> TrainConfig:
        """The training config of `method`'s run: `train`, plus snapshots at the budget steps before the last for
        a run the budget axis or the validation protocol evaluates (the last is the final model itself)."""
        owner = run_owner(method)
        validated = [m for m in self.methods if m in METHODS and METHODS.get(m).loads_snapshots
                     ] if self.validation_episodes else []
        snapshotted = {run_owner(m) for m in (*self.budget_labels(), *validated)}
        if owner not in snapshotted:
            return self.train
        return dataclasses.replace(self.train, snapshot_steps=tuple(s for s in self.budget_points()
                                                                    if s < self.train.steps))


def check_extra_policies(extra: Any, tasks: tuple[str, ...]) -> None:
    """`extra` is `{task of the bench: {NAME: "lerobot:PATH[?vlm=DIR&tokenizer=DIR]"}}` with every NAME a row label
    of its own (`EXTRA_NAME`, not a registered method or diagnostic); else a SpecError naming the key."""
    if not isinstance(extra, Mapping):
        raise SpecError(f"extra_policies: expected a mapping {{task: {{NAME: 'lerobot:PATH'}}}}, got {extra!r}")
    for task, policies in extra.items():
        if task not in tasks:
            raise SpecError(f"extra_policies[{task!r}]: expected a task of the bench ({', '.join(tasks)}), got "
                            f"{task!r}")
        if not isinstance(policies, Mapping):
            raise SpecError(f"extra_policies[{task!r}]: expected a mapping {{NAME: 'lerobot:PATH'}}, got {policies!r}")
        for name, spec in policies.items():
            check_extra_policy(f"extra_policies[{task!r}][{name!r}]", name, spec)


def check_extra_policy(where: str, name: Any, spec: Any) -> None:
    """One external policy: its row label and its `lerobot:PATH` spec (`check_extra_policies`)."""
    if not isinstance(name, str) or not EXTRA_NAME.fullmatch(name):
        raise SpecError(f"{where}: expected a NAME of up to 64 letters, digits, '_', '.' or '-' (starting with a "
                        f"letter or digit), got {name!r}")
    if name in METHODS or diagnostic_owner(name) is not None:
        what = "a registered method" if name in METHODS else f"a diagnostic of {diagnostic_owner(name)!r}"
        raise SpecError(f"{where}: expected a NAME apart from the bench's rows, got {name!r}, {what}")
    if not isinstance(spec, str) or not is_lerobot_spec(spec):
        raise SpecError(f"{where}: expected lerobot:PATH (a pretrained_model folder lerobot-train saved), got {spec!r}")
    try:
        parse_spec(spec, POLICY_OPTIONS, what="policy")
    except ValueError as err:
        raise SpecError(f"{where}: {err}") from None


def stage_key(**parts: Any) -> str:
    """A short, stable digest of a stage's inputs: a stage reruns when (and only when) one of them changes."""
    text = json.dumps(parts, sort_keys=True, default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return config_key(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return str(value)
