"""The pretraining suite for the RGB-only base (docs/design.md sec. 2): every target is visible and named.

The tasks cover the skills the target tasks need, on the same shapes: grasp a 3 cm sphere and drop it into the
cup (Marble), grasp a phone-shaped box and lift it (Phone), plus blocks and pushing for breadth. Distractors of
other colours are placed every episode; experts perturb themselves in `perturb_prob` of the episodes and recover.
Sensors: only `rgb/front`, `rgb/wrist`, `state/ee` (the base never sees another sensor).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppsmm.registry import SUITES, TASKS
from ppsmm.specs import SpecError
from tasks import scene
from tasks.tabletop import ObjectHandle, TaskConfig
from tasks.expert import PushSkill, ScriptedExpert
from tasks.objects import GRASP_DZ, PUCK_RADIUS, ObjectTask, PickExpert
from tasks.layout import sample_xy


@dataclass(frozen=True)
class PretrainConfig(TaskConfig):
    color: str = "red"
    """colour of the target object, named in the instruction (one of scene.COLORS)."""
    num_distractors: int = 2
    perturb_prob: float = 0.3
    max_steps: int = 120


class ColoredObjectTask(ObjectTask):
    """One target of `kind` in `config.color` among `num_distractors` same-kind objects of other colours."""

    Config = PretrainConfig
    kind: str = "marble"
    verb: str = "put the {color} {kind} in the cup"
    reserved_colors: tuple[str, ...] = ()
    """colours no distractor may take (the push goal is green)."""

    def __init__(self, config: PretrainConfig | None = None):
        config = config if config is not None else self.Config()
        if config.color not in scene.COLORS:
            raise SpecError(f"color must be one of {sorted(scene.COLORS)}, got {config.color!r}")
        super().__init__(config)
        self.instruction = self.verb.format(color=config.color, kind=self.kind)

    def object_list(self) -> list[tuple[str, str, str]]:
        names = ["target"] + [f"distractor{i}" for i in range(self.config.num_distractors)]
        return [(n, self.kind, f"{n}_mat") for n in names]

    def material_list(self) -> str:
        return "".join(scene.material_xml(mat, scene.COLORS[self.config.color]) for _, _, mat in self.object_list())

    def sample_layout(self, rng: np.random.Generator) -> None:
        others = [c for c in scene.COLORS if c != self.config.color and c not in self.reserved_colors]
        for name, _, _ in self.object_list():
            color = self.config.color if name == "target" else others[rng.integers(len(others))]
            self.set_rgb(name, scene.COLORS[color])
        self.place(rng, list(self.objects))
        self.target_lifted = self.wrong_lifted = self.target_held = self.wrong_held = False

    def track(self) -> None:
        super().track()
        target = self.objects["target"]
        self.target_held |= self.is_held(target)
        self.target_lifted |= self.lifted(target)
        wrong = [o for n, o in self.objects.items() if n != "target"]
        self.wrong_held |= any(self.is_held(o) for o in wrong)
        self.wrong_lifted |= any(self.lifted(o) for o in wrong)

    def outcome(self) -> str:
        """Tells perception (a wrong colour grasped or lifted at some point) from grasping (nothing grasped, or the
        target held but never raised to LIFT_HEIGHT) and from placing (the target lifted but not in the cup)."""
        if self.is_success():
            return "success after lifting a wrong object" if self.wrong_lifted else "success"
        if self.wrong_lifted:
            return "lifted a wrong object"
        if self.target_lifted:
            return "lifted the target, not in the cup"
        if self.target_held:
            return "held the target, below the lift height"
        return "grasped a wrong object, not lifted" if self.wrong_held else "nothing grasped"

    def perturb_target(self) -> ObjectHandle:
        return self.objects["target"]

    def expert(self, rng: np.random.Generator) -> ScriptedExpert:
        goal = (lambda t: t.cup_center()) if self.has_cup else (lambda t: None)
        return PickExpert(rng, self.config.perturb_prob, lambda t: t.objects["target"], goal, GRASP_DZ[self.kind])

    def is_success(self) -> bool:
        target = self.objects["target"]
        return self.in_cup(target) if self.has_cup else self.lifted(target)


class MarbleCupTask(ColoredObjectTask):
    """Put the named marble in the cup (the Marble skill, with a visible marble)."""

    kind, has_cup, verb = "marble", True, "put the {color} {kind} in the cup"


LIFT_DEMO_TAIL = 8
"""A lift succeeds the step the object passes LIFT_HEIGHT, while the expert is still rising towards its 12-16 cm
carry height; demos cut there never show the object clearly aloft, and the base trained on them stalled with the
target held but raised only 4.7-6.4 cm
(of the 7.3 needed; traced on pre-phone-lift-blue, seeds 1000-1011). 8 more steps at the expert's 1.2-2 cm per
step reach the carry height and hold it."""


class MarbleLiftTask(ColoredObjectTask):
    kind, verb, demo_tail_steps = "marble", "lift the {color} {kind}", LIFT_DEMO_TAIL


class PhoneLiftTask(ColoredObjectTask):
    """Pick up the named phone (the Phone skill, with a visible cue)."""

    kind, verb, demo_tail_steps = "phone", "pick up the {color} {kind}", LIFT_DEMO_TAIL


class BlockLiftTask(ColoredObjectTask):
    kind, verb, demo_tail_steps = "block", "lift the {color} {kind}", LIFT_DEMO_TAIL


class BlockCupTask(ColoredObjectTask):
    kind, has_cup, verb = "block", True, "put the {color} {kind} in the cup"


class PuckPushTask(ColoredObjectTask):
    """Push the named puck onto the green target square."""

    kind, verb = "puck", "push the {color} {kind} onto the green square"
    reserved_colors = ("green",)
    goal_half = 0.03
    success_radius = 0.02
    moved_radius = 0.02  # a puck displaced this far was pushed (the goal lies 8-16 cm away)

    def material_list(self) -> str:
        return super().material_list() + scene.material_xml("goal_mat", scene.COLORS["green"])

    def build_bodies(self) -> tuple[str, str]:
        bodies, mats = super().build_bodies()
        return bodies + scene.patch_geom("goal", self.goal_half, "goal_mat"), mats

    def sample_layout(self, rng: np.random.Generator) -> None:
        super().sample_layout(rng)
        # The goal lies 8-16 cm from the puck, on a free spot, so every push is a real push.
        puck = self.objects["target"].pos(self.data)[:2]
        occupied = [(o.pos(self.data)[:2], PUCK_RADIUS) for n, o in self.objects.items() if n != "target"]
        for _ in range(200):
            xy = sample_xy(rng, [self.goal_half], occupied, gap=0.02)[0]
            if 0.08 < np.linalg.norm(xy - puck) < 0.16:
                break
        self.model.body_pos[self._goal_id()] = (*xy, scene.TABLE_Z)
        self.start_xy = {n: o.pos(self.data)[:2].copy() for n, o in self.objects.items()}
        self.target_moved = self.wrong_moved = False

    def _moved(self, name: str) -> bool:
        return bool(np.linalg.norm(self.objects[name].pos(self.data)[:2] - self.start_xy[name]) > self.moved_radius)

    def track(self) -> None:
        super().track()
        if self._moved("target"):
            self.target_moved = True
        if any(self._moved(n) for n in self.objects if n != "target"):
            self.wrong_moved = True

    def outcome(self) -> str:
        if self.is_success():
            return "success after moving a wrong puck" if self.wrong_moved else "success"
        if self.wrong_moved:
            return "moved a wrong puck"
        return "pushed the target, off the goal" if self.target_moved else "target not moved"

    def _goal_id(self) -> int:
        return self.model.body("goal").id

    def goal(self) -> np.ndarray:
        return self.data.xpos[self._goal_id()].copy()

    def expert(self, rng: np.random.Generator) -> ScriptedExpert:
        return PushExpert(rng, self.config.perturb_prob)

    def is_success(self) -> bool:
        return bool(np.linalg.norm(self.objects["target"].pos(self.data)[:2] - self.goal()[:2]) < self.success_radius)


class PushExpert(ScriptedExpert):
    def __init__(self, rng: np.random.Generator, perturb_prob: float):
        super().__init__(rng, perturb_prob)
        self.skill = PushSkill(rng, PUCK_RADIUS)

    def plan(self, task: PuckPushTask) -> tuple[np.ndarray, float]:
        return self.skill.plan(task, task.objects["target"], task.goal())


def _variant(name: str, base: type, color: str, **defaults) -> type:
    """Register `base` with a default colour (and other defaults) under `name`: a subclass with its own Config."""
    fields = {"color": color, **defaults}
    config = dataclass(frozen=True)(type(f"{base.__name__}Config", (base.Config,),
                                         {"__annotations__": {k: type(v) for k, v in fields.items()}, **fields}))
    cls = type(base.__name__ + color.capitalize(), (base,), {"Config": config, "__doc__": base.__doc__,
                                                             "instruction": base.verb.format(color=color,
                                                                                             kind=base.kind)})
    return TASKS.register(name)(cls)


PRETRAIN_VARIANTS: list[tuple[str, type, str, dict]] = [
    ("pre-marble-cup-red", MarbleCupTask, "red", {"max_steps": 120}),
    ("pre-marble-cup-blue", MarbleCupTask, "blue", {"max_steps": 120}),
    ("pre-marble-lift-purple", MarbleLiftTask, "purple", {"max_steps": 90}),
    ("pre-phone-lift-blue", PhoneLiftTask, "blue", {"max_steps": 90}),
    ("pre-phone-lift-black", PhoneLiftTask, "black", {"max_steps": 90}),
    ("pre-block-lift-green", BlockLiftTask, "green", {"max_steps": 90}),
    ("pre-block-cup-yellow", BlockCupTask, "yellow", {"max_steps": 120, "num_distractors": 1}),
    ("pre-puck-push-red", PuckPushTask, "red", {"max_steps": 120, "num_distractors": 1}),
]
for _name, _base, _color, _defaults in PRETRAIN_VARIANTS:
    _variant(_name, _base, _color, **_defaults)

PRETRAIN_TASKS: list[str] = [v[0] for v in PRETRAIN_VARIANTS]
SUITES.register("pretrain")(tuple(PRETRAIN_TASKS))  # the shipped base's suite, in its collection order
