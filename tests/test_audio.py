"""The physical microphone model (tasks/audio.py): 1/r, time of flight, directivity, determinism, cost."""
from __future__ import annotations

import time

import numpy as np
import pytest

from tasks.audio import AudioConfig, AudioSimulator, ringtone

QUIET = dict(noise_std=0.0, reflection_coeff=0.0, mic_pattern="omni")
HALF = np.sqrt(0.5)


def rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2, axis=-1))


def level_difference_db(config: AudioConfig, source: np.ndarray, axes: np.ndarray) -> float:
    """Left-minus-right level (dB) of a 6 cm stereo pair at 0.3 m above the table (docs/design.md sec. 2)."""
    mics = np.array([[-0.03, 0.0, 0.3], [0.03, 0.0, 0.3]])
    window = AudioSimulator(config, np.random.default_rng(0)).window(2.0, source, mics, axes, table_z=0.0)
    left, right = rms(window)
    return float(20 * np.log10(left / right))


def test_shape_dtype_and_window_timing():
    config = AudioConfig()
    sim = AudioSimulator(config, np.random.default_rng(0))
    out = sim.window(1.0, np.array([0.3, 0.2, 0.1]), np.zeros((2, 3)), np.tile([0.0, 1.0, 0.0], (2, 1)), 0.0)
    assert out.shape == (2, 3200) and out.dtype == np.float32
    assert np.all(np.isfinite(out))


def test_one_over_r_doubling_distance_halves_rms():
    # window_s equals one ring cycle, so the RMS does not depend on where in the cycle the window falls.
    sim = AudioSimulator(AudioConfig(**QUIET), np.random.default_rng(0))
    mic, axis = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    near = rms(sim.window(3.0, np.array([0.4, 0.0, 0.0]), mic, axis, table_z=-10.0))[0]
    far = rms(sim.window(3.0, np.array([0.8, 0.0, 0.0]), mic, axis, table_z=-10.0))[0]
    assert near > 0.1
    assert far / near == pytest.approx(0.5, rel=1e-3)


def test_time_of_flight_matches_cross_correlation_lag():
    config = AudioConfig(**QUIET)
    sim = AudioSimulator(config, np.random.default_rng(0))
    source = np.zeros(3)
    mics = np.array([[0.30, 0.0, 0.0], [0.46, 0.0, 0.0]])  # 0.16 m further: 7.46 samples later
    out = sim.window(5.0, source, mics, np.tile([-1.0, 0.0, 0.0], (2, 1)), table_z=-10.0).astype(np.float64)
    expected = (0.46 - 0.30) / config.speed_of_sound * config.sample_rate
    # The 1 kHz fundamental repeats every 16 samples, so search lags within half a period of zero.
    lags = np.arange(-8, 9)
    scores = [np.corrcoef(out[0, 8:-8], np.roll(out[1], -lag)[8:-8])[0, 1] for lag in lags]
    assert abs(lags[int(np.argmax(scores))] - expected) < 1.0


def test_fractional_delay_is_not_rounded():
    # Moving the source by a tenth of a sample's travel must change the signal: no integer-sample rounding.
    config = AudioConfig(**QUIET)
    sim = AudioSimulator(config, np.random.default_rng(0))
    mic, axis = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    step = 0.1 * config.speed_of_sound / config.sample_rate
    a = sim.window(1.0, np.array([0.5, 0.0, 0.0]), mic, axis, -10.0)
    b = sim.window(1.0, np.array([0.5 + step, 0.0, 0.0]), mic, axis, -10.0)
    assert np.max(np.abs(a - b)) > 1e-3


def test_cardioid_pair_tells_left_from_right():
    config = AudioConfig(noise_std=0.0)  # cardioid, table reflection on
    axes = np.array([[-HALF, HALF, 0.0], [HALF, HALF, 0.0]])  # +-45 deg from forward (+y)
    left = level_difference_db(config, np.array([-0.5, 0.1, 0.3]), axes)
    right = level_difference_db(config, np.array([0.5, 0.1, 0.3]), axes)
    assert 10.0 < left < 18.0, left
    assert -18.0 < right < -10.0, right


def test_omni_pair_barely_differs():
    config = AudioConfig(noise_std=0.0, mic_pattern="omni")
    axes = np.array([[-HALF, HALF, 0.0], [HALF, HALF, 0.0]])
    diff = level_difference_db(config, np.array([-0.5, 0.1, 0.3]), axes)
    assert 0.2 < diff < 2.5, diff  # docs/design.md sec. 2: omni capsules 6 cm apart give only 1-2 dB


def test_table_reflection_adds_an_image_source():
    mic, axis = np.array([[0.0, 0.0, 0.1]]), np.array([[0.0, 0.0, -1.0]])
    source = np.array([0.3, 0.0, 0.1])
    dry = AudioSimulator(AudioConfig(noise_std=0.0, reflection_coeff=0.0), np.random.default_rng(0))
    wet = AudioSimulator(AudioConfig(noise_std=0.0, reflection_coeff=0.5), np.random.default_rng(0))
    assert not np.allclose(dry.window(1.0, source, mic, axis, 0.0), wet.window(1.0, source, mic, axis, 0.0))


def test_noise_only_and_determinism():
    config = AudioConfig()
    mics, axes = np.zeros((2, 3)), np.tile([0.0, 1.0, 0.0], (2, 1))
    noise = AudioSimulator(config, np.random.default_rng(3)).window(1.0, None, mics, axes, 0.0)
    assert rms(noise) == pytest.approx([config.noise_std] * 2, rel=0.1)
    runs = [AudioSimulator(config, np.random.default_rng(seed)).window(1.0, np.ones(3), mics, axes, 0.0)
            for seed in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_ringtone_is_bounded_and_gated():
    config = AudioConfig()
    t = np.linspace(0.0, 2 * config.cycle_s, 20001)
    s = ringtone(t, config)
    assert np.max(np.abs(s)) <= 1.0 + 1e-6
    silent = (np.mod(t, config.cycle_s) > 2 * config.tone_s + 1e-4)
    assert np.all(s[silent] == 0.0)


def test_bad_inputs_name_the_argument():
    sim = AudioSimulator(AudioConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="mic_axis"):
        sim.window(1.0, np.zeros(3), np.zeros((2, 3)), np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError, match="source_pos"):
        sim.window(1.0, np.zeros(2), np.zeros((2, 3)), np.tile([1.0, 0, 0], (2, 1)), 0.0)
    with pytest.raises(ValueError, match="mic_pattern"):
        AudioConfig(mic_pattern="figure8")


def test_cost_per_window():
    # docs/design.md sec. 2 budget: under 1 ms a control step (measured ~0.4 ms); generous bound for a shared box.
    sim = AudioSimulator(AudioConfig(), np.random.default_rng(0))
    mics = np.array([[-0.03, 0.0, 0.3], [0.03, 0.0, 0.3]])
    axes = np.array([[-HALF, HALF, 0.0], [HALF, HALF, 0.0]])
    sim.window(0.0, np.ones(3), mics, axes, 0.0)
    start = time.perf_counter()
    for i in range(100):
        sim.window(10.0 + i / 15, np.array([0.2, 0.4, 0.0]), mics, axes, 0.0)
    assert (time.perf_counter() - start) / 100 < 5e-3


def test_every_observation_window_holds_both_tones_of_the_ring_cadence():
    # The window must be at least one ring cycle long, or some observations would hear only one tone (or silence).
    cfg = AudioConfig()
    assert cfg.window_s >= cfg.cycle_s
    sr = cfg.sample_rate
    for start in np.linspace(0.0, 1.0, 23):
        t = start + np.arange(int(cfg.window_s * sr)) / sr
        spectrum = np.abs(np.fft.rfft(ringtone(t, cfg)))
        freqs = np.fft.rfftfreq(len(t), 1.0 / sr)
        band = lambda f: spectrum[np.abs(freqs - f) < 30].max()  # noqa: E731
        assert band(cfg.tone_a_hz) > 10 * np.median(spectrum) and band(cfg.tone_b_hz) > 10 * np.median(spectrum)


def test_audio_token_mode_keeps_time_and_frequency():
    import torch

    import encoders  # noqa: F401
    from ppsmm import ENCODERS

    torch.manual_seed(0)
    enc = ENCODERS.get("audio")((2, 3200), out_dim=32, tokens=True, token_grid=(8, 4))
    assert enc.output_shape() == (32, 32)
    t = torch.arange(3200) / 16000.0
    early = torch.sin(2 * torch.pi * 1000 * t) * (t < 0.1)
    late = torch.sin(2 * torch.pi * 1000 * t) * (t >= 0.1)
    x = torch.stack([early, late])[:, None].expand(2, 2, 3200).contiguous()
    with torch.no_grad():
        tokens = enc(x)
    assert tokens.shape == (2, 32, 32)
    # Same tone, other half of the window: the time cells differ, so the tokens must differ cell by cell.
    grid = (tokens[0] - tokens[1]).norm(dim=-1).view(8, 4)
    assert grid[:, 0].mean() > 0 and grid[:, -1].mean() > 0
