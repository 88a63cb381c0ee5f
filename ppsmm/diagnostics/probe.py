"""Does a proxy's conditioning carry where the ringing phone is? A linear probe on its frozen tokens (Phone).

The audio ceiling (`tasks.audio_ceiling`) shows the first audio window names the ringing phone on every seed when
the phones' positions are known, yet the task proxy's first chunk heads there on only ~60% of new seeds
(`ppsmm.diagnostics.first_chunk`). This splits the gap between the proxy's encoders and its action expert: for each
seed, each phone in turn is made the ringing one (`ringing_index`), the first observation is encoded by the frozen
network (`FlowPolicy.condition`, tokens `(T, D)`), and a ridge regression from a group of tokens to the ringing
phone's table position `(x, y)` is fitted on training seeds and read on held-out ones. A prediction is right when
the nearest phone to it is the ringing one. High accuracy with a weak first chunk: the features hold the answer
and the expert does not use it; chance-level accuracy: the encoders lose it.

Groups: `all` tokens, `audio` (the `audio/*` keys' tokens) and `no-audio` (the rest: what vision and state alone
say, the control for the layout's prior), and `spectrogram`: the same probe on the audio encoder's input (each
microphone's log-mel level averaged over the window, and the level differences), which tells what the learned
features keep of what they are given. The ridge strength is picked by 5-fold cross-validation over training
seeds (folds never split one seed's variants).

`--readout rbf` swaps the linear map for kernel ridge regression with a Gaussian kernel (strength and bandwidth
picked by the same cross-validation): a nonlinear readout of the same tokens, which tells an answer the tokens
hold only nonlinearly (an expert could still use it) from one they do not hold at all. `--curve 25,50,100,200`
refits the probe on the first N training seeds of each count: how many layouts a readout needs to find what it
finds, against the 50 the demos give the task proxy.

    python -m ppsmm.diagnostics.probe --run RUN --train-seeds 2000:2200 --test-seeds 1000:1100 --out probe.json
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ppsmm.registry import TASKS
from ppsmm.checkpoint import write_json
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.versioning import commit_at_start

RIDGE_GRID = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
"""Ridge strengths tried, relative to the feature count (features are standardised, so the scale is shared)."""
RBF_SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
"""Gaussian-kernel widths tried, as multiples of the median squared distance between training rows."""
RBF_STRENGTHS = (1e-3, 1e-2, 1e-1, 1.0)
"""Kernel ridge strengths tried (the kernel's diagonal is 1, so the scale is shared)."""
READOUTS = ("linear", "rbf")
FOLDS = 5
AUDIO_KEY = "audio/mics"
SPECTROGRAM = "spectrogram"
"""The pseudo-network whose 'tokens' are the audio encoder's input channels (`_spectrogram_levels`)."""


def encode_variants(policies: Mapping[str, FlowPolicy], seeds: Sequence[int], task: str = "phone"
                    ) -> dict[str, Any]:
    """Each seed's first observation with each phone ringing in turn, encoded by every policy.

    Returns `{"tokens": {name: (S * P, T, D)}, "target": (S * P, 2), "phones": (S * P, P, 2), "ringing": (S * P,),
    "seed": (S * P,)}`: row `s * P + r` is seed `s` with phone `r` ringing; `phones` the table positions of the
    seed's phones in the task's order, `ringing` the row's index into them.
    """
    spectrogram = next((p.obs_encoder.encoders[AUDIO_KEY] for p in policies.values()
                        if AUDIO_KEY in p.obs_encoder.encoders), None)
    tokens: dict[str, list[np.ndarray]] = {n: [] for n in [*policies, *([SPECTROGRAM] if spectrogram else [])]}
    target, phones, ringing, seed_of = [], [], [], []
    for seed in seeds:
        for ring, (obs, where) in enumerate(TASKS.get(task).ringing_variants(seed)):
            with torch.no_grad():
                for name, policy in policies.items():
                    batch = {k: torch.as_tensor(v[None]) for k, v in obs.items() if k in policy.obs_encoder.keys}
                    tokens[name].append(policy.condition(batch)[0].float().cpu().numpy())
                if spectrogram is not None:
                    tokens[SPECTROGRAM].append(_spectrogram_levels(spectrogram, obs[AUDIO_KEY]))
            target.append(where[ring]), phones.append(where), ringing.append(ring), seed_of.append(int(seed))
    return {"tokens": {n: np.stack(t) for n, t in tokens.items()}, "target": np.stack(target),
            "phones": np.stack(phones), "ringing": np.array(ringing), "seed": np.array(seed_of)}


def _spectrogram_levels(encoder: Any, audio: np.ndarray) -> np.ndarray:
    """The audio encoder's own input, averaged over its frames: `(C, n_mels)` (each microphone's log-mel level and
    the level differences), the control for what the learned audio features keep of it."""
    return encoder.spectrogram_channels(torch.as_tensor(audio[None]))[0].mean(-1).float().numpy()


def token_groups(policy: FlowPolicy, modality: str = "audio") -> dict[str, list[int]]:
    """`{"all", modality, "no-" + modality}` -> token indices, from the encoder's `token_layout` (key -> first,
    count): every token, the `modality/*` keys' tokens, and the rest."""
    layout = policy.obs_encoder.token_layout
    own = [i for k, (first, n) in layout.items() if k.startswith(f"{modality}/") for i in range(first, first + n)]
    every = list(range(policy.obs_encoder.token_count))
    if not own:
        raise ValueError(f"probe: the policy has no {modality}/* tokens (keys {sorted(layout)})")
    return {"all": every, modality: own, f"no-{modality}": [i for i in every if i not in set(own)]}


def _standardise(train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    mean, std = train.mean(0), train.std(0) + 1e-6
    return [(x - mean) / std for x in (train, *others)]


def ridge_fit(x: np.ndarray, y: np.ndarray, strength: float) -> tuple[np.ndarray, np.ndarray]:
    """Weights `(F, K)` and bias `(K,)` minimising `|x w + b - y|^2 + strength * F * |w|^2`, solved in the dual
    (`N << F` here: 600 rows of up to ~5k features)."""
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc = x - x_mean
    gram = xc @ xc.T + strength * x.shape[1] * np.eye(len(x))
    w = xc.T @ np.linalg.solve(gram, y - y_mean)
    return w, y_mean - x_mean @ w


def nearest_right(pred: np.ndarray, phones: np.ndarray, ringing: np.ndarray) -> np.ndarray:
    """Per row: is the phone nearest the predicted position the ringing one? `(N, 2)`, `(N, P, 2)`, `(N,)`."""
    dist = np.linalg.norm(phones - pred[:, None], axis=-1)
    return dist.argmin(1) == ringing


class Readout(NamedTuple):
    """A readout as cross-validation uses it: `prepare(x_train, x_new)` computes what every grid point shares
    (the kernel's distances), `predict(prepared, y_train, params)` fits one grid point and predicts `x_new`."""
    prepare: Callable[[np.ndarray, np.ndarray], Any]
    predict: Callable[[Any, np.ndarray, Any], np.ndarray]
    grid: list[Any]


def _ridge_predict(xs: tuple[np.ndarray, np.ndarray], y: np.ndarray, strength: float) -> np.ndarray:
    w, b = ridge_fit(xs[0], y, strength)
    return xs[1] @ w + b


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`|a_i - b_j|^2`, `(N, F)`, `(M, F)` -> `(N, M)`."""
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T, 0.0)


def rbf_predict(d_train: np.ndarray, d_new: np.ndarray, y: np.ndarray, strength: float, scale: float) -> np.ndarray:
    """Kernel ridge regression with `k(a, b) = exp(-|a - b|^2 / (scale * median_{i<j} |x_i - x_j|^2))`, from the
    training rows' squared distances `(N, N)` and the new rows' to them `(M, N)`: the predictions `(M, K)` of
    `K alpha + mean(y)` with `alpha = (K + strength I)^-1 (y - mean(y))`."""
    pairs = d_train[np.triu_indices(len(d_train), 1)]
    width = scale * (float(np.median(pairs)) if len(pairs) else 1.0) + 1e-12  # one row: no pair to scale by
    y_mean = y.mean(0)
    alpha = np.linalg.solve(np.exp(-d_train / width) + strength * np.eye(len(d_train)), y - y_mean)
    return np.exp(-d_new / width) @ alpha + y_mean


def _readout(name: str) -> Readout:
    """A readout by name, with the parameter grid its cross-validation searches."""
    if name == "linear":
        return Readout(lambda x, x_new: (x, x_new), _ridge_predict, list(RIDGE_GRID))
    if name == "rbf":
        return Readout(lambda x, x_new: (squared_distances(x, x), squared_distances(x_new, x)),
                       lambda d, y, params: rbf_predict(*d, y, *params),
                       [(lam, sc) for lam in RBF_STRENGTHS for sc in RBF_SCALES])
    raise ValueError(f"probe: readout expected one of {list(READOUTS)}, got {name!r}")


def _cv_pick(x: np.ndarray, y: np.ndarray, seeds: np.ndarray, readout: Readout) -> Any:
    """The grid point with the least held-out squared error over `FOLDS` folds of whole seeds."""
    unique = np.unique(seeds)
    if len(unique) < 2:
        raise ValueError(f"probe: expected at least 2 training seeds to cross-validate, got {len(unique)}")
    count = min(FOLDS, len(unique))
    fold_of = {s: i % count for i, s in enumerate(unique)}
    folds = np.array([fold_of[s] for s in seeds])
    errors = np.zeros(len(readout.grid))
    for f in range(count):
        tr, va = folds != f, folds == f
        prepared = readout.prepare(*_standardise(x[tr], x[va]))
        for i, params in enumerate(readout.grid):
            errors[i] += float(((readout.predict(prepared, y[tr], params) - y[va]) ** 2).sum())
    return readout.grid[int(np.argmin(errors))]


def fit_predict(x_train: np.ndarray, y_train: np.ndarray, seeds: np.ndarray, x_new: np.ndarray,
                readout: str = "linear", grid: Sequence[Any] | None = None) -> tuple[np.ndarray, Any]:
    """Fit `readout` on `(N, F)` -> `(N, K)` rows, its parameters picked by cross-validation over whole `seeds`
    `(N,)` from `grid` (default: the readout's own; `(strength, scale)` pairs for `rbf`), and predict `(M, F)` ->
    `(M, K)`; returns the predictions and the parameters (JSON-ready: `strength`, or `[strength, scale]` for
    `rbf`). Every probe of frozen features (Phone's, Marble's) fits through here."""
    chosen = _readout(readout)
    chosen = chosen if grid is None else chosen._replace(grid=list(grid))
    params = _cv_pick(x_train, y_train, seeds, chosen)
    pred = chosen.predict(chosen.prepare(*_standardise(x_train, x_new)), y_train, params)
    return pred, list(params) if isinstance(params, tuple) else params


def probe(train: Mapping[str, Any], test: Mapping[str, Any], name: str, indices: Sequence[int],
          readout: str = "linear") -> dict[str, Any]:
    """Fit the probe on `train`'s tokens `indices` of network `name` and read it on `test` (both `encode_variants`).

    Returns `{"strength", "right", "rows", "accuracy", "rmse_cm"}` (`rmse_cm`: the predicted position's error;
    `strength`: the cross-validated parameters, `[strength, scale]` for `rbf`).
    """
    x_tr = train["tokens"][name][:, indices].reshape(len(train["target"]), -1)
    x_te = test["tokens"][name][:, indices].reshape(len(test["target"]), -1)
    pred, params = fit_predict(x_tr, train["target"], train["seed"], x_te, readout)
    right = nearest_right(pred, test["phones"], test["ringing"])
    rmse = float(np.sqrt(((pred - test["target"]) ** 2).sum(1).mean()) * 100)
    return {"strength": params, "right": int(right.sum()), "rows": int(len(right)), "accuracy": float(right.mean()),
            "rmse_cm": rmse}


def prior_accuracy(train: Mapping[str, Any], test: Mapping[str, Any]) -> dict[str, Any]:
    """The probe with no features: predict the training mean position (the layout's prior alone)."""
    pred = np.repeat(train["target"].mean(0, keepdims=True), len(test["target"]), 0)
    right = nearest_right(pred, test["phones"], test["ringing"])
    return {"right": int(right.sum()), "rows": int(len(right)), "accuracy": float(right.mean())}


def _rows_where(rows: Mapping[str, Any], keep: np.ndarray) -> dict[str, Any]:
    """The `encode_variants` rows where `keep` `(N,)` is true, every field and every network's tokens alike."""
    return {k: ({n: t[keep] for n, t in v.items()} if k == "tokens" else v[keep]) for k, v in rows.items()}


def first_seeds(rows: Mapping[str, Any], count: int) -> dict[str, Any]:
    """The rows of `encode_variants` that belong to its first `count` seeds (all of each seed's variants)."""
    seeds = list(dict.fromkeys(rows["seed"].tolist()))
    if not 2 <= count <= len(seeds):
        raise ValueError(f"probe: a curve point expected 2 to {len(seeds)} training seeds, got {count}")
    return _rows_where(rows, np.isin(rows["seed"], seeds[:count]))


def one_ringing(rows: Mapping[str, Any], seed: int = 0) -> dict[str, Any]:
    """One variant per seed, drawn at random (`seed`): the structure of the demos, where each layout is seen with
    one phone ringing, so the layout alone names the answer on every training row (a shortcut that the held-out
    layouts do not reward). Against the full rows of as many seeds, it tells what that confound costs a readout."""
    rng = np.random.default_rng(seed)
    keep = np.zeros(len(rows["seed"]), bool)
    for s in dict.fromkeys(rows["seed"].tolist()):
        keep[rng.choice(np.flatnonzero(rows["seed"] == s))] = True
    return _rows_where(rows, keep)


def _probe_networks(policies: Mapping[str, FlowPolicy], train: Mapping[str, Any], test: Mapping[str, Any],
                    readout: str, groups: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """`{network: {group: probe result}}` for every policy's token groups (those in `groups`, or all) and the
    spectrogram's."""
    out: dict[str, dict[str, Any]] = {}
    for name, policy in policies.items():
        out[name] = {group: probe(train, test, name, idx, readout) for group, idx in token_groups(policy).items()
                     if groups is None or group in groups}
    if SPECTROGRAM in train["tokens"]:
        channels = list(range(train["tokens"][SPECTROGRAM].shape[1]))
        out[SPECTROGRAM] = {"audio": probe(train, test, SPECTROGRAM, channels, readout)}
    return out


def run_probe(policies: Mapping[str, FlowPolicy], train_seeds: Sequence[int], test_seeds: Sequence[int],
              task: str = "phone", readout: str = "linear", curve: Sequence[int] = (), single: bool = False
              ) -> dict[str, Any]:
    """`{"networks": {name: {group: probe result}, "spectrogram": {"audio": ...}}, "prior": ..., "readout",
    "train_seeds", "test_seeds"}`; with `curve` (training-seed counts), also `"curve": {count: {name: {"audio",
    "all": probe result}}}`: the same probe fitted on the first `count` training seeds only, i.e. how many layouts
    a readout needs to find what it finds (the demos give the task proxy 50); with `single`, also `"curve_single"`:
    each count's seeds with one phone ringing each (`one_ringing`), the demos' structure."""
    _readout(readout)  # an unknown readout fails before any encoding
    if not curve_fits(curve, len(train_seeds)):
        raise ValueError(f"probe: curve expected seed counts from 2 to {len(train_seeds)}, got {list(curve)}")
    train = encode_variants(policies, train_seeds, task)
    test = encode_variants(policies, test_seeds, task)
    result: dict[str, Any] = {"task": task, "readout": readout, "train_seeds": [int(s) for s in train_seeds],
                              "test_seeds": [int(s) for s in test_seeds], "prior": prior_accuracy(train, test),
                              "networks": _probe_networks(policies, train, test, readout)}
    if curve:
        result["curve"] = {str(c): _probe_networks(policies, first_seeds(train, c), test, readout, ("audio", "all"))
                           for c in curve}
    if curve and single:
        result["curve_single"] = {str(c): _probe_networks(policies, one_ringing(first_seeds(train, c)), test, readout,
                                                          ("audio", "all")) for c in curve}
    return result


def curve_fits(counts: Sequence[int], train_seeds: int) -> bool:
    """Can every curve point be fitted: at least 2 seeds to cross-validate, at most the training seeds?"""
    return all(2 <= c <= train_seeds for c in counts)


def seed_counts(text: str, flag: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"{flag}: expected comma-separated seed counts, got {text!r}") from None


def seed_range(text: str, flag: str) -> range:
    try:
        start, stop = (int(v) for v in text.split(":"))
    except ValueError:
        raise SystemExit(f"{flag}: expected START:STOP (integers), got {text!r}") from None
    if stop <= start:
        raise SystemExit(f"{flag}: expected STOP > START, got {text!r}")
    return range(start, stop)


def add_readout_argument(p: argparse.ArgumentParser) -> None:
    """`--readout linear|rbf`, the probes' readout."""
    p.add_argument("--readout", choices=READOUTS, default="linear",
                   help="linear: ridge regression; rbf: Gaussian-kernel ridge (a nonlinear readout)")


def probe_seeds(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[range, range]:
    """The `--train-seeds` and `--test-seeds` ranges, refused (a usage error) where they overlap."""
    train, test = seed_range(args.train_seeds, "--train-seeds"), seed_range(args.test_seeds, "--test-seeds")
    if set(train) & set(test):
        p.error(f"--train-seeds and --test-seeds overlap ({args.train_seeds} vs {args.test_seeds})")
    return train, test


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished Phone PPS or Specialist run directory")
    p.add_argument("--train-seeds", default="2000:2200", help="START:STOP, seeds the probe is fitted on")
    p.add_argument("--test-seeds", default="1000:1100", help="START:STOP, seeds it is read on (the bench's)")
    add_readout_argument(p)
    p.add_argument("--curve", default="", help="comma-separated training-seed counts: the probe refitted on the "
                   "first N training seeds of each, e.g. 25,50,100,200")
    p.add_argument("--single", action="store_true", help="also fit each curve point on one ringing phone per seed "
                   "(the demos' structure: each layout seen with one phone ringing)")
    p.add_argument("--base", default=None, help="base checkpoint or ws:// address (default: the shipped base)")
    p.add_argument("--out", type=Path, required=True, help="result JSON")
    args = p.parse_args(argv)
    commit = commit_at_start()
    train, test = probe_seeds(p, args)
    curve = seed_counts(args.curve, "--curve")
    if not curve_fits(curve, len(train)):
        p.error(f"--curve: expected seed counts from 2 to {len(train)} (the --train-seeds), got {args.curve!r}")
    from ppsmm.bases import make_base
    from ppsmm.diagnostics.sensitivity import networks, run_method

    torch.set_num_threads(1)
    try:
        method = run_method(args.run)
    except ValueError as exc:
        p.error(str(exc))
    if args.single and not curve:
        p.error("--single: needs --curve (it refits each curve point)")
    result = run_probe(networks(args.run, method, make_base(args.base)), train, test, readout=args.readout,
                       curve=curve, single=args.single)
    result.update(run=str(args.run), commit=commit)
    write_json(args.out, result)
    for name, groups in result["networks"].items():
        print(name, " ".join(f"{g}: {r['right']}/{r['rows']} ({r['rmse_cm']:.1f} cm)" for g, r in groups.items()))
    print(f"prior (mean position): {result['prior']['right']}/{result['prior']['rows']}")
    for count, nets in [*result.get("curve", {}).items(), *((f"{c} (one phone ringing)", n) for c, n in
                                                            result.get("curve_single", {}).items())]:
        print(f"fitted on {count} seeds:", "; ".join(f"{name} " + " ".join(f"{g} {r['right']}" for g, r in groups.items())
                                                  for name, groups in nets.items()))


if __name__ == "__main__":
    main()
