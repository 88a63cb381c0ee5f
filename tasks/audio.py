"""Physical microphone model for the Phone task (docs/design.md sec. 2). Numpy only.

Each microphone hears the ringing phone along two paths, the direct one and its mirror image in the table plane
(a first-order image source, scaled by `reflection_coeff`). Along each path the analytic ringtone is evaluated at
the retarded time `t - r / c` (a fractional delay, no rounding to samples), attenuated by `1 / r` and weighted by
the microphone's directional gain towards that (image) source. Gaussian background noise is added last.

Why directional microphones: two omni capsules 6 cm apart differ by only 1-2 dB, too little to tell which phone
rings; cardioids angled apart give about +-16 dB (docs/design.md sec. 2, checked in tests/test_audio.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("cardioid", "omni")


@dataclass(frozen=True)
class AudioConfig:
    """Microphone, ringtone and room parameters.

    The ringtone repeats every `cycle_s`: `tone_s` of `tone_a_hz`, then `tone_s` of `tone_b_hz`, then silence,
    with `ramp_s` smoothstep edges on the gate. Each tone carries `harmonics` (relative amplitudes of the
    fundamental, 2nd, 3rd, ... harmonic), so it is a continuous-time function that can be delayed exactly.
    """

    sample_rate: int = 16000
    """audio samples per second."""
    window_s: float = 0.2
    """length of the window one observation holds (3200 samples at 16 kHz)."""
    speed_of_sound: float = 343.0
    """m/s in air at 20 C."""
    tone_a_hz: float = 1000.0
    tone_b_hz: float = 1500.0
    harmonics: tuple[float, ...] = (1.0, 0.5, 0.25)
    tone_s: float = 0.08
    cycle_s: float = 0.2
    """one ring period: 5 Hz on/off, so any 0.2 s window holds both tones."""
    ramp_s: float = 0.004
    source_level: float = 0.2
    """peak amplitude (sum of harmonics = 1) at 1 m on the direct path, before the mic gain."""
    reflection_coeff: float = 0.5
    """pressure reflection of the table (a hard wooden top reflects about half)."""
    mic_pattern: str = "cardioid"
    """"cardioid": gain 0.5 * (1 + cos theta) to the source direction; "omni": gain 1."""
    noise_std: float = 0.002
    """std of the white background noise, independent per microphone."""
    min_distance: float = 0.02
    """path lengths are clipped here so a source touching the capsule does not blow up the 1/r law."""

    def __post_init__(self) -> None:
        if self.mic_pattern not in PATTERNS:
            raise ValueError(f"mic_pattern must be one of {PATTERNS}, got {self.mic_pattern!r}")
        if 2 * self.tone_s + 2 * self.ramp_s > self.cycle_s:
            raise ValueError(f"two tones of {self.tone_s}s do not fit a ring cycle of {self.cycle_s}s")
        if max(self.tone_a_hz, self.tone_b_hz) * len(self.harmonics) >= self.sample_rate / 2:
            raise ValueError(f"highest harmonic must stay below Nyquist ({self.sample_rate / 2} Hz)")

    @property
    def n_samples(self) -> int:
        return int(round(self.window_s * self.sample_rate))


def ringtone(t: np.ndarray, config: AudioConfig) -> np.ndarray:
    """The analytic ringtone at continuous times `t` (seconds, any shape); peak amplitude 1, float32, same shape.

    Periodic with `cycle_s`: each tone's phase is measured from the start of its cycle. With the default
    frequencies (200 and 300 periods per cycle) this equals one continuous sinusoid per tone.
    """
    t = np.asarray(t, dtype=np.float64)
    return _ringtone_in_cycle(t - config.cycle_s * np.floor(t / config.cycle_s), config)


def _ringtone_in_cycle(tau: np.ndarray, config: AudioConfig) -> np.ndarray:
    """Ringtone at times `tau` in [0, cycle_s) since the start of a cycle.

    Float32 once the time is reduced to one cycle: the phase stays below ~6e3 rad, so the float32 error is
    ~3e-4 rad, and numpy's float32 `sin` is ~25x faster than float64 here (measured 8 vs 200 us for 12800 values),
    which is what keeps a window under 1 ms.
    """
    tau = tau.astype(np.float32)
    freq = np.where(tau < config.tone_s, np.float32(config.tone_a_hz), np.float32(config.tone_b_hz))
    # Gate: on for [0, 2*tone_s) of each cycle, smoothstep ramps at both ends (no clicks).
    edge = np.minimum(tau, np.float32(2 * config.tone_s) - tau)
    g = np.clip(edge / np.float32(config.ramp_s), 0.0, 1.0)
    gate = g * g * (3.0 - 2.0 * g)
    base_phase = np.float32(2.0 * np.pi) * freq * tau
    weights = np.asarray(config.harmonics, dtype=np.float32) / np.float32(sum(config.harmonics))
    tone = weights[0] * np.sin(base_phase)
    for h in range(1, len(weights)):
        tone += weights[h] * np.sin(np.float32(h + 1) * base_phase)
    return gate * tone


class AudioSimulator:
    """Renders windows of a stereo (or M-channel) microphone array hearing one ringing phone."""

    def __init__(self, config: AudioConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        n = config.n_samples
        # Sample k sits at t_end - window_s + (k + 1) / sr, so the window covers (t_end - window_s, t_end].
        self._offsets = (np.arange(n) + 1 - n) / config.sample_rate

    def window(self, t_end: float, source_pos: np.ndarray | None, mic_pos: np.ndarray, mic_axis: np.ndarray,
               table_z: float) -> np.ndarray:
        """One observation window.

        Args:
            t_end: simulation time (s) of the last sample.
            source_pos: (3,) ringing phone position in the world, or None for background noise only.
            mic_pos: (M, 3) microphone positions.
            mic_axis: (M, 3) unit vectors along each microphone's axis of maximum sensitivity.
            table_z: height of the reflecting table plane.
        Returns:
            (M, n_samples) float32 pressure samples.
        """
        mic_pos, mic_axis = _check_mics(mic_pos, mic_axis)
        noise = self.rng.standard_normal((len(mic_pos), self.config.n_samples), dtype=np.float32)
        noise *= np.float32(self.config.noise_std)
        if source_pos is None:
            return noise
        source_pos = np.asarray(source_pos, dtype=np.float64)
        if source_pos.shape != (3,):
            raise ValueError(f"source_pos must have shape (3,), got {source_pos.shape}")
        image_pos = source_pos * np.array([1.0, 1.0, -1.0]) + np.array([0.0, 0.0, 2.0 * table_z])
        sources = np.stack([source_pos, image_pos])  # (P=2, 3): direct path, table reflection
        amplitude, delay = self._paths(sources, mic_pos, mic_axis)  # (P, M) each
        signal = np.einsum("pm,pmn->mn", amplitude.astype(np.float32), self._ringtone_at(t_end - delay))
        return (signal + noise).astype(np.float32)

    def skip(self, num_mics: int) -> None:
        """Draw what one `window` for `num_mics` microphones draws (its noise), computing nothing: the next window
        is then the one a window-by-window run gives (a step whose audio nobody reads)."""
        self.rng.standard_normal((num_mics, self.config.n_samples), dtype=np.float32)

    def _ringtone_at(self, t_last: np.ndarray) -> np.ndarray:
        """Ringtone over the window for each path's retarded end time `t_last` (P, M) -> (P, M, n) float32."""
        cycle = self.config.cycle_s
        # Reduce the few end times to one cycle first (float64), so the big array never holds large times.
        start = np.mod(t_last, cycle)[:, :, None] + self._offsets
        return _ringtone_in_cycle(start - cycle * np.floor(start / cycle), self.config)

    def _paths(self, sources: np.ndarray, mic_pos: np.ndarray, mic_axis: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude (1/r, directional gain, reflection) and time of flight of each (path, mic): (P, M) each."""
        offset = sources[:, None, :] - mic_pos[None, :, :]  # (P, M, 3), mic -> source
        r = np.maximum(np.linalg.norm(offset, axis=-1), self.config.min_distance)
        cos_theta = np.einsum("pmd,md->pm", offset, mic_axis) / r
        gain = 0.5 * (1.0 + cos_theta) if self.config.mic_pattern == "cardioid" else np.ones_like(r)
        path_coeff = np.array([1.0, self.config.reflection_coeff])[:, None]
        amplitude = self.config.source_level * path_coeff * gain / r
        return amplitude, r / self.config.speed_of_sound


def _check_mics(mic_pos: np.ndarray, mic_axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mic_pos = np.asarray(mic_pos, dtype=np.float64)
    mic_axis = np.asarray(mic_axis, dtype=np.float64)
    if mic_pos.ndim != 2 or mic_pos.shape[1] != 3:
        raise ValueError(f"mic_pos must have shape (M, 3), got {mic_pos.shape}")
    if mic_axis.shape != mic_pos.shape:
        raise ValueError(f"mic_axis must have shape {mic_pos.shape} like mic_pos, got {mic_axis.shape}")
    norms = np.linalg.norm(mic_axis, axis=1)
    if not np.allclose(norms, 1.0, atol=1e-3):
        raise ValueError(f"mic_axis rows must be unit vectors, got norms {norms.round(4).tolist()}")
    return mic_pos, mic_axis
