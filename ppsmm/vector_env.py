"""`VectorTask`: E copies of one registered task, each in its own process (parallel demo collection and evaluation).

Workers are started with the 'spawn' method: a MuJoCo EGL/OSMesa context cannot cross a fork, so every worker
builds its task (and, on first render, its GL context) itself. There is no auto-reset: the caller resets the
environments it wants, with the seeds it wants, so episode i keeps seed i exactly as in the single-process env.
"""
from __future__ import annotations

import multiprocessing as mp
from typing import Any

import numpy as np

from ppsmm.envs import make_task, step_unobserved
from ppsmm.plugins import load_plugins, loaded_plugins
from ppsmm.registry import RegistryError


def _worker(conn: Any, name: str, overrides: dict[str, Any], plugins: list[str]) -> None:
    try:
        task = _build(name, overrides, plugins)
    except Exception as error:  # noqa: BLE001 (sent to the parent, which raises it)
        conn.send(error)
        return
    state: dict[str, Any] = {"expert": None}
    conn.send({"sensor_specs": task.sensor_specs, "action_spec": task.action_spec,
               "instruction": task.instruction, "max_steps": task.max_steps})
    try:
        while True:
            command, arg = conn.recv()
            if command == "close":
                break
            try:
                conn.send(_handle(task, state, command, arg))
            except Exception as error:  # noqa: BLE001 (a bad action must not kill the worker)
                conn.send(error)
    finally:
        task.close()
        conn.close()


def _build(name: str, overrides: dict[str, Any], plugins: list[str]) -> Any:
    """The task in a spawned worker, which starts bare: the registry imports a built-in task's package; a task it
    does not know is looked for again after importing the parent's plugins (only then, so a built-in task never
    depends on them)."""
    try:
        return make_task(name, **overrides)
    except RegistryError:
        if not plugins:
            raise
    load_plugins(plugins, needed_by=f"task {name!r} in an environment worker")
    return make_task(name, **overrides)


def _handle(task: Any, state: dict[str, Any], command: str, arg: Any) -> Any:
    if command == "reset":
        return task.reset(seed=arg)
    if command == "step":
        return task.step(arg)
    if command == "advance":  # a step whose observation nobody reads (`ppsmm.envs.step_unobserved`)
        return step_unobserved(task, arg)
    if command == "perturb":
        return task.perturb()
    if command == "privileged":  # the oracle's simulator state, asked for only by a privileged policy
        return task.privileged()
    if command == "expert":
        state["expert"] = task.expert(np.random.default_rng(arg))
        return None
    if command == "expert_act":
        if state["expert"] is None:
            raise RuntimeError("call start_experts(seeds) before expert_actions()")
        return state["expert"].act(task)
    raise ValueError(f"unknown worker command {command!r}")


class VectorTask:
    """E subprocess copies of the registered task `name` built with `overrides`; a task registered by a plugin
    module (`--plugin`, an entry point, `ppsmm.plugins.load_plugins`) is registered in every worker as well."""

    def __init__(self, name: str, overrides: dict[str, Any] | None = None, num_envs: int = 2,
                 start_method: str = "spawn"):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        ctx = mp.get_context(start_method)
        plugins = loaded_plugins()  # a spawned worker starts bare: it imports the parent's plugins again
        self.num_envs = num_envs
        self._conns, self._procs = [], []
        for _ in range(num_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, name, dict(overrides or {}), plugins), daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        meta = [self._recv(c) for c in self._conns]
        self.sensor_specs = meta[0]["sensor_specs"]
        self.action_spec = meta[0]["action_spec"]
        self.instruction = meta[0]["instruction"]
        self.max_steps = meta[0]["max_steps"]

    def reset(self, seeds: list[int]) -> list[dict[str, np.ndarray]]:
        """Reset every environment, env i with seeds[i]; returns the E initial observations."""
        self._check_len("seeds", len(seeds))
        return [obs for obs, _ in self._call("reset", [int(s) for s in seeds])]

    def step(self, actions: np.ndarray) -> tuple[list[dict], np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step every environment. actions (E, action dim) -> (obs list, rewards (E,), terminated (E,), truncated (E,),
        infos)."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.action_spec.dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.action_spec.dim}), got {actions.shape}")
        results = self._call("step", list(actions))
        obs, rew, term, trunc, infos = zip(*results)
        return list(obs), np.array(rew, np.float32), np.array(term), np.array(trunc), list(infos)

    def submit(self, index: int, command: str, arg: Any = None) -> None:
        """Send one command ("reset" with a seed, "step" or "advance" with an action, "perturb", "privileged") to
        environment `index` without waiting: submit to several, then collect each with `result`, and they run in
        parallel."""
        self._conns[index].send((command, arg))

    def result(self, index: int) -> Any:
        """The answer to the command last submitted to environment `index` (its exception is raised here)."""
        return self._recv(self._conns[index])

    def start_experts(self, seeds: list[int]) -> None:
        """Create each worker's scripted expert with `default_rng(seeds[i])` (call after `reset`)."""
        self._check_len("seeds", len(seeds))
        self._call("expert", [int(s) for s in seeds])

    def expert_actions(self) -> np.ndarray:
        """(E, action dim) actions of the workers' experts for their current states."""
        return np.stack(self._call("expert_act", [None] * self.num_envs))

    def close(self) -> None:
        for conn, proc in zip(self._conns, self._procs):
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            proc.join(timeout=10)
            conn.close()
        self._conns, self._procs = [], []

    def __enter__(self) -> "VectorTask":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _call(self, command: str, args: list[Any]) -> list[Any]:
        for conn, arg in zip(self._conns, args):
            conn.send((command, arg))
        return [self._recv(c) for c in self._conns]

    @staticmethod
    def _recv(conn: Any) -> Any:
        value = conn.recv()
        if isinstance(value, Exception):
            raise value
        return value

    def _check_len(self, what: str, n: int) -> None:
        if n != self.num_envs:
            raise ValueError(f"{what} must have {self.num_envs} entries, got {n}")
