"""The audio ceiling on Phone (tasks.audio_ceiling): the candidates' expected windows reproduce the
observation up to the task's noise, and a decoder that knows the phones' positions reads the ringing one."""
import json

import pytest

from tasks.audio_ceiling import RULES, against_first_chunk, audio_ceiling, candidate_windows, main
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


def test_first_chunks_are_split_by_whether_the_audio_reads_the_seed():
    ceiling = {"seeds": [1, 2, 3, 4], "per_seed": [
        {"seed": s, "ringing": ring, "picks": {"levels": pick}}
        for s, ring, pick in [(1, "phone0", "phone0"), (2, "phone1", "phone1"), (3, "phone2", "phone0"),
                              (4, "phone0", "phone0")]]}
    first_chunk = {"candidates": ["phone0", "phone1", "phone2"], "right": [0, 1, 2, 0],
                   "rows": {"p": {"per_seed": ["phone0", "phone2", "phone2", "phone0"]}}}
    assert against_first_chunk(ceiling, first_chunk)["p"] == {
        "right": 3, "readable_seeds": 3, "right_share_where_readable": 2 / 3, "right_share_where_not": 1.0}
    with pytest.raises(ValueError, match="first_chunk: its seeds' ringing phones differ"):
        against_first_chunk(ceiling, dict(first_chunk, right=[1, 1, 2, 0]))
