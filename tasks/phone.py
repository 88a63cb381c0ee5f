"""Phone: N visually identical phones, one rings; pick up the ringing one. Only `audio/mics` tells which.

The ringing index comes from its own generator stream (`default_rng([seed, 3])`), drawn after and apart from the
layout, so for one seed "phone A rings" and "phone B rings" render identical RGB (docs/design.md sec. 2). Audio: the
physical model of tasks/audio.py with two cardioid mics on the palm, 6 cm apart, pointing outward and down.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppsmm.registry import TASKS
from ppsmm.specs import SensorSpec, SpecError
from tasks import scene
from tasks.audio import AudioConfig, AudioSimulator
from tasks.tabletop import ObjectHandle, TaskConfig
from tasks.expert import ScriptedExpert
from tasks.objects import GRASP_DZ, ObjectTask, PickExpert
from tasks.render import Frame

PHONE_RGB = scene.COLORS["black"]


@dataclass(frozen=True)
class PhoneConfig(TaskConfig):
    num_phones: int = 3
    ringing_index: int | None = None
    """which phone rings; None draws it from the seed's ringing stream."""
    audio: AudioConfig = AudioConfig()
    max_steps: int = 90


@TASKS.register("phone")
class PhoneTask(ObjectTask):
    """Pick up the ringing phone; sensors rgb/front, rgb/wrist, state/ee, audio/mics."""

    Config = PhoneConfig
    instruction = "pick up the ringing phone"

    def __init__(self, config: PhoneConfig | None = None):
        config = config if config is not None else self.Config()
        if config.num_phones < 2:
            raise SpecError(f"num_phones must be >= 2 (one rings, the others are decoys), got {config.num_phones}")
        if config.ringing_index is not None and not 0 <= config.ringing_index < config.num_phones:
            raise SpecError(f"ringing_index must be in [0, {config.num_phones}) or None, got {config.ringing_index}")
        super().__init__(config)
        self.ringing, self.silent_lifted = 0, False

    @classmethod
    def specs_for(cls, config: PhoneConfig) -> dict[str, SensorSpec]:
        specs = super().specs_for(config)
        specs["audio/mics"] = SensorSpec("audio", (2, config.audio.n_samples), "float32",
                                         float(config.audio.sample_rate))
        return specs

    def object_list(self) -> list[tuple[str, str, str]]:
        return [(f"phone{i}", "phone", "phone_mat") for i in range(self.config.num_phones)]

    def material_list(self) -> str:
        return scene.material_xml("phone_mat", PHONE_RGB)

    def sample_layout(self, rng: np.random.Generator) -> None:
        self.place(rng, list(self.objects))
        ring_rng = np.random.default_rng([self.seed, 3])
        drawn = int(ring_rng.integers(self.config.num_phones))
        self.ringing = drawn if self.config.ringing_index is None else self.config.ringing_index
        self.audio = AudioSimulator(self.config.audio, np.random.default_rng([self.seed, 4]))
        self.silent_lifted = False

    @classmethod
    def ringing_variants(cls, seed: int, **overrides) -> list[tuple[dict[str, np.ndarray], np.ndarray]]:
        """Seed `seed`'s first observation with each phone in turn made the ringing one (`ringing_index`), the
        layout otherwise the seed's: `[(obs, phone positions (P, 2) in the task's order)]`, one entry per phone.
        The audio studies reach it through the registry (`TASKS.get("phone").ringing_variants`)."""
        count = cls.Config(**overrides).num_phones
        variants = []
        for ring in range(count):
            env = cls(cls.Config(**{**overrides, "ringing_index": ring}))
            try:
                obs, _ = env.reset(seed=int(seed))
                where = np.array([env.objects[f"phone{i}"].pos(env.data)[:2] for i in range(count)], np.float64)
            finally:
                env.close()
            variants.append((obs, where))
        return variants

    def ringing_phone(self) -> ObjectHandle:
        return self.objects[f"phone{self.ringing}"]

    def is_success(self) -> bool:
        return self.lifted(self.ringing_phone())

    def track(self) -> None:
        super().track()
        ringing = self.ringing_phone()
        if any(self.lifted(p) for p in self.objects.values() if p is not ringing):
            self.silent_lifted = True

    def outcome(self) -> str:
        """Tells perception failures (a silent phone lifted at some point) from manipulation ones (nothing
        lifted); a success that followed a silent lift is a search, not a choice."""
        if self.is_success():
            return "success after lifting a silent phone" if self.silent_lifted else "success"
        return "lifted a silent phone" if self.silent_lifted else "no phone lifted"

    def role(self, obj: ObjectHandle) -> str:
        return "the ringing phone" if obj is self.ringing_phone() else "a silent phone"

    def perturb_target(self) -> ObjectHandle:
        return self.ringing_phone()

    def expert(self, rng: np.random.Generator) -> ScriptedExpert:
        return PickExpert(rng, self.config.perturb_prob, lambda t: t.ringing_phone(), lambda t: None,
                          GRASP_DZ["phone"])

    def privileged_state(self) -> dict[str, np.ndarray]:
        """The answer the audio encodes: which phone rings (index, `()` int64) and where it is (`(3,)`)."""
        return {"ringing": np.array(self.ringing, np.int64),
                "target": self.ringing_phone().pos(self.data).astype(np.float32)}

    def skip_observation(self) -> None:
        self.audio.skip(len(self.gripper.mic_sites))  # the audio's noise stream; no render, no synthesis

    def extra_observations(self, front: Frame) -> dict[str, np.ndarray]:
        mic_pos, mic_axis = self.gripper.mics(self.data)
        source = self.ringing_phone().pos(self.data)
        return {"audio/mics": self.audio.window(float(self.data.time), source, mic_pos, mic_axis, scene.TABLE_Z)}
