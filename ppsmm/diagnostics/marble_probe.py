"""Does the point-cloud pathway localise Marble's camouflaged marbles? A probe of a network's frozen tokens.

Most failures of every learned policy on Marble close the gripper away from every marble. This asks whether the
features the proxy conditions on know where the marbles are: each layout's first observation is encoded by the
frozen network (`FlowPolicy.condition`, tokens `(T, D)`), and a ridge regression (or, `--readout rbf`, kernel
ridge: `ppsmm.diagnostics.probe.fit_predict`, its parameters picked from `GRIDS` by 5-fold cross-validation over
layouts) from a group of tokens to the marbles' table positions is fitted on training layouts and read on held-out
ones; `--readout attention` pools over the group's tokens as a set (`ppsmm.diagnostics.set_readout`), for
encoders whose tokens come in no fixed order (`pointcloud-groups`).

Marbles are interchangeable, so the target is made order-invariant in two steps: the regression is fitted to the
marbles sorted by x (a canonical order, a function of the set alone: `canonical_order`), and a prediction is scored
by the best matching of its M predicted positions to the M marbles (the assignment of least total distance over
all M! of them: `matched_errors`), so a probe is never charged for naming the marbles in another order.

Train rows: the first observations of the demo layouts (seeds 0-49 are the demos' own initial states;
`--train-seeds` sets the range, e.g. 0:500 for more layouts); test rows: the validation layouts (3000-3099). Per
token group (`pointcloud`: the `pointcloud/*` key's token; `all`; `no-pointcloud`: what RGB and state alone say)
the report gives the mean and median error per marble in cm and the share of marbles within one marble radius
(1.5 cm) and within two. Two controls: `prior`, the training mean of the sorted positions predicted for every layout
(no features), and `cloud_geometry`, a fixed geometric readout of the raw cloud with no learning (the densest
marble-tall clusters away from the cup: `tasks.marble_cloud`), which tells whether the cloud holds the answer at all.
And one look inside: `pooled_by_marbles`, how many of the PointNet's max-pooled channels a marble's point wins.

    ppsmm study marble-probe --run RUN_OR_MODEL_DIR [--proxy task|reference] [--fresh] --out probe.json
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ppsmm.checkpoint import write_json
from ppsmm.diagnostics.marble_networks import PROXIES, TASK, load_network, model_dir
from ppsmm.diagnostics.probe import READOUTS, fit_predict, probe_seeds, token_groups
from ppsmm.diagnostics.set_readout import fit_predict_sets
from ppsmm.fusion import to_tensors
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.registry import TASKS
from ppsmm.versioning import commit_at_start

MODALITY = "pointcloud"
MARBLE_READOUTS = (*READOUTS, "attention")
"""the ridge readouts of a fixed vector, and attention pooling over a token set (`ppsmm.diagnostics.set_readout`)."""
CLOUD_KEY = "pointcloud/front"
BATCH = 64
# Wider than the Phone probe's grids, which put the point-cloud token's optimum at their edge (measured on the
# marble-1k proxies: ridge 0.01 and kernel strength 0.001 at width 4, the weakest and widest they offer).
GRIDS = {"linear": [10.0 ** e for e in range(-5, 5)],
         "rbf": [(10.0 ** e, scale) for e in range(-6, 1) for scale in (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)]}


def layout_rows(seeds: Sequence[int]) -> dict[str, Any]:
    """Each seed's first Marble observation: `{"obs": {key: (N, *shape)}, "marbles": (N, M, 2), "seed": (N,)}`,
    the marbles in the task's order."""
    layouts = TASKS.get(TASK).first_layouts(list(seeds))
    obs = {k: np.stack([o[k] for o, _ in layouts]) for k in layouts[0][0]}
    return {"obs": obs, "marbles": np.stack([m for _, m in layouts]), "seed": np.array([int(s) for s in seeds])}


def split_rows(rows: Mapping[str, Any], count: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """`layout_rows` -> its first `count` rows and the rest (one environment renders both sets)."""
    def part(cut: slice) -> dict[str, Any]:
        return {k: ({key: v[cut] for key, v in value.items()} if isinstance(value, dict) else value[cut])
                for k, value in rows.items()}
    return part(slice(0, count)), part(slice(count, None))


@torch.no_grad()
def encode(policy: FlowPolicy, obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """`{key: (N, *shape)}` -> the frozen conditioning tokens `(N, T, D)` float32, `BATCH` rows at a time."""
    keys, rows = policy.obs_encoder.keys, len(next(iter(obs.values())))
    parts = [policy.condition(to_tensors({k: obs[k][i:i + BATCH] for k in keys}, policy.device)).float().cpu()
             for i in range(0, rows, BATCH)]
    return torch.cat(parts).numpy()


def canonical_order(marbles: np.ndarray) -> np.ndarray:
    """`(N, M, 2)` -> the same positions with each row's marbles sorted by x (the regression's target order)."""
    return np.take_along_axis(marbles, np.argsort(marbles[..., 0], axis=1, kind="stable")[..., None], axis=1)


def matched_errors(pred: np.ndarray, marbles: np.ndarray) -> np.ndarray:
    """Per row, the distances `(N, M)` (metres) of the M predictions `(N, M, 2)` to the marbles `(N, M, 2)` under
    the matching of least total distance (every permutation tried: M is at most 3)."""
    count = marbles.shape[1]
    perms = np.array(list(itertools.permutations(range(count))))  # (P, M)
    dist = np.linalg.norm(pred[:, perms] - marbles[:, None], axis=-1)  # (N, P, M): prediction perm[j] to marble j
    best = dist.sum(-1).argmin(1)
    return dist[np.arange(len(pred)), best]


def localisation(errors: np.ndarray, radius: float) -> dict[str, Any]:
    """`{"marbles", "mean_cm", "median_cm", "within_radius", "within_2radius"}` of matched errors (metres)."""
    flat = errors.ravel()
    return {"marbles": int(flat.size), "mean_cm": float(flat.mean() * 100), "median_cm": float(np.median(flat) * 100),
            "within_radius": float((flat <= radius).mean()), "within_2radius": float((flat <= 2 * radius).mean())}


def probe_group(train: Mapping[str, Any], test: Mapping[str, Any], indices: Sequence[int], radius: float,
                readout: str = "linear") -> dict[str, Any]:
    """Fit on `train`'s tokens `indices` (`{"tokens": (N, T, D), "marbles", "seed"}`), read on `test`'s:
    `localisation` of the test rows, plus the cross-validated `strength` and the training rows' `train_mean_cm`."""
    count = train["marbles"].shape[1]
    if readout == "attention":  # over the token set, order-free in the tokens and in the marbles
        t_tr, t_te = (rows["tokens"][:, indices] for rows in (train, test))
        pred, params = fit_predict_sets(t_tr, train["marbles"], train["seed"], np.concatenate([t_te, t_tr]))
    else:
        x_tr, x_te = (rows["tokens"][:, indices].reshape(len(rows["tokens"]), -1) for rows in (train, test))
        y_tr = canonical_order(train["marbles"]).reshape(len(x_tr), -1)
        pred, params = fit_predict(x_tr, y_tr, train["seed"], np.concatenate([x_te, x_tr]), readout, GRIDS[readout])
    pred, tested = pred.reshape(len(pred), count, 2), len(test["tokens"])
    fitted = matched_errors(pred[tested:], train["marbles"])
    return {**localisation(matched_errors(pred[:tested], test["marbles"]), radius), "strength": params,
            "train_mean_cm": float(fitted.mean() * 100)}


def prior(train: Mapping[str, Any], test: Mapping[str, Any], radius: float) -> dict[str, Any]:
    """The probe with no features: the training mean of the x-sorted positions, predicted for every test row."""
    mean = canonical_order(train["marbles"]).mean(0)
    return localisation(matched_errors(np.broadcast_to(mean, test["marbles"].shape), test["marbles"]), radius)


def cloud_geometry(test: Mapping[str, Any], radius: float) -> dict[str, Any]:
    """The no-learning control: Marble's fixed geometric readout of each test row's raw cloud."""
    locate, count = TASKS.get(TASK).locate_marbles, test["marbles"].shape[1]
    pred = np.stack([locate(cloud, count) for cloud in test["obs"][CLOUD_KEY]])
    return localisation(matched_errors(pred, test["marbles"]), radius)


@torch.no_grad()
def pooled_by_marbles(policy: FlowPolicy, rows: Mapping[str, Any], radius: float) -> dict[str, Any] | None:
    """Why a global cloud feature may miss the marbles: the share of the PointNet's max-pooled channels (those
    above zero, i.e. alive after its last ReLU) whose winning point lies within `2 * radius` of a marble's centre,
    beside the share of the cloud's points that do, both averaged over `rows`. None for an encoder without a
    per-point MLP (`point_mlp`, `encoders.pointcloud`)."""
    encoder = policy.obs_encoder.encoders[CLOUD_KEY] if CLOUD_KEY in policy.obs_encoder.encoders else None
    if not hasattr(encoder, "point_mlp"):
        return None
    clouds = torch.as_tensor(rows["obs"][CLOUD_KEY]).to(policy.device)  # (N, P, 3)
    centres = torch.as_tensor(np.concatenate([rows["marbles"], np.full((*rows["marbles"].shape[:2], 1), radius)],
                                             -1), dtype=clouds.dtype, device=clouds.device)  # (N, M, 3): at rest
    near = torch.cdist(clouds, centres).min(-1).values < 2 * radius  # (N, P)
    best = encoder.point_mlp(clouds).max(1)  # (N, C) over points
    alive = best.values > 0
    won = torch.gather(near, 1, best.indices) & alive
    return {"channels_won": float((won.sum(1) / alive.sum(1).clamp_min(1)).mean()),
            "points_near": float(near.float().mean()), "channels_alive": float(alive.float().mean())}


def run_probe(policy: FlowPolicy, train_seeds: Sequence[int], test_seeds: Sequence[int], readout: str = "linear"
              ) -> dict[str, Any]:
    """`{"groups": {group: probe_group}, "prior", "cloud_geometry", "readout", "radius_cm", "train_seeds",
    "test_seeds", "pooled_by_marbles"}` for `policy`'s `pointcloud`, `all` and `no-pointcloud` token groups."""
    if readout not in MARBLE_READOUTS:
        raise ValueError(f"--readout: expected one of {list(MARBLE_READOUTS)}, got {readout!r}")
    groups = token_groups(policy, MODALITY)
    radius = float(TASKS.get(TASK).marble_radius)
    train, test = split_rows(layout_rows([*train_seeds, *test_seeds]), len(train_seeds))
    for rows in (train, test):
        rows["tokens"] = encode(policy, rows["obs"])
    return {"task": TASK, "readout": readout, "radius_cm": radius * 100,
            "train_seeds": [int(s) for s in train_seeds], "test_seeds": [int(s) for s in test_seeds],
            "order": "regressed on the marbles sorted by x; scored by the best matching of predictions to marbles",
            "groups": {g: probe_group(train, test, idx, radius, readout) for g, idx in groups.items()},
            "prior": prior(train, test, radius), "cloud_geometry": cloud_geometry(test, radius),
            "pooled_by_marbles": pooled_by_marbles(policy, test, radius)}


def _line(name: str, r: Mapping[str, Any]) -> str:
    return (f"{name:>14}: mean {r['mean_cm']:5.2f} cm, median {r['median_cm']:5.2f} cm, within r "
            f"{r['within_radius']:.0%}, within 2r {r['within_2radius']:.0%}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a Marble run folder, a stage folder or a model folder")
    p.add_argument("--proxy", choices=PROXIES, default="task", help="which proxy of a run folder (PPS: task proxy "
                   "or reference; other methods: task, their network)")
    p.add_argument("--fresh", action="store_true", help="probe the config's random initialisation instead")
    p.add_argument("--fresh-seed", type=int, default=0, help="torch seed of the --fresh initialisation")
    p.add_argument("--train-seeds", default="0:50", help="START:STOP layouts fitted on (0:50: the demos')")
    p.add_argument("--test-seeds", default="3000:3100", help="START:STOP layouts read on (the validation ones)")
    p.add_argument("--readout", choices=MARBLE_READOUTS, default="linear",
                   help="linear: ridge regression; rbf: Gaussian-kernel ridge; attention: learned queries pooling "
                        "over the token set (for an encoder of several tokens, e.g. pointcloud-groups)")
    p.add_argument("--out", type=Path, required=True, help="result JSON")
    args = p.parse_args(argv)
    commit = commit_at_start()
    train, test = probe_seeds(p, args)
    if len(train) < 2:
        p.error(f"--train-seeds: expected at least 2 layouts to cross-validate, got {args.train_seeds!r}")
    torch.set_num_threads(1)
    try:
        model, name = model_dir(args.run, args.proxy)
        policy = load_network(model, args.fresh, args.fresh_seed)
    except ValueError as exc:
        p.error(str(exc))
    result = run_probe(policy, train, test, args.readout)
    result.update(run=str(args.run), model=str(model), network="fresh" if args.fresh else name, of=name,
                  fresh=args.fresh, fresh_seed=args.fresh_seed if args.fresh else None, commit=commit)
    write_json(args.out, result)
    print(f"{result['network']} ({model}), {args.readout} readout, {len(train)} training layouts, {len(test)} test")
    for group, r in result["groups"].items():
        print(_line(group, r))
    print(_line("prior", result["prior"]))
    print(_line("cloud geometry", result["cloud_geometry"]))
    pooled = result["pooled_by_marbles"]
    if pooled is not None:
        print(f"max-pooled channels won by a marble point: {pooled['channels_won']:.1%} (the cloud's points near a "
              f"marble: {pooled['points_near']:.1%}; channels alive: {pooled['channels_alive']:.0%})")


if __name__ == "__main__":
    main()
