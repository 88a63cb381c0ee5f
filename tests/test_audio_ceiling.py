"""The audio ceiling on Phone (ppsmm.diagnostics.audio_ceiling): the candidates' expected windows reproduce the
observation up to the task's noise, and a decoder that knows the phones' positions reads the ringing one."""
import json

from ppsmm.diagnostics.audio_ceiling import RULES, audio_ceiling, candidate_windows, main
from ppsmm.envs import make_task


def test_the_ringing_phones_expected_window_is_the_observation_less_its_noise():
    env = make_task("phone")
    try:
        obs, _ = env.reset(seed=1000)
        names, windows = candidate_windows(env, noise=False)
        residual = obs["audio/mics"] - windows[names.index(f"phone{env.ringing}")]
        noise_std = env.config.audio.noise_std
        assert abs(float(residual.std()) / noise_std - 1.0) < 0.05  # white noise of the task's std, nothing else
        others = [w for n, w in zip(names, windows) if n != f"phone{env.ringing}"]
        assert all(float((obs["audio/mics"] - w).std()) > 3 * noise_std for w in others)  # a silent phone differs
    finally:
        env.close()


def test_exact_positions_read_the_ringing_phone_and_a_wrong_map_does_not(tmp_path):
    exact = audio_ceiling(range(1000, 1006))
    assert set(exact["rules"]) == set(RULES)
    assert exact["rules"]["waveform"]["right"] == exact["rules"]["levels"]["right"] == 6
    lost = audio_ceiling(range(1000, 1006), position_noise=2.0)  # phones assumed metres from where they are
    assert lost["rules"]["waveform"]["right"] < 6
    out = tmp_path / "ceiling.json"
    main(["--episodes", "2", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["seeds"] == [1000, 1001] and written["position_noise"] == 0.0
    assert all(set(r["picks"]) == set(RULES) and r["ringing"].startswith("phone") for r in written["per_seed"])
