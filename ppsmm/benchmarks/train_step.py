"""Where a proxy training step spends its time, and what the CPU speed-ups buy.

    python -m ppsmm.benchmarks.train_step --task phone [--batch 64] [--threads 1] [--repeats 10]

For each setting (`before`: the step as it was, NHWC-strided images into the conv nets, PyTorch's default attention
kernel and PointNet's last ReLU before its max-pool; `after`: contiguous NCHW images, the kernel choice of
`ppsmm.models.action_expert` and the max-pool before the last ReLU, the RGB backbones fine-tuned; `frozen`: as
`after` with the RGB backbones frozen and their features cached; `default`: the proxy every method of the bench
trains (`ppsmm.methods.context.DEFAULT_PROXY`: the pretrained RGB backbones and, on a point cloud, the object tokens'
height-map backbone, all frozen and cached; its encoder rows are its own encoders); `after`, `frozen` and
`default` step the training loop's
fused AdamW, `before` the parameter-by-parameter one) and each dtype (fp32, bf16 autocast) it prints the
median ms of one step split into data (batch assembly), each encoder (forward + backward), the action expert
(forward + backward), the optimizer, and the whole step; then the loss after 50 steps from the same initial weights
in fp32 and bf16, which must agree to within 1%.

A benchmark, not a test: the numbers depend on the machine. Synthetic observations from the task's sensor specs
(each encoder's `fake_input`), so it needs no dataset; the maths is the stage-2 flow-matching loss.
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from typing import Callable, Iterator

import torch

from ppsmm import flow
from ppsmm.models import action_expert
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import FlowPolicy, PolicyConfig
from ppsmm.registry import ENCODERS, TASKS
from ppsmm.specs import ActionSpec, SensorSpec
from ppsmm.training import make_optimizer

# The default proxy's shape (token width 128, a 3-layer expert), written out so the benchmark does not depend on
# where a method keeps its defaults.
PROXY = PolicyConfig(token_dim=128, expert=ExpertConfig(width=128, depth=3))
# The same proxy with its RGB backbones frozen, trained on cached feature maps (`ppsmm.feature_cache`).
FROZEN = PolicyConfig(token_dim=128, expert=ExpertConfig(width=128, depth=3),
                      encoder_kwargs={"rgb": {"freeze_backbone": True}})


def task_specs(task: str) -> dict[str, SensorSpec]:
    """The sensor specs a task declares (needs the `tasks` package)."""
    cls = TASKS.get(task)
    return dict(cls.specs_for(cls.Config()))


def cached_bank(frozen: FlowPolicy, bank: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`bank` with each frozen camera as its backbone feature maps, as `ppsmm.feature_cache` stores them."""
    from ppsmm.feature_cache import compute_features, frozen_encoders

    encoders = frozen_encoders(frozen)
    return {k: compute_features(encoders[k], v.numpy()) if k in encoders else v for k, v in bank.items()}


def fake_bank(policy: FlowPolicy, frames: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """`{key: (frames, *shape)}` synthetic observations from each encoder's `fake_input`."""
    return {key: enc.fake_input(frames, seed) for key, enc in policy.obs_encoder.encoders.items()}


def encoder_speedups() -> list[tuple[type, str]]:
    """`(class, attribute)` of every CPU speed-up a registered encoder declares (`SensorEncoder.cpu_speedups`), each
    named on the class that defines it, so a subclass sharing its parent's flag is listed once."""
    flags = []
    for name in ENCODERS.names():
        cls = ENCODERS.get(name)
        for attr in getattr(cls, "cpu_speedups", ()):
            owner = next(k for k in cls.__mro__ if attr in vars(k))
            if (owner, attr) not in flags:
                flags.append((owner, attr))
    return flags


@contextlib.contextmanager
def legacy_step() -> Iterator[None]:
    """The step as it was before the CPU speed-ups: the default attention kernel, and every registered encoder's
    declared speed-ups off (the built-ins: non-contiguous NCHW views, PointNet's last ReLU per point before the max)."""
    flags = [(action_expert, "CPU_BF16_MATH_ATTENTION"), *encoder_speedups()]
    old = [getattr(owner, attr) for owner, attr in flags]
    for owner, attr in flags:
        setattr(owner, attr, False)
    try:
        yield
    finally:
        for (owner, attr), value in zip(flags, old):
            setattr(owner, attr, value)


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1000.0


def _optimizer(policy: FlowPolicy, legacy: bool, lr: float) -> torch.optim.Optimizer:
    """The step's AdamW: parameter by parameter as it was (`legacy`), else the training loop's own (fused)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=lr, foreach=False) if legacy else make_optimizer(params, lr, 1e-2)


def profile_step(policy: FlowPolicy, bank: dict[str, torch.Tensor], batch: int, bf16: bool,
                 g: torch.Generator, legacy: bool = False) -> dict[str, float]:
    """One step, component by component: `{data, <encoder key>..., expert, optimizer, step}` in ms."""
    times: dict[str, float] = {}
    spec = policy.action_spec
    n = next(iter(bank.values())).shape[0]
    autocast = lambda: torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)  # noqa: E731
    idx = torch.randint(0, n, (batch,), generator=g)
    start = time.perf_counter()
    obs = {k: v[idx] for k, v in bank.items()}
    a = torch.randn(batch, spec.horizon, spec.dim, generator=g)
    eps, k = torch.randn(a.shape, generator=g), flow.sample_time(batch, g)
    times["data"] = (time.perf_counter() - start) * 1000.0
    for key, enc in policy.obs_encoder.encoders.items():
        def enc_step(enc=enc, key=key):
            with autocast():
                out = enc(obs[key])
            out.float().square().mean().backward()
        times[key] = _timed(enc_step)
    cond = torch.randn(batch, policy.obs_encoder.token_count, PROXY.token_dim, requires_grad=True)

    def expert_step():
        with autocast():
            v = policy.velocity(flow.noise_actions(a, eps, k), k, cond)
        (v.float() - flow.velocity_target(a, eps)).square().mean().backward()
    times["expert"] = _timed(expert_step)
    opt = _optimizer(policy, legacy, 1e-4)
    times["optimizer"] = _timed(opt.step)
    policy.zero_grad(set_to_none=True)
    times["step"] = _timed(lambda: _full_step(policy, obs, a, eps, k, bf16, opt))
    return times


def _loss(policy: FlowPolicy, obs, a, eps, k, bf16: bool) -> torch.Tensor:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        v = policy.velocity(flow.noise_actions(a, eps, k), k, policy.condition(obs))
    return (v.float() - flow.velocity_target(a, eps)).square().mean()


def _full_step(policy: FlowPolicy, obs, a, eps, k, bf16: bool, opt: torch.optim.Optimizer) -> float:
    loss = _loss(policy, obs, a, eps, k, bf16)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


def loss_after(policy_factory: Callable[[], FlowPolicy], bank, batch: int, bf16: bool, steps: int = 50) -> float:
    """Mean loss of the last 10 of `steps` AdamW steps from the same initial weights and batches."""
    policy = policy_factory()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-4)
    g = torch.Generator().manual_seed(1)
    # A fixed target per frame (a function of the observation index), so the loss can fall.
    n = next(iter(bank.values())).shape[0]
    targets = torch.randn(n, policy.action_spec.horizon, policy.action_spec.dim, generator=g).clamp(-2, 2)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, n, (batch,), generator=g)
        eps, k = torch.randn(batch, *targets.shape[1:], generator=g), flow.sample_time(batch, g)
        losses.append(_full_step(policy, {kk: v[idx] for kk, v in bank.items()}, targets[idx], eps, k, bf16, opt))
    return statistics.fmean(losses[-10:])


def step_arguments(doc: str, task_help: str, repeats: int) -> argparse.ArgumentParser:
    """The options every step benchmark takes: --task, --batch, --threads, --repeats."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--task", default="phone", help=f"{task_help} (default: phone)")
    p.add_argument("--batch", type=int, default=64, help="batch size (default: 64, the paper's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1, as the bench runs)")
    p.add_argument("--repeats", type=int, default=repeats, help=f"timed steps per setting (default: {repeats})")
    return p


def main(argv: list[str] | None = None) -> None:
    p = step_arguments(__doc__, "task whose sensors the proxy reads", 10)
    p.add_argument("--dtypes", default="fp32,bf16",
                   help="comma list of fp32, bf16 (default: both; on a CPU without native bf16, emulated bf16 steps "
                        "take seconds, so `--dtypes fp32` skips them and the fp32-vs-bf16 loss check)")
    args = p.parse_args(argv)
    names = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    if not names or any(d not in ("fp32", "bf16") for d in names):
        p.error(f"--dtypes: expected a comma list of fp32, bf16, got {args.dtypes!r}")
    dtypes = tuple(dict.fromkeys(d == "bf16" for d in names))
    torch.set_num_threads(args.threads)

    specs = task_specs(args.task)
    action = ActionSpec()

    def make() -> FlowPolicy:
        torch.manual_seed(0)
        return FlowPolicy(specs, action, PROXY)

    def make_frozen() -> FlowPolicy:
        torch.manual_seed(0)
        return FlowPolicy(specs, action, FROZEN)

    def make_default() -> FlowPolicy:
        from ppsmm.methods.context import DEFAULT_PROXY  # what every method of the bench trains

        torch.manual_seed(0)
        return FlowPolicy(specs, action, DEFAULT_PROXY)

    policy, frozen, default = make(), make_frozen(), make_default()
    bank = fake_bank(policy, 256)
    cached = cached_bank(frozen, bank)
    default_bank = cached_bank(default, fake_bank(default, 256))
    nets = {"before": (policy, bank), "after": (policy, bank), "frozen": (frozen, cached),
            "default": (default, default_bank)}
    rows = {}
    for setting in nets:
        for bf16 in dtypes:
            ctx = legacy_step() if setting == "before" else contextlib.nullcontext()
            net, frames = nets[setting]
            with ctx:
                g = torch.Generator().manual_seed(0)
                legacy = setting == "before"
                profile_step(net, frames, args.batch, bf16, g, legacy)  # warm-up
                samples = [profile_step(net, frames, args.batch, bf16, g, legacy) for _ in range(args.repeats)]
            rows[(setting, bf16)] = {key: statistics.median(s[key] for s in samples) for key in samples[0]}
    keys = list(next(iter(rows.values())))
    print(f"{args.task}: batch {args.batch}, {args.threads} thread(s), median ms over {args.repeats} steps")
    print(f"{'component':<20}" + "".join(f"{s + (' bf16' if b else ' fp32'):>14}" for s, b in rows))
    for key in keys:
        print(f"{key:<20}" + "".join(f"{rows[r][key]:>14.1f}" for r in rows))
    for bf16 in dtypes:
        name = "bf16" if bf16 else "fp32"
        print(f"step speed-up ({name}): fine-tuned {rows[('before', bf16)]['step'] / rows[('after', bf16)]['step']:.2f}x,"
              f" frozen cached backbone {rows[('before', bf16)]['step'] / rows[('frozen', bf16)]['step']:.2f}x,"
              f" the default proxy {rows[('before', bf16)]['step'] / rows[('default', bf16)]['step']:.2f}x")
    if len(dtypes) < 2:
        print("loss after 50 steps: skipped (needs both dtypes)")
        return
    fp32, bf16 = loss_after(make, bank, args.batch, False), loss_after(make, bank, args.batch, True)
    print(f"loss after 50 steps: fp32 {fp32:.4f}, bf16 {bf16:.4f} ({100 * abs(bf16 - fp32) / fp32:.2f}% apart)")


if __name__ == "__main__":
    main()
