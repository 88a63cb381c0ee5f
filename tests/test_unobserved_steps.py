"""Steps whose observation nobody reads (`ppsmm.envs.step_unobserved`, an evaluation's steps inside a chunk) skip
the rendering but advance every sensor stream as observing would: what is observed afterwards is bit for bit what
observing at every step gives."""
import numpy as np
import pytest

from ppsmm.envs import make_task, step_unobserved

EVERY = 8  # the action spec's execute_steps: an evaluation observes one step in eight


def _steps(task: str, seed: int, observe_all: bool, steps: int = 48) -> list[tuple]:
    env = make_task(task)
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, env.action_spec.dim)).astype(np.float32)
    seen = [("reset", obs)]
    for t, action in enumerate(actions):
        observed = observe_all or (t + 1) % EVERY == 0
        obs, reward, terminated, truncated, info = env.step(action) if observed else step_unobserved(env, action)
        seen.append((reward, terminated, truncated, info.get("success")))
        if (t + 1) % EVERY == 0:
            seen.append(("observed", obs))
        if terminated or truncated:
            break
    env.close()
    return seen


def _same(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        if x[0] in ("reset", "observed"):
            assert x[0] == y[0] and x[1].keys() == y[1].keys()
            for key in x[1]:
                np.testing.assert_array_equal(x[1][key], y[1][key], err_msg=key)
        else:
            assert x == y


@pytest.mark.parametrize("task", ["phone", "marble", "pre-phone-lift-blue"])
def test_an_unobserved_step_changes_no_later_observation(task):
    _same(_steps(task, 7, observe_all=True), _steps(task, 7, observe_all=False))


def test_an_unobserved_step_returns_no_observation_and_a_plain_env_still_steps():
    env = make_task("phone")
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = step_unobserved(env, np.zeros(4, np.float32))
    assert obs is None and reward == 0.0 and not terminated and "success" in info

    class Plain:  # an env without `skips_observations` (e.g. a plugin's own class) steps as usual
        def step(self, action):
            return {"x": 1}, 1.0, True, False, {"success": True}

    assert step_unobserved(Plain(), None) == (None, 1.0, True, False, {"success": True})


def test_a_task_whose_extra_sensor_draws_noise_is_observed_in_full_unless_it_says_how_to_skip():
    """A subclass that adds a noisy sensor without overriding `skip_observation`: the default observes and drops,
    so its stream is still advanced and later observations are unchanged."""
    from tasks.suite import PhoneLiftTask

    class Noisy(PhoneLiftTask):
        def extra_observations(self, front):
            return {"state/noise": self.sensor_rng.standard_normal(3).astype(np.float32)}

    def run(observe_all: bool) -> list[np.ndarray]:
        env = Noisy(Noisy.Config())
        env.reset(seed=3)
        out = []
        for t in range(16):
            obs = env.step(np.zeros(4, np.float32))[0] if observe_all or t % 4 == 3 else \
                step_unobserved(env, np.zeros(4, np.float32))[0]
            if t % 4 == 3:
                out.append(obs["state/noise"])
        return out

    np.testing.assert_array_equal(np.stack(run(True)), np.stack(run(False)))
