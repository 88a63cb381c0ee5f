"""Side check: paired bootstrap over test layouts of the pointcloud-token error, trained networks against fresh."""
import numpy as np
import torch
from ppsmm.diagnostics import marble_probe as mp
from ppsmm.diagnostics.marble_networks import load_network, model_dir
from ppsmm.diagnostics.probe import fit_predict, token_groups

torch.set_num_threads(1)
S = "marble-1k/"  # the stage-2 study folder (`ppsmm study stage2 --task marble --out marble-1k ...`)
nets = {n: load_network(model_dir(S + n)[0]) for n in ("reference", "lr3-aug", "copy-aug", "anchor0.01-aug")}
nets["fresh"] = load_network(model_dir(S + "reference")[0], fresh=True)
for n_train in (50, 500):
    train, test = mp.split_rows(mp.layout_rows([*range(n_train), *range(3000, 3100)]), n_train)
    for readout in ("linear", "rbf"):
        per = {}
        for name, pol in nets.items():
            idx = token_groups(pol, "pointcloud")["pointcloud"]
            tr, te = mp.encode(pol, train["obs"])[:, idx].reshape(n_train, -1), mp.encode(pol, test["obs"])[:, idx].reshape(100, -1)
            y = mp.canonical_order(train["marbles"]).reshape(n_train, -1)
            pred, _ = fit_predict(tr, y, train["seed"], te, readout, mp.GRIDS[readout])
            per[name] = mp.matched_errors(pred.reshape(100, 2, 2), test["marbles"]).mean(1) * 100  # (100,) cm per layout
        rng = np.random.default_rng(0)
        boot = rng.integers(0, 100, (2000, 100))
        for name in ("reference", "lr3-aug", "copy-aug", "anchor0.01-aug"):
            d = per[name] - per["fresh"]
            lo, hi = np.quantile(d[boot].mean(1), [0.025, 0.975])
            print(f"{n_train} {readout} {name} - fresh: {d.mean():+.2f} cm (95% {lo:+.2f} to {hi:+.2f}); "
                  f"{name} {per[name].mean():.2f} ± {per[name].std() / 10:.2f}", flush=True)
